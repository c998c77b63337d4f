"""All windows of a clip optimised at once (the GPU path): one batched loss + gradient (vmap over
windows) with a continuity penalty that ties each window's initial state to its predecessor's state
at the join, one BFGS over all variables, basin hopping on the total. The final forward replay
follows Settings.join: "soft" keeps each window's own optimised initial state (the motion the
optimiser scored; the penalty keeps the jump at each join small, and join_jumps_m reports it);
"continuous" starts every window from its predecessor's simulated state, one continuous simulation
whose later windows drift from what was optimised (on the GPU, 4 s of Bandai walk after 5 BFGS
steps: MPJPE-G 1117 mm, the body fell; README, GPU).

On a CPU the sequential path (optimize.optimize) evaluates one window at a time; on a GPU the
batch costs about as much as one window (docs/ARCHITECTURE.md: latency-bound), so this is W times faster.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import basin
from .errors import Cancelled
from .optimize import (
    JOIN_POSE_WEIGHT,
    JOIN_VEL_WEIGHT,
    OptimizeResult,
    Progress,
    Settings,
    WindowPlan,
    _window_args,
    cached_objective,
    plan_windows,
)
from .stitch import Stitcher
from .window_inputs import WindowArgs

if TYPE_CHECKING:
    from .clip_setup import Setup
    from .optimize import WindowObjective
    from .window_inputs import ModelConstants


class JointObjective:
    def __init__(self, obj, plan: WindowPlan):
        import jax
        import jax.numpy as jnp

        from . import quat

        W = len(plan.starts)
        self.W = W
        offs = np.array([plan.starts[k + 1] - plan.starts[k] for k in range(W - 1)], int)
        loss_fn = obj.kernel.loss_fn

        def joint(X, bargs, consts):
            f, aux = jax.vmap(loss_fn, in_axes=(0, 0, None))(X, bargs, consts)
            qf, vf = aux[0], aux[1]
            total = jnp.sum(f)
            if W > 1:
                k = jnp.arange(W - 1)
                q_end, v_end = qf[k, offs], vf[k, offs]
                q_nxt, v_nxt = qf[1:, 0], vf[1:, 0]
                dp = jnp.sum((q_end[:, :3] - q_nxt[:, :3]) ** 2)
                qa = q_end[:, 3:].reshape(W - 1, 17, 4)
                qb = q_nxt[:, 3:].reshape(W - 1, 17, 4)
                dr = jnp.sum(quat.geodesic(qa, qb) ** 2)
                dv = jnp.sum((v_end - v_nxt) ** 2)
                total = total + JOIN_POSE_WEIGHT * (dp + dr) + JOIN_VEL_WEIGHT * dv
            return total, (f, qf, vf)

        self._joint = joint
        self._vg = jax.jit(jax.value_and_grad(joint, has_aux=True))
        self._rows_vg = None

    def __call__(self, X, bargs, consts):
        """X (W, n), bargs: the windows' stacked WindowArgs, consts: the setup's (WindowObjective)."""
        (f, aux), g = self._vg(X, bargs, consts)
        return float(f), np.asarray(g), aux

    def rows(self, X: np.ndarray, bargs: WindowArgs, consts: ModelConstants) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """M points of the whole clip at once: X (M, W, n) -> (f (M,), g (M, W, n), per-frame qpos
        (M, W, F+1, 71)), numpy. Compiles once per M (basin.batch_rows)."""
        import jax

        if self._rows_vg is None:
            def one(x, bargs, consts):
                (f, aux), g = jax.value_and_grad(self._joint, has_aux=True)(x, bargs, consts)
                return f, g, aux[1]

            self._rows_vg = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
        f, g, qf = self._rows_vg(X, bargs, consts)
        return np.asarray(f), np.asarray(g), np.asarray(qf)


def joint_objective(obj: WindowObjective, plan: WindowPlan) -> JointObjective:
    """The compiled JointObjective of this window objective's kernel and window layout, kept on the
    kernel so that a second run (the studio's next press, another clip of the same length) does
    not compile again."""
    key = tuple(plan.starts)
    cache = obj.kernel.joints
    if key not in cache:
        cache[key] = JointObjective(obj, plan)
    return cache[key]


def optimize_parallel(setup: Setup, settings: Settings, progress: Callable[[Progress], None] | None = None,
                      cancel: Callable[[], bool] | None = None) -> OptimizeResult:
    """All windows searched together (JointObjective), then replayed forward one after the other
    (module doc) and stitched as optimize.optimize stitches them; returns the same OptimizeResult.

    Unlike optimize.optimize there is no `objective`, `resume` or `on_window`: the windows finish
    together, so there is no last finished window to checkpoint or resume from. Progress reports
    the whole clip as one window (Progress.window 0 of 1); a cancel keeps the best point so far and
    still replays every window (frames_done is always T); nonfinite is never set and the fall
    guard does not run (guarded_windows is empty)."""
    T = setup.kin_qpos_frames.shape[0]
    plan = plan_windows(T, setup.fps, settings)
    obj = cached_objective(setup, settings, plan)
    W = len(plan.starts)
    joint = joint_objective(obj, plan)
    per = [_window_args(setup, plan, s, setup.kin_qpos_frames[s], setup.kin_qvel_frames[s], True) for s in plan.starts]
    bargs = WindowArgs.stack(per)
    n = obj.n_vars
    rng = np.random.default_rng(settings.seed)
    t0 = time.time()
    stitch = Stitcher(plan, setup.kin_qpos_frames)
    counters = {"basin": 0, "iter": 0}

    def on_best(ev):
        if progress is not None:
            progress(Progress(0, 1, counters["basin"], counters["iter"], ev.evaluations, ev.best_f, ev.best_f,
                              stitch.preview(zip(plan.starts, ev.best_frames)), time.time() - t0))

    def on_step(basin_index, steps_taken):
        counters["basin"], counters["iter"] = basin_index, steps_taken
        stitch.history.append(ev.best_f)

    def perturb(x, rng):
        x = x.copy()
        x.reshape(W, n)[:, obj.layout.knot_slice] += rng.normal(0, settings.basin_stepsize_rad, (W, obj.n_knot))
        return x

    def single(x):
        f, g, aux = joint(x.reshape(W, n), bargs, obj.consts)
        return f, g.reshape(-1), np.asarray(aux[1]), None

    def rows(X):
        f, g, qf = joint.rows(X.reshape(len(X), W, n), bargs, obj.consts)
        return f, g.reshape(len(X), -1), qf

    ev = basin.Evaluator(single, rows, basin.batch_rows(settings), cancel, on_best)
    cancelled = False
    try:
        basin.basin_hopping(ev, np.zeros(W * n), settings, rng, perturb, on_step)
    except Cancelled:
        cancelled = True
    best_f = ev.best_f
    stitch.evaluations, stitch.objective_calls = ev.evaluations, ev.calls
    X = (ev.best_x if ev.best_x is not None else np.zeros(W * n)).reshape(W, n)

    # replay: soft joins keep each window's optimised start; continuous joins start window k from
    # window k-1's simulated state at the join
    soft = settings.join == "soft"
    for k, s in enumerate(plan.starts):
        args = per[k] if (k == 0 or soft) else _window_args(setup, plan, s, *stitch.state_at(s), False)
        _, aux = obj.value(X[k], args)
        stitch.keep(s, plan.starts[k + 1] if k + 1 < W else s + plan.frames, aux, joined=k > 0 and soft)
    if progress is not None:
        progress(Progress(0, 1, counters["basin"], counters["iter"], ev.evaluations, best_f, best_f,
                          stitch.qpos_frames.copy(), time.time() - t0))
    return stitch.result(obj.options, obj.model, cancelled)
