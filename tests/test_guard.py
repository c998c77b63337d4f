"""The fall guard: a window whose simulated root leaves the kinematic root by more than
Settings.guard_root_m is searched again (more basin-hopping rounds) before the run moves on."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diffphy_core import optimize, pipeline

pytestmark = pytest.mark.slow


def test_root_error_is_the_largest_distance_over_frames():
    q = np.zeros((4, 71))
    kin = np.zeros((4, 3))
    q[2, :3] = (0.03, 0.04, 0.0)  # 5 cm at frame 2 (3-4-5 triangle)
    q[3, :3] = (0.0, 0.0, -0.01)
    assert optimize.window_root_error_m(q, kin) == pytest.approx(0.05)


class _Counting:
    """A WindowObjective that counts its loss evaluations (every call path a search uses)."""

    def __init__(self, obj):
        self._obj, self.calls = obj, 0

    def __getattr__(self, name):
        return getattr(self._obj, name)

    def value_and_grad(self, x, args):
        self.calls += 1
        return self._obj.value_and_grad(x, args)

    def value_and_grad_rows(self, X, args, **kw):
        self.calls += len(X)
        return self._obj.value_and_grad_rows(X, args, **kw)


def _run(demo_estimates, demo_setup, settings, objective):
    return pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=settings,
                                setup=demo_setup, objective=objective)


def test_a_window_off_track_is_searched_again_and_one_on_track_is_not(demo_estimates, demo_setup, tiny_settings,
                                                                      tiny_objective):
    off = _Counting(tiny_objective)
    plain = _run(demo_estimates, demo_setup, tiny_settings, off)
    n_plain = off.calls
    assert plain.settings["guarded_windows"] == []

    # a guard distance no simulation meets (0.1 mm): every window gets its extra round
    strict = dataclasses.replace(tiny_settings, guard_root_m=1e-4, guard_rounds=1)
    on = _Counting(tiny_objective)
    guarded = _run(demo_estimates, demo_setup, strict, on)
    plan = optimize.plan_windows(demo_setup.n_frames, demo_setup.fps, strict)
    assert guarded.settings["guarded_windows"] == list(range(len(plan.starts)))
    assert on.calls > n_plain

    # a guard distance every window meets (10 m): nothing is searched again
    loose = dataclasses.replace(tiny_settings, guard_root_m=10.0, guard_rounds=3)
    same = _Counting(tiny_objective)
    res = _run(demo_estimates, demo_setup, loose, same)
    assert res.settings["guarded_windows"] == [] and same.calls == n_plain
    np.testing.assert_allclose(res.qpos_frames, plain.qpos_frames)
