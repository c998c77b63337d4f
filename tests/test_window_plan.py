"""The window plan (optimize.plan_windows) by hand: the look-ahead is a time, not a frame count."""
from __future__ import annotations

import dataclasses

from diffphy_core import optimize


def test_lookahead_is_the_same_time_at_30_and_60_fps():
    """fast preset: 101 steps of ~5 ms. At 30 fps a frame is 7 steps (4.76 ms): 14-frame windows,
    look-ahead round(0.133 * 30) = 4 frames, a window every 10 frames. At 60 fps a frame is 3 steps
    (5.56 ms): 33-frame windows, look-ahead 8 frames (0.133 s again), a window every 25 frames."""
    s = optimize.settings_with()
    p30 = optimize.plan_windows(61, 30.0, s)
    assert (p30.steps_per_frame, p30.frames, optimize.lookahead_frames(30.0, s)) == (7, 14, 4)
    assert p30.starts == [0, 10, 20, 30, 40, 46]  # the last one ends on the last frame (46 + 14 = 60)
    p60 = optimize.plan_windows(100, 60.0, s)
    assert (p60.steps_per_frame, p60.frames, optimize.lookahead_frames(60.0, s)) == (3, 33, 8)
    assert p60.starts == [0, 25, 50, 66]
    # no look-ahead: windows tile the clip
    none = dataclasses.replace(s, lookahead_s=0.0)
    assert optimize.plan_windows(61, 30.0, none).starts == [0, 14, 28, 42, 46]


def test_a_project_saved_with_a_look_ahead_in_frames_keeps_its_look_ahead():
    """A project of the version before holds overlap_frames (frames at the clip's rate): 6 frames of
    a 60 fps clip are 0.1 s, 6 look-ahead frames again; an explicit lookahead_s wins; without the
    clip's fps the old field is dropped (the default's 0.133 s)."""
    old = {"overlap_frames": 6}
    s = optimize.settings_with(old, fps=60.0)
    assert abs(s.lookahead_s - 0.1) < 1e-12 and optimize.lookahead_frames(60.0, s) == 6
    assert optimize.settings_with({**old, "lookahead_s": 0.2}, fps=60.0).lookahead_s == 0.2
    assert optimize.settings_with(old).lookahead_s == optimize.settings_with().lookahead_s
