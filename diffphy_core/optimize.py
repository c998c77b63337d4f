"""Windowed Basin-BFGS over PD targets and the initial state (paper §3.4-3.6).

Each window covers F frames (window_steps rounded to whole frames). Variables per window:
  - PD-target offsets at every video frame (F+1 knots x 16 joints x 3, radians) from the kinematic
    joint rotations; linearly interpolated to the simulation steps between frames. One knot per
    frame instead of per step keeps BFGS's curvature pairs small (48 (F+1) + 108 variables
    instead of 48 S) while the targets stay far smoother than the PD response time.
  - initial-state offsets: root position (3, m), root and joint rotations (3 + 48, rad), and
    velocities (54) from the kinematic pose and its finite-difference velocity.
Windows run in order; window k > 0 starts from the simulated state of window k-1 at its first frame
(continuous joins: its initial state is not a variable, one continuous simulation with no seam;
soft joins: it may move off that state at a penalty). Overlapping windows give each window a
look-ahead past the join.
Local search: BFGS with a backtracking line search (`bfgs`; scipy's Wolfe search stalls on the
contact kinks); global: basin hopping with the Metropolis criterion (`basin`, own loop, so progress
and cancel reach every evaluation). Several basin candidates and line-search trial points can go to
the objective in one batched call (Settings.basin_candidates, line_search_trials; for a GPU).
"""
from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import basin, quat, skeleton
from .errors import Cancelled

# Settings and the presets live in settings.py; optimize hands them on, so `optimize.Settings`,
# `optimize.PRESETS` keep working for the CLI, the studio and scripts written against them
from .settings import DEFAULT_PRESET, FIRST_GUESSES, JOINS, PRESETS, Settings, settings_with  # noqa: F401
from .stitch import Checkpoint, OptimizeResult, Stitcher
from .window_inputs import N_INIT, DecisionLayout, ModelConstants, WindowArgs, WindowPlan

if TYPE_CHECKING:
    import jax
    import mujoco

    from .body import BodyShape
    from .clip_setup import Setup
    from .sim import SimOptions


#: the join penalty (soft joins; parallel mode): JOIN_POSE_WEIGHT per m^2 of root position and
#: rad^2 of rotation, JOIN_VEL_WEIGHT per (m/s)^2 and (rad/s)^2 of velocity, between a window's
#: initial state and its predecessor's state at the join
JOIN_POSE_WEIGHT = 100.0
JOIN_VEL_WEIGHT = 0.01


def first_guess_knots(setup: Setup, settings: Settings, model: mujoco.MjModel) -> np.ndarray:
    """(T, 16, 3) rad: the PD-target offsets each window's search starts from (Settings.first_guess)."""
    T = setup.kin_qpos_frames.shape[0]
    if settings.first_guess == "kinematic":
        return np.zeros((T, skeleton.N_JOINTS, 3))
    from . import feedforward

    return feedforward.feedforward_offsets(model, setup.kin_qpos_frames, setup.fps, settings.kp,
                                           setup.scene.friction)[0]


def smooth_noise(rng: np.random.Generator, frames: int, dims: int, std: float, sigma_frames: float) -> np.ndarray:
    """(frames, dims) Gaussian noise of standard deviation std, low-passed over frames (sigma in
    frames; 0 = white) and rescaled to keep std."""
    e = rng.normal(0.0, 1.0, (frames, dims))
    if sigma_frames > 0 and frames > 1:
        from scipy.ndimage import gaussian_filter1d

        e = gaussian_filter1d(e, sigma_frames, axis=0, mode="nearest")
        e = e / max(float(e.std()), 1e-12)
    return std * e


