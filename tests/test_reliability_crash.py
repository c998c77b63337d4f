"""Issue 7, crash safety, end to end: a real studio process (app.main.start on a project, its
viser server up) makes edits and saves results through its session, printing an acknowledgement
after each one returns; the test SIGKILLs it at a random moment, restarts the studio on the
project and checks that every acknowledged edit and the last acknowledged result are there.

No reconstruction runs here (that is test_reliability_runs): the child stores stand-in results
(the kinematic track as the motion, its number in loss_history) so the test is about the writes.
"""
from __future__ import annotations

import argparse
import os
import random
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_studio_app import make_clip  # pytest puts tests/ on sys.path

ROOT = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent("""
    import argparse, sys
    import numpy as np
    from app import main
    from diffphy_core.result import ReconstructionResult
    from diffphy_core.scene import Box

    p = argparse.ArgumentParser()
    main.add_arguments(p)
    server, st, url = main.start(p.parse_args(["--project", sys.argv[1], "--port", sys.argv[2]]), verbose=False)
    s, tr = st.session, st.tracks
    T = tr.n_frames

    def stand_in(i):
        return ReconstructionResult(
            fps=tr.est.fps, sim_dt_s=1.0 / tr.est.fps, body=tr.body, scene=s.scene(tr.world_from_camera),
            intrinsics=np.asarray(tr.est.intrinsics), image_size=tuple(tr.est.image_size),
            kin_qpos_frames=tr.kin_qpos, qpos_frames=tr.kin_qpos, qpos_steps=tr.kin_qpos,
            qvel_steps=np.zeros((T, 54)), landmarks_world=tr.kin_landmarks, kin_landmarks_world=tr.kin_landmarks,
            joint_torques_nm=np.zeros((T, 48)), contact_force_n=np.zeros((T, 1, 3)),
            contact_cop_m=np.full((T, 1, 3), np.nan), contact_groups=("l_foot",),
            loss_history=np.array([float(i)]), bad_frames=np.zeros(T, bool))

    print("ready", flush=True)
    i = 0
    while True:
        s.add_box(Box(center_m=(float(i), 0.0, 0.2), name=f"b{i}"))
        print(f"box {i}", flush=True)
        s.set_bad_frames(i % T, i % T, bad=(i // T) % 2 == 0)
        print(f"bad {i}", flush=True)
        if i % 3 == 0:
            s.set_result(stand_in(i))
            print(f"result {i}", flush=True)
        i += 1
""")


