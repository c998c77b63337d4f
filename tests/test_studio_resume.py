"""The studio's worker resumes a run from its last finished window: a run stopped after its first
window (as by a killed studio, whose checkpoint survives) goes on from window 2 when started again
on the unedited project, and starts afresh once an edit changes the inputs."""
import dataclasses
import threading

import numpy as np
from conftest import TINY

from app.state import RunStatus
from app.worker import ReconstructWorker, RunRequest


def _run(req, stop_in_window=None):
    status, lock = RunStatus(), threading.RLock()
    windows, done = [], {}
    worker = ReconstructWorker(status, lock, on_best=lambda q: None,
                               on_done=lambda r, e: done.update(result=r, error=e))
    real = worker._progress

    def progress(p):
        windows.append(p.window)
        if stop_in_window is not None and p.window == stop_in_window:
            worker.cancel()  # the studio dies here; the checkpoint of the finished windows stays
        real(p)

    worker._progress = progress
    assert worker.start(req)
    worker.join(600)
    assert done["error"] is None, done["error"]
    return windows, done["result"]


def test_worker_resumes_from_the_last_finished_window(demo_setup, demo_estimates, tiny_objective, tmp_path):
    est = demo_estimates.slice(0, demo_setup.n_frames)
    ckpt = tmp_path / "checkpoint.npz"
    req = RunRequest(est=est, scene=demo_setup.scene, body=demo_setup.body, settings=dict(TINY), checkpoint=ckpt)
    first, _ = _run(req, stop_in_window=1)
    assert ckpt.exists()
    second, res = _run(req)
    assert min(second) == 1  # window 0 was not optimised again
    assert np.isfinite(res.qpos_frames).all() and not ckpt.exists()  # finished: the checkpoint is gone

    # an edit (other settings) makes the checkpoint stale: the run starts from the first window
    _run(req, stop_in_window=1)
    edited = dataclasses.replace(req, settings={**TINY, "seed": 7})
    third, _ = _run(edited)
    assert min(third) == 0
