"""The compiled window objective: `WindowKernel` (the jitted loss + gradient of one window layout,
shared by every body of the same structure), `WindowObjective` (one setup's view of it) and the
process-wide caches of both; docs/method.md gives the loss."""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from . import quat, skeleton
from .settings import Settings
from .window_inputs import DecisionLayout, ModelConstants, WindowArgs, WindowPlan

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
#: deepest a foot may start in the floor (m) when the initial state is free: the settled first pose
#: (pipeline._settle_initial_height) starts 1 mm in contact. Unbounded, the search sank a Pose2Sim
#: body's first pose 7 cm into the floor (its kinematic feet floated 8 cm) and the contact
#: launched it: the root rose 9 cm in the first 5 frames (60 fps)
INIT_CONTACT_M = 0.001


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
        frame_dt = n * plan.dt_s  # s between frames

        def window_loss(x, args: WindowArgs, consts: ModelConstants):
            base_q0, base_v0, kin_q, mask = args.base_q0, args.base_v0, args.kin_q, args.mask
            foot_body, foot_fromto, foot_radius = consts.foot_body, consts.foot_fromto_m, consts.foot_radius_m
            shape = _Offsets(consts.offsets_m, consts.landmark_offsets_m)

            def foot_points(bp, bq):  # (N, P, 3): end-sphere bottoms of the foot capsules
                ends = jnp.stack([bp[:, foot_body] + quat.rotate(bq[:, foot_body], foot_fromto[:, :3]),
                                  bp[:, foot_body] + quat.rotate(bq[:, foot_body], foot_fromto[:, 3:])], 2)
                ends = ends - jnp.stack([jnp.zeros_like(foot_radius)] * 2 + [foot_radius], -1)[None, :, None]
                return ends.reshape(bp.shape[0], -1, 3)

            xk = layout.knots(x)
            dq, dv = layout.initial_offsets(x, args.free_init)
            b_pos, b_rot, b_joints = skeleton.split_qpos(base_q0)
            q0 = jnp.concatenate([
                b_pos + dq[:3],
                quat.mul(b_rot, quat.exp(dq[3:6])),
                quat.mul(b_joints, quat.exp(dq[6:].reshape(16, 3))).reshape(-1)])
            # a free initial state never starts with a foot deeper than INIT_CONTACT_M in the floor:
            # its root is lifted out (a fixed one, a continuous join's, is the predecessor's state)
            p0, r0, j0 = skeleton.split_qpos(q0[None])
            low0 = jnp.min(foot_points(*body_mod.forward_kinematics(shape, p0, r0, j0)[:2])[..., 2])
            q0 = q0.at[2].add(args.free_init * jax.nn.relu(-INIT_CONTACT_M - low0))
            v0 = base_v0 + dv
            k_pos, k_rot, k_joints = skeleton.split_qpos(kin_q)  # (F+1, 3), (F+1, 4), (F+1, 16, 4)
            # the whole target is filtered, not only the searched offset: on noisy input the kinematic
            # rotations jerk too, and a filtered offset left that jerk in the targets (docs/method.md)
            knots = sim.lowpass_knots(quat.log(k_joints) + xk, settings.target_lowpass)
            # a window after the first goes on from the target its predecessor reached at the join:
            # a free first knot stepped the targets there (Bandai walk: 3-7x the median change per
            # step, a jerk of the wrists and head at every join)
            knots = knots.at[0].set(args.pin_target * args.start_target + (1.0 - args.pin_target) * knots[0])
            u = sim.interpolate_knots(knots, n)
            qp, qv = self.rollout.rollout(q0, v0, u, consts.mx)
            qf = jnp.concatenate([q0[None], qp[n - 1:: n]], 0)
            vf = jnp.concatenate([v0[None], qv[n - 1:: n]], 0)
            s_pos, s_rot, jq = skeleton.split_qpos(qf)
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
                terms["slide"] = losses.slide_loss(foot_points(bpos, bquat), frame_dt)
            if w.smooth:
                terms["smooth"] = losses.smooth_loss(xk, frame_dt)
            if w.jerk:
                terms["jerk"] = losses.jerk_loss(lm, args.prev_landmarks_m, args.prev_weight, frame_dt)
            if w.landmark:
                lm_kin = body_mod.forward_kinematics(shape, k_pos, k_rot, k_joints)[2]
                terms["landmark"] = losses.landmark_loss(lm, lm_kin, mask)
            if w.root_vel:
                terms["root_vel"] = losses.root_velocity_loss(s_pos, k_pos, frame_dt)
            q_before = jnp.concatenate([q0[None], qp[:-1]], 0)
            v_before = jnp.concatenate([v0[None], qv[:-1]], 0)
            # soft join: moving the initial state off the predecessor's costs (0 in the first window)
            join = JOIN_POSE_WEIGHT * jnp.sum(dq ** 2) + JOIN_VEL_WEIGHT * jnp.sum(dv ** 2)
            return losses.total_loss(terms, w) + args.join_weight * join, (qf, vf, terms, u, q_before, v_before)

        from .traced_cache import CachedJit

        self.loss_fn = window_loss
        # what the traced program depends on besides its arguments' structure (traced_cache)
        self.program_key = (repr(options), repr(settings.loss_shape()), plan.frames, plan.steps_per_frame)
        self.vg = CachedJit(jax.value_and_grad(window_loss, has_aux=True), ("vg",) + self.program_key)
        self.fwd = jax.jit(window_loss)
        self.simulate = jax.jit(self.rollout.rollout)
        self.batched_vg = None
        self.rows_vg = None
        self.joints: dict = {}  # parallel.JointObjective per window layout

    def model_constants(self, model: mujoco.MjModel, setup: Setup) -> ModelConstants | None:
        """The ModelConstants of a model of this structure and its setup; None if the structure differs."""
        import jax
        import jax.numpy as jnp

        from . import sim

        mx = sim.put_model(model)  # static data canonical: one program for every body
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