def window_start_point(n_vars: int, plan: WindowPlan, start: int, guess: np.ndarray,
                       prev: tuple[int, np.ndarray] | None) -> np.ndarray:
    """A window's first point: its knots from the first guess (T, 16, 3), those it shares with the
    previous window (prev = (its start, its best x)) from that solution; initial-state offsets 0."""
    F = plan.frames
    layout = DecisionLayout(F)
    x0 = np.zeros(n_vars)
    knots = guess[start: start + F + 1].copy()
    if prev is not None:
        p_start, p_x = prev
        shift = start - p_start
        shared = F + 1 - shift
        if 0 < shared:
            knots[:shared] = layout.knots(p_x)[shift:]
    x0[layout.knot_slice] = knots.reshape(-1)
    return x0


@dataclasses.dataclass
class Progress:
    window: int  # 0-based
    n_windows: int
    basin: int  # 0-based local search in this window (the first of its round when basins are batched)
    iteration: int  # BFGS steps taken in this basin round, summed over its batched searches
    evaluations: int  # loss evaluations in this window so far
    loss: float  # loss of the latest evaluation
    best_loss: float  # best loss of this window so far
    qpos_frames: np.ndarray | None  # (T, 71) best motion so far for the whole clip (kinematic past it)
    elapsed_s: float = 0.0


