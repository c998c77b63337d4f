"""Session: edits survive a reload, undo/redo, atomic writes under SIGKILL, safe upload names."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from diffphy_core.errors import InputError
from diffphy_core.scene import Box
from diffphy_core.session import Session, safe_filename


def _project(tmp_path):
    est = tmp_path / "my estimates.npz"
    est.write_bytes(b"not validated here")
    return Session.create(tmp_path / "proj", estimates_path=est)


def test_edits_survive_reload(tmp_path):
    s = _project(tmp_path)
    T = np.eye(4)
    T[2, 3] = 1.4
    s.set_ground(T)
    s.add_box(Box(center_m=(1.0, 0.5, 0.25), half_size_m=(0.3, 0.2, 0.25), name="chair"))
    s.set_bad_frames(3, 5)
    s.set_bad_frames(9, 9)
    s.set_body(1.62, 58.0)
    s.set_settings(iterations=7, window_steps=40)

    r = Session.open(tmp_path / "proj")
    assert r.estimates_path == (tmp_path / "proj" / "inputs" / "my_estimates.npz").resolve()
    assert r.estimates_path.read_bytes() == b"not validated here"
    assert r.edits.world_from_camera[2][3] == 1.4
    assert r.edits.boxes == [Box(center_m=(1.0, 0.5, 0.25), half_size_m=(0.3, 0.2, 0.25), name="chair")]
    assert r.edits.bad_frames == [3, 4, 5, 9]
    assert (r.edits.height_m, r.edits.mass_kg) == (1.62, 58.0)
    assert r.edits.settings == {"iterations": 7, "window_steps": 40}
    assert r.bad_mask(8).tolist() == [False] * 3 + [True] * 3 + [False] * 2
    sc = r.scene()
    assert sc.world_from_camera[2, 3] == 1.4 and sc.boxes[0].name == "chair"
    # the history survives too: undo after reopening returns the previous settings
    assert r.undo() == "settings"
    assert r.edits.settings == {}


def test_undo_redo(tmp_path):
    s = _project(tmp_path)
    assert s.undo() is None and not s.can_undo
    s.add_box(Box(center_m=(0.0, 0.0, 0.2)))
    s.update_box(0, Box(center_m=(1.0, 0.0, 0.2)))
    s.set_bad_frames(0, 2)
    s.set_bad_frames(1, 1, bad=False)
    assert s.edits.bad_frames == [0, 2]
    assert s.undo() == "bad frames" and s.edits.bad_frames == [0, 1, 2]
    assert s.undo() == "bad frames" and s.edits.bad_frames == []
    assert s.undo() == "move box" and s.edits.boxes[0].center_m == (0.0, 0.0, 0.2)
    assert s.redo() == "move box" and s.edits.boxes[0].center_m == (1.0, 0.0, 0.2)
    # a new edit drops the redo branch
    s.delete_box(0)
    assert not s.can_redo and s.edits.boxes == []
    assert s.undo() == "delete box" and len(s.edits.boxes) == 1
    # an edit that changes nothing is not an undo step
    n = len(s._undo)
    s.set_bad_frames(5, 4, bad=False)
    assert len(s._undo) == n
    on_disk = json.loads((s.folder / "session.json").read_text())
    assert len(on_disk["edits"]["boxes"]) == 1 and len(on_disk["redo"]) == 1


def test_bad_edits_are_refused_and_change_nothing(tmp_path):
    s = _project(tmp_path)
    with pytest.raises(InputError, match="height"):
        s.set_body(175.0, 70.0)
    with pytest.raises(InputError, match="half sizes"):
        s.add_box(Box(center_m=(0, 0, 0), half_size_m=(0.0, 1.0, 1.0)))
    with pytest.raises(InputError, match="no box 3"):
        s.delete_box(3)
    with pytest.raises(InputError, match="4x4"):
        s.set_ground(np.full((4, 4), np.nan))
    assert not s.can_undo and Session.open(s.folder).edits.boxes == []


def test_listeners_hear_every_change(tmp_path):
    s = _project(tmp_path)
    heard = []
    s.listeners.append(heard.append)
    s.set_bad_frames(1, 1)
    s.undo()
    s.redo()
    assert heard == ["bad frames", "undo bad frames", "redo bad frames"]


@pytest.mark.parametrize("name, expected", [
    ("../../etc/passwd", "passwd"),
    ("..\\..\\win.ini", "win.ini"),
    ("/abs/path/video.mp4", "video.mp4"),
    ("..", "upload"),
    ("my clip (1).mp4", "my_clip__1_.mp4"),
    (".hidden.npz", "hidden.npz"),
])
def test_safe_filename(name, expected):
    assert safe_filename(name) == expected


def test_uploads_stay_in_the_project_and_respect_the_limit(tmp_path):
    s = _project(tmp_path)
    p = s.store_upload("../../../outside.npz", b"x" * 10, max_bytes=100)
    assert p.parent == (s.folder / "inputs" / "uploads").resolve() and p.read_bytes() == b"x" * 10
    assert not (tmp_path / "outside.npz").exists()
    with pytest.raises(InputError, match="upload limit"):
        s.store_upload("big.mp4", b"x" * 101, max_bytes=100)
    assert not (s.folder / "inputs" / "uploads" / "big.mp4").exists()


def test_open_refuses_paths_outside_the_project(tmp_path):
    s = _project(tmp_path)
    d = json.loads((s.folder / "session.json").read_text())
    d["video"] = "../../elsewhere.mp4"
    (s.folder / "session.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="outside the project"):
        Session.open(s.folder)


def test_open_reports_a_corrupt_file(tmp_path):
    s = _project(tmp_path)
    (s.folder / "session.json").write_text('{"edits": {"boxes": [')
    with pytest.raises(InputError, match="not a valid project file"):
        Session.open(s.folder)


def test_sigkill_while_editing_leaves_a_loadable_project(tmp_path):
    """A child edits as fast as it can and SIGKILLs itself at a random moment; the project
    must still open, with a consistent edit history (every saved undo step is one added box)."""
    folder = tmp_path / "proj"
    child = textwrap.dedent(f"""
        import os, random, signal, threading
        from diffphy_core.scene import Box
        from diffphy_core.session import Session
        s = Session.create({str(folder)!r})
        # big history entries make each write long, so the kill lands mid-write often
        s.set_settings(padding="x" * 20000)
        random.seed(os.getpid())
        threading.Timer(random.uniform(0.3, 0.8), lambda: os.kill(os.getpid(), signal.SIGKILL)).start()
        i = 0
        while True:
            s.add_box(Box(center_m=(float(i), 0.0, 0.2), name=f"b{{i}}"))
            i += 1
    """)
    for _ in range(3):
        if folder.exists():
            import shutil
            shutil.rmtree(folder)
        p = subprocess.run([sys.executable, "-c", child], capture_output=True, timeout=60)
        assert p.returncode == -signal.SIGKILL, p.stderr.decode()[-2000:]
        s = Session.open(folder)
        n = len(s.edits.boxes)
        assert n >= 1
        assert [b.name for b in s.edits.boxes] == [f"b{i}" for i in range(n)]
        # history: settings edit + n box additions (bounded by MAX_HISTORY)
        assert len(s._undo) == min(n + 1, 200)
        assert s.undo() == "add box" and len(s.edits.boxes) == n - 1
        leftovers = [f for f in os.listdir(folder) if f.endswith(".tmp")]
        assert len(leftovers) <= 1  # at most the one temp file the kill interrupted


def test_restore_after_a_failed_input_replacement(tmp_path):
    s = _project(tmp_path)
    s.set_bad_frames(2, 3)
    snap = s.snapshot()
    other = tmp_path / "other.npz"
    other.write_bytes(b"other")
    s.set_inputs(estimates_path=other)
    assert s.estimates_name == "inputs/other.npz" and s.edits.bad_frames == [] and not s.can_undo
    s.restore(snap)
    r = Session.open(s.folder)
    assert r.estimates_name == "inputs/my_estimates.npz" and r.edits.bad_frames == [2, 3]
    assert r.undo() == "bad frames"