def _expected_bad(upto: int, T: int) -> set[int]:
    """Bad frames after the child's bad-frame edits 0..upto (recomputed here, not by the session)."""
    bad: set[int] = set()
    for i in range(upto + 1):
        (bad.add if (i // T) % 2 == 0 else bad.discard)(i % T)
    return bad


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sigkill_the_studio_then_restart_restores_edits_and_result(tmp_path, seed):
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    project = tmp_path / "project"
    Session.create(project, estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(project), str(8451 + seed)], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    acks: list[str] = []
    reader = threading.Thread(target=lambda: acks.extend(iter(child.stdout.readline, "")), daemon=True)
    reader.start()
    t0 = time.time()
    while "ready\n" not in acks and child.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    assert "ready\n" in acks, child.stderr.read()[-3000:]
    time.sleep(random.Random(seed).uniform(0.5, 2.0))  # edits and result writes are under way
    os.kill(child.pid, signal.SIGKILL)
    child.wait(30)
    reader.join(10)
    assert child.returncode == -signal.SIGKILL
    acked = [a.split() for a in acks if re.fullmatch(r"(box|bad|result) \d+\n", a)]  # not viser's banner
    last = {kind: max((int(i) for k, i in acked if k == kind), default=-1) for kind in ("box", "bad", "result")}
    assert last["result"] >= 0, acked[-5:]  # the kill came after at least one finished result
    print(f"\nkilled after {len(acked)} acknowledged writes (last box {last['box']}, result {last['result']})")

    from app import main

    p = argparse.ArgumentParser()
    main.add_arguments(p)
    server, st, _ = main.start(p.parse_args(["--project", str(project), "--port", str(8461 + seed)]), verbose=False)
    try:
        s = st.session
        names = [b.name for b in s.edits.boxes]
        # every acknowledged box, in order; at most one more (written, killed before its print)
        assert names[: last["box"] + 1] == [f"b{i}" for i in range(last["box"] + 1)]
        assert len(names) <= last["box"] + 2
        T = st.tracks.n_frames
        # the bad frames are those of the acknowledged edits, or of one more
        assert set(s.edits.bad_frames) in (_expected_bad(last["bad"], T), _expected_bad(last["bad"] + 1, T))
        # the last finished result is shown (or the one being written when the kill came)
        res = st.tracks.result
        assert res is not None
        assert int(res.loss_history[0]) in (last["result"], last["result"] + 3)
        # intact: the stand-in stored the kinematic track of the child's start (before its bad-frame
        # edits, which move the placement of the track shown now) as both motions
        assert res.qpos_frames.shape == st.tracks.kin_qpos.shape
        np.testing.assert_array_equal(res.qpos_frames, res.kin_qpos_frames)
        # and the history survived: undo takes back the last edit
        label = s.undo()
        assert label in ("add box", "bad frames")
    finally:
        server.stop()


def _stand_in_result(tr, scene, mark: float):
    """A result whose motion is the kinematic track (the run itself is not under test here)."""
    from diffphy_core.result import ReconstructionResult

    T = tr.n_frames
    return ReconstructionResult(
        fps=tr.est.fps, sim_dt_s=1.0 / tr.est.fps, body=tr.body, scene=scene, intrinsics=np.asarray(tr.est.intrinsics),
        image_size=tuple(tr.est.image_size), kin_qpos_frames=tr.kin_qpos, qpos_frames=tr.kin_qpos,
        qpos_steps=tr.kin_qpos, qvel_steps=np.zeros((T, 54)), landmarks_world=tr.kin_landmarks,
        kin_landmarks_world=tr.kin_landmarks, joint_torques_nm=np.zeros((T, 48)), contact_force_n=np.zeros((T, 1, 3)),
        contact_cop_m=np.full((T, 1, 3), np.nan), contact_groups=("l_foot",), loss_history=np.array([mark]),
        bad_frames=np.zeros(T, bool))


def test_disk_full_while_saving_a_result_keeps_the_previous_one(tmp_path, monkeypatch):
    """The result write fails half-way (ENOSPC): the project keeps the previous result file and
    names it, the user is told, and the studio can run again (the worker thread does not die)."""
    import errno
    from types import SimpleNamespace

    import viser

    from app import studio as studio_mod
    from diffphy_core import pipeline
    from diffphy_core import result as result_mod
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    session = Session.create(tmp_path / "proj", estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8455, verbose=False)
    try:
        st = studio_mod.Studio(server, session, max_upload_bytes=1_000_000)
        marks = iter([1.0, 2.0, 3.0])
        monkeypatch.setattr(pipeline, "reconstruct",
                            lambda est, scene, **kw: _stand_in_result(st.tracks, scene, next(marks)))

        def run():
            st._start_run(SimpleNamespace(client=None))
            st.worker.join(60)
            assert not st.worker.running
            st.tick()

        run()
        good = session.result_path.read_bytes()
        real_savez = result_mod.np.savez_compressed

        def disk_full(file, **arrays):
            real_savez(file, **arrays)
            with open(file, "r+b") as f:  # half of it reached the disk
                f.truncate(len(good) // 2)
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(result_mod.np, "savez_compressed", disk_full)
        run()
        assert "could not be saved" in st.ui.run.message and "No space left" in st.ui.run.message
        assert session.result_path.read_bytes() == good  # the previous result, whole
        assert not list(session.folder.rglob("*.tmp*"))  # and no half-written file beside it
        reopened = Session.open(session.folder).load_result()
        assert reopened.loss_history[0] == 1.0
        assert not st.panels.run.disabled and st.panels.cancel.disabled  # the user can run again
        monkeypatch.setattr(result_mod.np, "savez_compressed", real_savez)
        run()  # space freed: the next run is saved
        assert Session.open(session.folder).load_result().loss_history[0] == 3.0
    finally:
        server.stop()