def plan_windows(n_frames: int, fps: float, settings: Settings) -> WindowPlan:
    n = max(1, int(round(1.0 / (fps * settings.sim_dt_s))))
    dt = 1.0 / (fps * n)
    F = max(1, settings.window_steps // n)
    F = min(F, n_frames - 1)
    stride = max(1, F - settings.overlap_frames)
    starts = list(range(0, max(1, n_frames - 1 - F) + 1, stride))
    if starts[-1] + F < n_frames - 1:
        starts.append(n_frames - 1 - F)
    return WindowPlan(n, dt, F, starts)


class WindowKernel:
    """The jitted loss + gradient of one window layout, shared by every setup whose model has the
    same structure (joints, capsules, boxes) under the same settings.

    What depends on the person and the camera (the MJX model's numbers: capsule sizes, masses,
    inertias; bone and landmark offsets; camera pose and intrinsics) is an argument, `consts`, not
    a constant baked into the program: a new clip reuses the compiled code in memory, and its
    program text, hence its persistent-cache key, is the same as the last clip's.

    loss_fn(x (n_vars,), args: WindowArgs, consts: ModelConstants) -> (loss, aux); x is laid out
    as `layout` (window_inputs.DecisionLayout) says."""

    def __init__(self, model: mujoco.MjModel, options: SimOptions, settings: Settings, plan: WindowPlan) -> None:
        import jax
        import jax.numpy as jnp

        from . import body as body_mod
        from . import losses, sim

        jax.config.update("jax_enable_x64", True)
        self.options, self.plan = options, plan
        self.rollout = sim.MjxRollout(model, options)
        self.treedef = jax.tree_util.tree_structure(self.rollout.mx)
        F, n = plan.frames, plan.steps_per_frame
        self.layout = layout = DecisionLayout(F)
        self.n_knot, self.n_vars = layout.n_knot, layout.n_vars
        limits = jnp.asarray(skeleton.joint_limits_array())
        w = settings.weights()

        def window_loss(x, args: WindowArgs, consts: ModelConstants):
            base_q0, base_v0, kin_q, mask = args.base_q0, args.base_v0, args.kin_q, args.mask
            foot_body, foot_fromto, foot_radius = consts.foot_body, consts.foot_fromto_m, consts.foot_radius_m
            xk = layout.knots(x)
            dq, dv = layout.initial_offsets(x, args.free_init)
            b_pos, b_rot, b_joints = skeleton.split_qpos(base_q0)
            q0 = jnp.concatenate([
                b_pos + dq[:3],
                quat.mul(b_rot, quat.exp(dq[3:6])),
                quat.mul(b_joints, quat.exp(dq[6:].reshape(16, 3))).reshape(-1)])
            v0 = base_v0 + dv
            k_pos, k_rot, k_joints = skeleton.split_qpos(kin_q)  # (F+1, 3), (F+1, 4), (F+1, 16, 4)
            knots = quat.log(k_joints) + xk
            u = sim.interpolate_knots(knots, n)
            qp, qv = self.rollout.rollout(q0, v0, u, consts.mx)
            qf = jnp.concatenate([q0[None], qp[n - 1:: n]], 0)
            vf = jnp.concatenate([v0[None], qv[n - 1:: n]], 0)
            s_pos, s_rot, jq = skeleton.split_qpos(qf)
            shape = _Offsets(consts.offsets_m, consts.landmark_offsets_m)
            bpos, bquat, lm = body_mod.forward_kinematics(shape, s_pos, s_rot, jq)
            rot_sim = jnp.concatenate([s_rot[:, None], jq], 1)
            rot_kin = jnp.concatenate([k_rot[:, None], k_joints], 1)
            terms = {
                "root": losses.root_loss(s_pos, k_pos),
                "joint": losses.joint_loss(rot_sim, rot_kin, mask),
                "image": losses.image_loss(lm, args.keypoints_2d, args.confidence, mask, consts.camera_from_world,
                                           consts.intrinsics),
                "limit": losses.limit_loss(jq, limits),
            }
            if w.slide:
                ends = jnp.stack([bpos[:, foot_body] + quat.rotate(bquat[:, foot_body], foot_fromto[:, :3]),
                                  bpos[:, foot_body] + quat.rotate(bquat[:, foot_body], foot_fromto[:, 3:])], 2)
                ends = ends - jnp.stack([jnp.zeros_like(foot_radius)] * 2 + [foot_radius], -1)[None, :, None]
                terms["slide"] = losses.slide_loss(ends.reshape(F + 1, -1, 3))
            if w.smooth:
                terms["smooth"] = losses.smooth_loss(xk)
            if w.jerk:
                terms["jerk"] = losses.jerk_loss(lm)
            if w.landmark:
                lm_kin = body_mod.forward_kinematics(shape, k_pos, k_rot, k_joints)[2]
                terms["landmark"] = losses.landmark_loss(lm, lm_kin, mask)
            if w.root_vel:
                v_kin = losses.kinematic_root_velocity(k_pos, n * plan.dt_s)
                terms["root_vel"] = losses.root_velocity_loss(vf[:, :3], v_kin)
            q_before = jnp.concatenate([q0[None], qp[:-1]], 0)
            v_before = jnp.concatenate([v0[None], qv[:-1]], 0)
            # soft join: moving the initial state off the predecessor's costs (0 in the first window)
            join = JOIN_POSE_WEIGHT * jnp.sum(dq ** 2) + JOIN_VEL_WEIGHT * jnp.sum(dv ** 2)
            return losses.total_loss(terms, w) + args.join_weight * join, (qf, vf, terms, u, q_before, v_before)

        self.loss_fn = window_loss
        self.vg = jax.jit(jax.value_and_grad(window_loss, has_aux=True))
        self.fwd = jax.jit(window_loss)
        self.simulate = jax.jit(self.rollout.rollout)
        self.batched_vg = None
        self.rows_vg = None
        self.joints: dict = {}  # parallel.JointObjective per window layout

    def model_constants(self, model: mujoco.MjModel, setup: Setup) -> ModelConstants | None:
        """The ModelConstants of a model of this structure and its setup; None if the structure differs."""
        import jax
        import jax.numpy as jnp
        from mujoco import mjx

        from . import sim

        mx = mjx.put_model(model)
        # MJX keeps geom bounding radii for height fields as static (trace-time) data; with no height
        # field they are never read, and taking the template's keeps the program the same
        mx = mx.replace(_impl=mx._impl.replace(geom_rbound_hfield=self.rollout.mx._impl.geom_rbound_hfield))
        if np.dtype(self.options.dtype) != np.float64:
            mx = sim._cast_floats(mx, np.dtype(self.options.dtype))
        if jax.tree_util.tree_structure(mx) != self.treedef:
            return None
        feet = self.foot_capsules(setup.body)
        return ModelConstants(
            mx=mx, offsets_m=jnp.asarray(setup.body.offsets_m), landmark_offsets_m=jnp.asarray(setup.body.landmark_offsets_m),
            camera_from_world=jnp.asarray(setup.scene.camera_from_world), intrinsics=jnp.asarray(setup.intrinsics),
            foot_body=jnp.asarray(np.asarray(setup.body.capsule_body)[feet]),
            foot_fromto_m=jnp.asarray(np.asarray(setup.body.capsule_fromto_m)[feet]),
            foot_radius_m=jnp.asarray(np.asarray(setup.body.capsule_radius_m)[feet]))

    @staticmethod
    def foot_capsules(shape: BodyShape) -> np.ndarray:
        """Indices of the foot capsules (the l_ankle / r_ankle bodies'), the points of L_s."""
        ids = [skeleton.BODIES.index(b) for b in ("l_ankle", "r_ankle")]
        return np.flatnonzero(np.isin(np.asarray(shape.capsule_body), ids))


@dataclasses.dataclass
class _Offsets:
    """What body.forward_kinematics reads of a BodyShape, as traced arrays."""

    offsets_m: object
    landmark_offsets_m: object


_KERNELS: list = []


def window_kernel(model: mujoco.MjModel, options: SimOptions, setup: Setup, settings: Settings,
                  plan: WindowPlan) -> tuple[WindowKernel, ModelConstants]:
    """(kernel, consts): a compiled WindowKernel that fits this model (made if none does) and the
    model's and setup's constants for it."""
    key = (options, settings.weights(), plan.frames, plan.steps_per_frame)
    for k_key, kernel in _KERNELS:
        if k_key == key:
            consts = kernel.model_constants(model, setup)
            if consts is not None:
                return kernel, consts
    kernel = WindowKernel(model, options, settings, plan)
    while len(_KERNELS) >= 4:
        _KERNELS.pop(0)
    _KERNELS.append((key, kernel))
    return kernel, kernel.model_constants(model, setup)


def sim_options(settings: Settings, plan: WindowPlan) -> SimOptions:
    """The simulation options of a run: the plan's step and the settings' gains and speed knobs."""
    from . import sim

    return sim.SimOptions(dt_s=plan.dt_s, kp=settings.kp, kd=settings.kd, solver_iterations=settings.solver_iterations,
                          contact=settings.contact, dtype=settings.dtype, max_contacts=settings.max_contacts)


class WindowObjective:
    """Loss + gradient of one window of this setup; reused for every window of a clip (same shapes).
    The compiled code is a shared WindowKernel; options overrides the SimOptions that the settings
    give (the speed benchmark's knobs)."""

    def __init__(self, setup: Setup, settings: Settings, plan: WindowPlan, options: SimOptions | None = None) -> None:
        from . import sim

        self.setup, self.settings, self.plan = setup, settings, plan
        self.options = options or sim_options(settings, plan)
        self.model = sim.build_model(setup.body, setup.scene, self.options)
        self.kernel, self.consts = window_kernel(self.model, self.options, setup, settings, plan)
        self.layout = self.kernel.layout
        self.n_knot, self.n_vars = self.layout.n_knot, self.layout.n_vars

    def value_and_grad_rows(self, X: np.ndarray, args: WindowArgs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Loss, gradient and per-frame states at M points of one window (vmap, args shared):
        X (M, n_vars) -> (f (M,), g (M, n_vars), qpos_frames (M, F+1, 71)), numpy. A new M
        compiles anew, so callers keep M fixed (basin.batch_rows)."""
        import jax

        k = self.kernel
        if k.rows_vg is None:
            def one(x, args, consts):
                (f, aux), g = jax.value_and_grad(k.loss_fn, has_aux=True)(x, args, consts)
                return f, g, aux[0]

            k.rows_vg = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
        f, g, qf = k.rows_vg(X, args, self.consts)
        return np.asarray(f), np.asarray(g), np.asarray(qf)

    def batched_value_and_grad(self, X: np.ndarray, batched_args: WindowArgs) -> tuple[jax.Array, jax.Array]:
        """Loss and gradient of B independent problems at once (vmap): X (B, n_vars), every field of
        batched_args with a leading B axis. Returns (f (B,), g (B, n_vars)); the aux rollouts stay
        on the device."""
        import jax

        k = self.kernel
        if k.batched_vg is None:
            k.batched_vg = jax.jit(jax.vmap(jax.value_and_grad(lambda x, a, c: k.loss_fn(x, a, c)[0]),
                                            in_axes=(0, 0, None)))
        return k.batched_vg(X, batched_args, self.consts)

    def simulate(self, qpos0: np.ndarray, qvel0: np.ndarray, targets: np.ndarray) -> tuple[jax.Array, jax.Array]:
        """This setup's PD rollout (sim.MjxRollout.rollout), jitted: (S, 71), (S, 54) after each step."""
        return self.kernel.simulate(qpos0, qvel0, targets, self.consts.mx)

    def value_and_grad(self, x: np.ndarray, args: WindowArgs) -> tuple[float, np.ndarray, tuple]:
        (f, aux), g = self.kernel.vg(x, args, self.consts)
        return float(f), np.asarray(g), aux

    def value(self, x: np.ndarray, args: WindowArgs) -> tuple[float, tuple]:
        f, aux = self.kernel.fwd(x, args, self.consts)
        return float(f), aux


_OBJECTIVES: dict = {}


def cached_objective(setup: Setup, settings: Settings, plan: WindowPlan) -> WindowObjective:
    """A compiled WindowObjective for this body, scene, camera and settings, reused within the
    process (the studio's second run, the next clip of a batch with the same body); the persistent
    JAX cache serves repeats across processes."""
    compile_fields = (settings.kp, settings.kd, settings.w_root, settings.w_joint, settings.w_image,
                      settings.w_limit, settings.w_slide, settings.w_smooth, settings.w_jerk, settings.w_root_vel, settings.w_landmark,
                      settings.solver_iterations, settings.contact, settings.dtype,
                      settings.max_contacts)
    key = (setup.body.to_json(), setup.scene.to_json(), tuple(np.asarray(setup.intrinsics).tolist()),
           compile_fields, plan.frames, plan.steps_per_frame, plan.dt_s)
    if key not in _OBJECTIVES:
        while len(_OBJECTIVES) >= 4:
            _OBJECTIVES.pop(next(iter(_OBJECTIVES)))
        _OBJECTIVES[key] = WindowObjective(setup, settings, plan)
    return _OBJECTIVES[key]


def _single(obj: WindowObjective, x, args):
    """basin.Evaluator's one-row call: (f, g, per-frame qpos, the rollout aux)."""
    f, g, aux = obj.value_and_grad(x, args)
    return f, g, aux[0], aux


def _window_args(setup, plan: WindowPlan, start: int, base_q0, base_v0, free_init: bool,
                 join_weight: float = 0.0) -> WindowArgs:
    """The loss's per-window arguments: initial state (base + offsets where free_init), the
    window's kinematic poses, 2D keypoints, confidences, good-frame mask, and the weight of the
    join penalty on the initial-state offsets (1 for a soft join, else 0)."""
    sl = slice(start, start + plan.frames + 1)
    mask = (~setup.bad_frames[sl]).astype(np.float64)
    return WindowArgs(base_q0=np.asarray(base_q0), base_v0=np.asarray(base_v0),
                      free_init=np.float64(1.0 if free_init else 0.0), kin_q=setup.kin_qpos_frames[sl],
                      keypoints_2d=setup.keypoints_2d[sl], confidence=setup.confidence[sl], mask=mask,
                      join_weight=np.float64(join_weight))


def run_fingerprint(setup: Setup, settings: Settings, plan: WindowPlan) -> str:
    """Hash of everything a window's result depends on (inputs, body, scene, settings but the
    optimiser mode, plan): a checkpoint resumes only the run that wrote it."""
    import hashlib

    h = hashlib.sha256()
    fields = {k: v for k, v in dataclasses.asdict(settings).items() if k != "mode"}
    h.update(repr((sorted(fields.items()), dataclasses.astuple(plan))).encode())
    h.update(setup.body.to_json().encode())
    h.update(setup.scene.to_json().encode())
    for a in (setup.kin_qpos_frames, setup.kin_qvel_frames, setup.keypoints_2d, setup.confidence,
              setup.bad_frames, np.asarray(setup.intrinsics)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def optimize(setup: Setup, settings: Settings, progress: Callable[[Progress], None] | None = None,
             cancel: Callable[[], bool] | None = None, objective: WindowObjective | None = None,
             resume: Checkpoint | None = None, on_window: Callable[[Checkpoint], None] | None = None) -> OptimizeResult:
    """Run windowed Basin-BFGS, one window after the other (`_solve_window`). Returns the stitched
    per-step qpos/qvel/targets, per-frame qpos, loss history and whether it was cancelled
    (stitch.OptimizeResult). Cancel keeps the best result so far (the rest of the clip is then
    simulated with the kinematic targets).

    on_window receives a Checkpoint after each finished window; `resume` (one such checkpoint of
    the same run) skips the windows it holds. Each window draws its basin-hopping perturbations
    from its own seed, so a resumed run gives exactly the uninterrupted run's result."""
    from .errors import InputError

    if settings.join not in JOINS:
        raise InputError(None, f"unknown window join {settings.join!r}.", f"use one of {', '.join(JOINS)}.", "join")
    if settings.first_guess not in FIRST_GUESSES:
        raise InputError(None, f"unknown first guess {settings.first_guess!r}.",
                         f"use one of {', '.join(FIRST_GUESSES)}.", "first_guess")
    T = setup.kin_qpos_frames.shape[0]
    plan = plan_windows(T, setup.fps, settings)
    obj = objective or cached_objective(setup, settings, plan)
    guess = first_guess_knots(setup, settings, obj.model)
    prev: tuple[int, np.ndarray] | None = None
    fingerprint = run_fingerprint(setup, settings, plan) if (resume is not None or on_window is not None) else ""
    t0 = time.time()
    stitch = Stitcher(plan, setup.kin_qpos_frames)
    first = 0
    if resume is not None:
        if resume.fingerprint != fingerprint:
            raise InputError("checkpoint", "the checkpoint was written by a run with other inputs or settings.",
                             "run with the same estimates, scene and settings, or start afresh without resuming.")
        first = resume.windows_done
        if first and settings.warm_start and resume.last_x.size:
            prev = (plan.starts[first - 1], resume.last_x)
        stitch = Stitcher.resumed(plan, resume)
    cancelled = nonfinite = False
    for wi in range(first, len(plan.starts)):
        x_best, cancelled, nonfinite = _solve_window(obj, setup, settings, plan, wi, stitch, guess,
                                                     prev if settings.warm_start else None, progress, cancel, t0)
        prev = (plan.starts[wi], x_best)
        if cancelled or nonfinite:
            break
        if on_window is not None:
            on_window(stitch.checkpoint(fingerprint, wi + 1, x_best))
    return stitch.result(obj.options, obj.model, cancelled, nonfinite)


def _solve_window(obj: WindowObjective, setup, settings: Settings, plan: WindowPlan, wi: int, stitch: Stitcher,
                  guess: np.ndarray, prev: tuple[int, np.ndarray] | None, progress, cancel,
                  t0: float) -> tuple[np.ndarray, bool, bool]:
    """Basin-hop window wi (its start from the first guess and, warm-started, prev = (previous
    window's start, its best x)), then keep its frames up to the next window's start in stitch.
    Returns (its best point, cancelled, nonfinite); a non-finite window keeps nothing."""
    start = plan.starts[wi]
    rng = np.random.default_rng([settings.seed, wi])
    soft = wi > 0 and settings.join == "soft"
    free = wi == 0 or soft
    if wi > 0:
        base_q0, base_v0 = stitch.state_at(start)
    else:
        base_q0, base_v0 = setup.kin_qpos_frames[0], setup.kin_qvel_frames[0]
    args = _window_args(setup, plan, start, base_q0, base_v0, free, 1.0 if soft else 0.0)
    counters = {"basin": 0, "iter": 0}

    def on_best(ev):
        if progress is not None:
            progress(Progress(wi, len(plan.starts), counters["basin"], counters["iter"], ev.evaluations,
                              ev.best_f, ev.best_f, stitch.preview([(start, ev.best_frames)]), time.time() - t0))

    def on_step(basin_index, steps_taken):
        counters["basin"], counters["iter"] = basin_index, steps_taken
        stitch.history.append(ev.best_f)

    layout = obj.layout

    def perturb(x, rng):
        x = x.copy()
        x[layout.knot_slice] += smooth_noise(rng, plan.frames + 1, 48, settings.basin_stepsize_rad,
                                             settings.basin_smooth_frames).reshape(-1)
        if free:
            x[layout.init_slice] += rng.normal(0, 0.1 * settings.basin_stepsize_rad, N_INIT)
        return x

    mask = None
    if not free:
        mask = np.ones(obj.n_vars)
        mask[layout.init_slice] = 0.0
    ev = basin.Evaluator(lambda x: _single(obj, x, args), lambda X: obj.value_and_grad_rows(X, args),
                         basin.batch_rows(settings), cancel, on_best, mask)
    x0 = window_start_point(obj.n_vars, plan, start, guess, prev)
    kin_root = args.kin_q[:, :3]
    guard_round = dataclasses.replace(settings, basin_steps=1)
    cancelled = False
    try:
        basin.basin_hopping(ev, x0, settings, rng, perturb, on_step)
        for extra in range(settings.guard_rounds if settings.guard_root_m > 0 else 0):
            if ev.best_frames is None or window_root_error_m(ev.best_frames, kin_root) <= settings.guard_root_m:
                break
            stitch.guarded.add(wi)
            # one more local search from the best point with fresh curvature pairs: the window's
            # search had stalled (a line search that failed on a contact kink, or curvature pairs
            # of the basin it left). No perturbation: on 4 s of Bandai walk, searches from
            # perturbed starts (0.05 or 0.1 rad) never ended below the best point in these rounds
            basin.basin_hopping(ev, ev.best_x, guard_round, np.random.default_rng([settings.seed, wi, extra + 1]),
                                perturb, on_step)
    except Cancelled:
        cancelled = True
    best_f, best_aux = ev.best_f, ev.best_aux
    if best_aux is None:
        # a batched search keeps no rollouts: simulate its best point (or, cancelled before the
        # first evaluation, the start point)
        if ev.best_x is None:
            # loss + gradient, not the forward alone: that one may never have been compiled, and
            # compiling it made a cancel between windows take 16 s in the studio
            best_f, _, best_aux = obj.value_and_grad(x0, args)
        else:
            best_aux = obj.value_and_grad(ev.best_x, args)[2]
    x_best = np.asarray(ev.best_x if ev.best_x is not None else x0)
    if not np.isfinite(best_f):
        # every point of this window simulated to NaN/inf: keep the finished windows (the rest of
        # the clip stays kinematic, as after a cancel) and say so, rather than go on from NaN
        return x_best, cancelled, True
    # keep this window up to the next window's start (or to its end for the last one)
    stop = plan.starts[wi + 1] if wi + 1 < len(plan.starts) and not cancelled else start + plan.frames
    stitch.keep(start, stop, best_aux, joined=soft)
    if progress is not None:
        progress(Progress(wi, len(plan.starts), counters["basin"], counters["iter"], ev.evaluations,
                          best_f, best_f, stitch.qpos_frames.copy(), time.time() - t0))
    return x_best, cancelled, False


def window_root_error_m(qpos_frames: np.ndarray, kin_root_m: np.ndarray) -> float:
    """Largest distance (m) of a window's simulated root, qpos_frames (F+1, 71), from the kinematic
    root (F+1, 3) over its frames: what the fall guard compares with Settings.guard_root_m."""
    return float(np.max(np.linalg.norm(np.asarray(qpos_frames)[:, :3] - kin_root_m, axis=-1)))

