"""Background jobs: pipeline.reconstruct on a thread, progress into RunStatus; and the MediaPipe
estimate of an uploaded video (EstimateWorker).

One run at a time: `start` refuses a second one. `cancel` sets a flag the pipeline polls; the
pipeline then returns the best result so far, which the studio keeps as a cancelled partial.
"""
from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from typing import Callable

import numpy as np

from diffphy_core import basin
from diffphy_core.errors import DiffPhyError

from .state import RunStatus


@dataclasses.dataclass
class RunRequest:
    est: object  # KinematicEstimates with the user's bad frames (only the frames of the time range)
    scene: object  # scene.Scene (ground + boxes)
    body: object  # body.BodyShape
    settings: dict  # optimize.Settings overrides
    checkpoint: object = None  # Path: after each window the run's state goes there; a matching one is resumed
    first_frame: int = 0  # clip frame of est's first frame (a run over a time range)


class _CancelCheapObjective:
    """The run's compiled window objective, except that `value` (forward only) is served by the
    already compiled loss + gradient once that has run.

    optimize simulates a window's start point with `value` when a cancel arrives before the
    window's first evaluation (the gap between two windows); on a CPU that first call compiled the
    forward-only kernel, 16 s on the demo under load, which was the cancel latency users saw. One
    gradient evaluation (well under a second) gives the same rollout."""

    def __init__(self, objective):
        self._obj = objective
        self._vg_ready = False

    def __getattr__(self, name):
        return getattr(self._obj, name)

    def value_and_grad(self, x, args):
        out = self._obj.value_and_grad(x, args)
        self._vg_ready = True
        return out

    def value(self, x, args):
        if not self._vg_ready:  # cancelled before the first evaluation: the gradient is not compiled either
            return self._obj.value(x, args)
        f, _, aux = self._obj.value_and_grad(x, args)
        return f, aux


def window_plan(n_frames: int, fps: float, settings: dict) -> tuple[list[int], int]:
    """(first frame of each window, frames per window after its first) of a run of these settings
    over n_frames; parallel mode reports all its windows as one."""
    from diffphy_core import optimize

    s = optimize.settings_with(settings, fps=fps)
    if s.mode == "parallel" or n_frames < 2:
        return [0], max(n_frames - 1, 0)
    plan = optimize.plan_windows(n_frames, fps, s)
    return list(plan.starts), int(plan.frames)


