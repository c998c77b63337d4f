"""Window bookkeeping shared by every optimisation mode: which frames and steps of each window's
rollout the clip keeps, the checkpoint after a finished window, and the typed result.

    stitch = Stitcher(plan, setup.kin_qpos_frames)     # or Stitcher.resumed(plan, checkpoint)
    stitch.keep(start, stop, aux)                       # window's frames [start, stop] from its rollout
    result = stitch.result(options, model, cancelled=False)

A window's rollout aux is the window loss's (qpos (F+1, 71), qvel (F+1, 54), loss terms, PD
targets (S_w, 16, 3) rad, state before each step: qpos (S_w, 71), qvel (S_w, 54)), S_w = F x
steps_per_frame (optimize.WindowKernel).
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Iterable

import numpy as np

if TYPE_CHECKING:
    from pathlib import Path

    import jax
    import mujoco

    from .body import BodyShape
    from .sim import SimOptions
    from .window_inputs import WindowPlan


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """What optimize.optimize and parallel.optimize_parallel return: the stitched motion of the
    clip (S = steps kept = (frames_done - 1) x steps_per_frame; frames after frames_done are the
    kinematic input)."""

    plan: WindowPlan  # the windows (optimize.plan_windows)
    options: object  # sim.SimOptions of the rollout (step, gains, solver)
    model: object  # mujoco.MjModel the windows were simulated with
    qpos_frames: np.ndarray  # (T, 71) per-frame qpos: root position m, root + 16 joint quaternions
    qpos_steps: np.ndarray  # (S, 71) qpos before each kept simulation step
    qvel_steps: np.ndarray  # (S, 54) qvel before each kept step: root m/s, root + joints rad/s
    targets_steps: np.ndarray  # (S, 16, 3) rad, PD targets (rotation vectors) of each kept step
    loss_history: np.ndarray  # (N,) best loss of the current window after each local-search round
    cancelled: bool  # a cancel stopped the run (the best motion so far is kept)
    nonfinite: bool = False  # a window simulated only to NaN/inf; the run stopped before it
    join_jumps_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # (W_done,) m, root jump at each window's start (0 unless soft)
    frames_done: int = 0  # frames [0, frames_done) are optimised
    guarded_windows: list[int] = dataclasses.field(default_factory=list)  # windows the fall guard searched again
    evaluations: int = 0  # points the objective was evaluated at, all windows of this process
    objective_calls: int = 0  # calls to the objective for them (a batched call counts once)
    #: per window solved in this process, in order: (window index, wall seconds, objective calls);
    #: empty in parallel mode, whose windows share one search
    window_work: list[tuple[int, float, int]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Checkpoint:
    """The clip's state after its last finished window: enough to go on from the next window.

    fingerprint ties it to one setup, settings and window plan (`optimize.run_fingerprint`); arrays
    as in OptimizeResult: per-frame qpos (T, 71) / qvel (T, 54) so far and the per-step states and
    targets of the finished windows."""

    fingerprint: str
    windows_done: int
    qpos_frames: np.ndarray
    state_q: np.ndarray
    state_v: np.ndarray
    step_q: np.ndarray
    step_v: np.ndarray
    step_u: np.ndarray
    history: np.ndarray
    join_jumps_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # per finished window
    last_x: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # the last window's best point

    def save(self, path: Path | str) -> None:
        """Write-then-rename, so a kill mid-write leaves the previous checkpoint intact."""
        import io

        from .atomic import write_atomic

        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in dataclasses.asdict(self).items()})
        write_atomic(path, buf.getvalue())

    @staticmethod
    def load(path: Path | str) -> "Checkpoint":
        from .errors import InputError

        try:
            with np.load(path, allow_pickle=False) as z:
                d = {f.name: z[f.name] for f in dataclasses.fields(Checkpoint) if f.name in z.files or
                     f.default_factory is dataclasses.MISSING}
        except (OSError, ValueError, KeyError) as e:
            raise InputError(str(path), f"not a reconstruction checkpoint ({e}).",
                             "delete it to start the reconstruction from the beginning.") from None
        d["fingerprint"], d["windows_done"] = str(d["fingerprint"]), int(d["windows_done"])
        return Checkpoint(**d)


class Stitcher:
    """The clip being assembled from its windows: per-frame qpos and simulated state, and the
    per-step states and targets, loss history and join jumps of the windows kept so far."""

    def __init__(self, plan: WindowPlan, kin_qpos_frames: np.ndarray):
        T = kin_qpos_frames.shape[0]
        self.plan = plan
        self.qpos_frames = np.array(kin_qpos_frames, copy=True)  # (T, 71), kinematic past the kept frames
        self.state_q = np.zeros((T, 71))  # simulated qpos at each kept frame
        self.state_v = np.zeros((T, 54))  # simulated qvel at each kept frame
        self.step_q: list[np.ndarray] = []  # per kept window: (S_k, 71) qpos before each step
        self.step_v: list[np.ndarray] = []  # (S_k, 54)
        self.step_u: list[np.ndarray] = []  # (S_k, 16, 3) rad PD targets
        self.history: list[float] = []  # best loss after each local-search round
        self.jumps: list[float] = []  # m, root distance of each window's start from its predecessor's state there
        self.guarded: set[int] = set()  # windows the fall guard searched again
        self.evaluations = 0  # objective points and calls of the windows solved here (basin.Evaluator)
        self.objective_calls = 0
        self.window_work: list[tuple[int, float, int]] = []  # (window, wall s, calls) per window solved here
        self.last_stop = -1  # last frame kept (-1: none)

    @classmethod
    def resumed(cls, plan: WindowPlan, ckpt: Checkpoint) -> "Stitcher":
        """The state a Checkpoint holds (its windows kept, each up to the next window's start)."""
        s = cls(plan, ckpt.qpos_frames)
        s.state_q, s.state_v = ckpt.state_q.copy(), ckpt.state_v.copy()
        s.step_q, s.step_v, s.step_u = [ckpt.step_q], [ckpt.step_v], [ckpt.step_u]
        s.history = list(ckpt.history)
        s.jumps = list(ckpt.join_jumps_m)
        done = ckpt.windows_done
        if done:
            s.last_stop = plan.starts[done] if done < len(plan.starts) else plan.starts[-1] + plan.frames
        return s

    def state_at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Simulated (qpos (71,), qvel (54,)) at a kept frame: where the next window starts."""
        return self.state_q[frame].copy(), self.state_v[frame].copy()

    def next_target(self) -> np.ndarray | None:
        """(16, 3) rad: the PD target the kept steps were heading for at the frame after them (the
        last kept window's knot there), or None before any step is kept. The targets are linear
        between frames, so with two or more steps a frame the last two steps' targets give it
        exactly; with one step a frame it is their linear extrapolation."""
        if not self.step_u or len(self.step_u[-1]) == 0:
            return None
        u = self.step_u[-1] if len(self.step_u[-1]) >= 2 else np.concatenate(self.step_u)[-2:]
        if len(u) < 2:
            return np.array(u[-1], copy=True)
        return 2.0 * u[-1] - u[-2]

    def landmarks_before(self, shape: BodyShape, frame: int) -> np.ndarray | None:
        """(2, L, 3) m: the simulated landmarks of the two kept frames before `frame`, or None when
        fewer than two frames come before it."""
        if frame < 2:
            return None
        from . import body as body_mod
        from . import skeleton

        return np.asarray(body_mod.forward_kinematics(shape, *skeleton.split_qpos(self.state_q[frame - 2: frame]))[2])

    def preview(self, windows: Iterable[tuple[int, np.ndarray]]) -> np.ndarray:
        """(T, 71) copy of the clip so far with each (start, window frames (F+1, 71)) written over it."""
        cur = self.qpos_frames.copy()
        for start, frames in windows:
            cur[start: start + self.plan.frames + 1] = frames
        return cur

    def keep(self, start: int, stop: int, aux: tuple[np.ndarray | jax.Array | dict, ...], joined: bool = False) -> None:
        """Keep frames [start, stop] of the window starting at `start` from its rollout aux, and
        the steps between them. joined: the window's initial state was free to leave its
        predecessor's state at `start` (a soft join): record how far its root moved (else 0)."""
        qf, vf, _, u, q_before, v_before = (np.asarray(a) if not isinstance(a, dict) else a for a in aux)
        self.jumps.append(float(np.linalg.norm(qf[0, :3] - self.state_q[start, :3])) if joined else 0.0)
        keep, n = stop - start, self.plan.steps_per_frame
        self.qpos_frames[start: stop + 1] = qf[: keep + 1]
        self.state_q[start: stop + 1] = qf[: keep + 1]
        self.state_v[start: stop + 1] = vf[: keep + 1]
        self.step_q.append(q_before[: keep * n])
        self.step_v.append(v_before[: keep * n])
        self.step_u.append(u[: keep * n])
        self.last_stop = stop

    def checkpoint(self, fingerprint: str, windows_done: int, last_x: np.ndarray) -> Checkpoint:
        return Checkpoint(fingerprint, windows_done, self.qpos_frames.copy(), self.state_q.copy(), self.state_v.copy(),
                          np.concatenate(self.step_q), np.concatenate(self.step_v), np.concatenate(self.step_u),
                          np.asarray(self.history), np.asarray(self.jumps), np.array(last_x, copy=True))

    def result(self, options: SimOptions, model: mujoco.MjModel, cancelled: bool,
               nonfinite: bool = False) -> OptimizeResult:
        have = bool(self.step_q)
        return OptimizeResult(
            plan=self.plan, options=options, model=model, qpos_frames=self.qpos_frames,
            qpos_steps=np.concatenate(self.step_q) if have else np.zeros((0, 71)),
            qvel_steps=np.concatenate(self.step_v) if have else np.zeros((0, 54)),
            targets_steps=np.concatenate(self.step_u) if have else np.zeros((0, 16, 3)),
            loss_history=np.asarray(self.history), cancelled=cancelled, nonfinite=nonfinite,
            join_jumps_m=np.asarray(self.jumps), frames_done=self.last_stop + 1 if have else 0,
            guarded_windows=sorted(self.guarded), evaluations=self.evaluations,
            objective_calls=self.objective_calls, window_work=list(self.window_work))