#: compiled window kernels (and setups' objectives) kept per process, oldest dropped first: each
#: holds its XLA programs, and a long-running studio meets few layouts
KERNEL_CACHE_SIZE = 4
_KERNELS: list = []


def window_kernel(model: mujoco.MjModel, options: SimOptions, setup: Setup, settings: Settings,
                  plan: WindowPlan) -> tuple[WindowKernel, ModelConstants]:
    """(kernel, consts): a compiled WindowKernel that fits this model (made if none does) and the
    model's and setup's constants for it."""
    key = (options, settings.loss_shape(), plan.frames, plan.steps_per_frame)
    for k_key, kernel in _KERNELS:
        if k_key == key:
            consts = kernel.model_constants(model, setup)
            if consts is not None:
                return kernel, consts
    kernel = WindowKernel(model, options, settings, plan)
    while len(_KERNELS) >= KERNEL_CACHE_SIZE:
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

    def value_and_grad_rows(self, X: np.ndarray, args: WindowArgs, with_aux: bool = False) -> tuple:
        """Loss, gradient and per-frame states at M points of one window (vmap, args shared):
        X (M, n_vars) -> (f (M,), g (M, n_vars), qpos_frames (M, F+1, 71)), numpy, and with_aux the
        whole rollout aux of every row too (value_and_grad's aux with a leading M axis; numpy). A
        new M compiles anew, so callers keep M fixed (basin.batch_rows).

        The aux comes back from the same program either way: a search that keeps its best row's
        rollout needs no second, one-row program (on a GPU, tracing that one cost 13 s of a 96 s run)."""
        import jax

        k = self.kernel
        if k.rows_vg is None:
            from .traced_cache import CachedJit

            def one(x, args, consts):
                (f, aux), g = jax.value_and_grad(k.loss_fn, has_aux=True)(x, args, consts)
                return f, g, aux

            k.rows_vg = CachedJit(jax.vmap(one, in_axes=(0, None, None)), ("rows",) + k.program_key)
        f, g, aux = k.rows_vg(X, args, self.consts)
        if with_aux:
            aux = jax.tree_util.tree_map(np.asarray, aux)
            return np.asarray(f), np.asarray(g), aux[0], aux
        return np.asarray(f), np.asarray(g), np.asarray(aux[0])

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
    key = (setup.body.to_json(), setup.scene.to_json(), tuple(np.asarray(setup.intrinsics).tolist()),
           sim_options(settings, plan), settings.loss_shape(), plan.frames, plan.steps_per_frame)
    if key not in _OBJECTIVES:
        while len(_OBJECTIVES) >= KERNEL_CACHE_SIZE:
            _OBJECTIVES.pop(next(iter(_OBJECTIVES)))
        _OBJECTIVES[key] = WindowObjective(setup, settings, plan)
    return _OBJECTIVES[key]