class ReconstructWorker:
    def __init__(self, status: RunStatus, lock: threading.RLock,
                 on_best: Callable[[np.ndarray], None], on_done: Callable[[object | None, str | None], None]):
        self.status = status
        self.lock = lock
        self._on_best = on_best
        self._on_done = on_done
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, req: RunRequest) -> bool:
        """Start a run; False (and nothing changes) when one is already running."""
        with self.lock:
            if self.running:
                return False
            self._cancel.clear()
            s = self.status
            s.running, s.window, s.n_windows, s.basin, s.iteration = True, 0, 0, 0, 0
            s.loss = s.best_loss = float("nan")
            s.loss_history, s.updates, s.error, s.message = [], 0, None, "starting (compiling the simulation)"
            s.cancelled, s.first_frame = False, int(req.first_frame)
            est = req.est
            starts, s.window_frames = window_plan(est.n_frames, est.fps, req.settings) if hasattr(est, "n_frames") \
                else ([0], 0)
            s.window_starts = [int(req.first_frame) + w for w in starts]
            self._thread = threading.Thread(target=self._run, args=(req,), name="reconstruct", daemon=True)
            self._thread.start()
            return True

    def cancel(self) -> None:
        self._cancel.set()
        with self.lock:
            if self.status.running:
                self.status.message = "cancelling: keeping the best result so far"

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _progress(self, p) -> None:
        with self.lock:
            s = self.status
            s.window, s.n_windows, s.basin, s.iteration = p.window, p.n_windows, p.basin, p.iteration
            s.loss, s.best_loss = float(p.loss), float(p.best_loss)
            s.loss_history.append(float(p.best_loss))
            s.updates += 1
            if not self._cancel.is_set():
                s.message = f"window {p.window + 1}/{p.n_windows}, basin {p.basin + 1}, iteration {p.iteration}"
        if p.qpos_frames is not None:
            self._on_best(np.asarray(p.qpos_frames))

    def _reconstruct(self, req: RunRequest):
        from diffphy_core import optimize, pipeline

        settings = optimize.settings_with(req.settings, fps=getattr(req.est, "fps", None))
        kw = {}
        if settings.mode != "parallel" and hasattr(req.est, "n_frames"):
            # prepared here (as reconstruct would) to hand it the objective whose cancel is cheap
            setup = pipeline.prepare(req.est, req.scene, req.body, placement=settings.placement)
            plan = optimize.plan_windows(setup.n_frames, setup.fps, settings)
            kw = dict(setup=setup, objective=_CancelCheapObjective(optimize.cached_objective(setup, settings, plan)))
        return pipeline.reconstruct(req.est, scene=req.scene, body=req.body, settings=settings,
                                    progress=self._progress, cancel=self._cancel.is_set,
                                    checkpoint_path=req.checkpoint, resume="if_matching", **kw)

    def _run(self, req: RunRequest) -> None:
        from diffphy_core import pipeline

        result, error, notes = None, None, []
        t0 = time.time()
        try:
            result = self._reconstruct(req)
            settings = getattr(result, "settings", None) or {}
            if req.checkpoint is not None and not settings.get("cancelled"):
                req.checkpoint.unlink(missing_ok=True)  # finished: the result holds it all
            if settings.get("stopped"):
                notes.append(settings["stopped"])
            jump = pipeline.continuity_warning(result) if result is not None else ""
            if jump:
                notes.append(jump)
        except DiffPhyError as e:
            error = str(e)
        except Exception as e:  # the UI must survive a crash in the core; show what happened
            error = f"{type(e).__name__}: {e}"
            traceback.print_exc()
        elapsed = time.time() - t0
        with self.lock:
            s = self.status
            s.running = False
            s.elapsed_s = elapsed
            # the optimiser's own word: a cancel that came after the last evaluation changed nothing
            rs = getattr(result, "settings", None)
            s.cancelled = bool(rs.get("cancelled")) if isinstance(rs, dict) else self._cancel.is_set()
            if error:
                s.error, s.message = error, "failed: " + error
            else:
                # the search's work beside the time, as `diffphy reconstruct` prints it
                work = basin.search_work(rs) if isinstance(rs, dict) else ""
                windows = basin.window_work_line(rs) if isinstance(rs, dict) else ""
                s.message = "; ".join([("cancelled" if s.cancelled else "done") + f" in {elapsed:.1f} s"
                                       + (f" ({work})" if work else "")] + ([windows] if windows else []) + notes)
        try:
            self._on_done(result, error)
        except Exception:  # a failure to show or save the result must not leave the run "running"
            traceback.print_exc()


class EstimateWorker:
    """MediaPipe Pose on a video (importers.mediapipe_video.estimate_video, which runs MediaPipe in
    its own environment) on a thread; progress(done, total) and on_done(estimates | None, error | None)."""

    def __init__(self, on_progress: Callable[[int, int], None], on_done: Callable[[object, str | None], None]):
        self._on_progress = on_progress
        self._on_done = on_done
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, video_path) -> bool:
        with self._lock:
            if self.running:
                return False
            self._thread = threading.Thread(target=self._run, args=(video_path,), name="estimate", daemon=True)
            self._thread.start()
            return True

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self, video_path) -> None:
        est, error = None, None
        try:
            from diffphy_core.importers import mediapipe_video

            est = mediapipe_video.estimate_video(video_path, progress=self._on_progress)
        except DiffPhyError as e:
            error = str(e)
        except Exception as e:
            error = f"{type(e).__name__}: {e}"
            traceback.print_exc()
        try:
            self._on_done(est, error)
        except Exception:
            traceback.print_exc()
