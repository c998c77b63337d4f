"""PD-controlled physics of the body in the scene: model building, the differentiable MJX rollout,
and a MuJoCo C replay that measures kinetics (torques, contact forces).

PD control (paper §3.2): tau = kp * log(q^-1 ⊗ exp(q̂)) - kd * qdot per ball joint. The kd term is
the joints' `damping`, which MuJoCo integrates implicitly (Euler with eulerdamp); explicit kd
blows up within a few steps on the light hand/foot links (docs/ARCHITECTURE.md). The kp term is computed in
JAX and written to qfrc_applied. No residual forces act on the root.
"""
from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

import numpy as np

from . import quat, skeleton
from .body import BodyShape, body_spec
from .scene import Scene

if TYPE_CHECKING:
    import jax
    import mujoco
    from jax.typing import ArrayLike
    from mujoco import mjx

logging.getLogger("mujoco").setLevel(logging.ERROR)


#: resistance of a contact to twisting about its normal, as a length: torque <= this x normal force
#: (MuJoCo's condim 4; 0 = point contacts, condim 3). A point contact has none, so a body standing
#: on one capsule spun freely about the vertical (on a hop clip its heading drifted 50-70 degrees
#: off the mocap's). A sole's patch of radius a under Coulomb friction mu resists up to
#: (2/3) mu a N: 0.02 m for a ~ 4 cm at mu 0.8
TORSIONAL_FRICTION_M = 0.02

#: rotor inertia (kg m^2) added to every joint axis, at least: it steadies the light distal links
#: at millisecond steps (the paper's 1 ms with kp 200)
ARMATURE_MIN_KG_M2 = 0.01
#: the PD's stiffness is applied explicitly, once per step; on a joint of rotational inertia I it
#: is stepped without chatter while kp dt^2 / I stays near 0.5 or below. Above it the feet chatter
#: on the ground: with the fast preset's kp 1000 and 4.8 ms steps (kp dt^2 / 0.01 = 2.3), a body
#: holding one pose on the floor bounced at 10 Hz, its ground force swinging 0.44-0.82 body weights
#: (standard deviation) and its root's acceleration 3.6-6.1 m/s^2 RMS at 30 fps; quartering the step
#: or an armature of 0.05 (ratio 0.45) brought that to 0.00-0.16 body weights and 0.05-1.5 m/s^2.
#: 0.25 leaves a factor of 2 of margin; against 0.5, one run each on clean Bandai walk / run: TV
#: 0.147 / 0.302 -> 0.136 / 0.292 m, foot skate 0.8 / 0.0 -> 0.0 / 0.0 % (docs/method.md, Body)
ARMATURE_STEP_RATIO = 0.25


def stable_armature(kp: float, dt_s: float) -> float:
    """Armature (kg m^2) that keeps kp dt^2 / armature <= ARMATURE_STEP_RATIO, and at least
    ARMATURE_MIN_KG_M2: kp in N m / rad, dt_s the simulation step (s)."""
    return max(ARMATURE_MIN_KG_M2, float(kp) * float(dt_s) ** 2 / ARMATURE_STEP_RATIO)


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """Simulation constants. Defaults: the paper's kp/kd and ground friction, MJX Newton solver
    with up to 10 iterations (docs/ARCHITECTURE.md: 1 iteration chatters; 4 left the demo window's solve
    unconverged: its loss moved 1.1 % from 4 to 10 iterations and not at all from 10 to 30) and
    an implicit gradient through it."""

    dt_s: float = 0.001
    kp: float = 200.0  # N m / rad
    kd: float = 5.0  # N m s / rad
    solver_iterations: int = 10
    ls_iterations: int = 4
    armature: float | None = None  # kg m^2 on every joint axis; None: stable_armature(kp, dt_s)
    friction: float = 0.8
    torsional_friction_m: float = TORSIONAL_FRICTION_M
    contact: str = "all"  # which capsules collide with the world: body.CONTACT_SETS
    # MJX only: keep the max_contacts deepest contact points per step (0 = every capsule-world pair,
    # two points per capsule). The constraint rows MJX solves scale with it; MuJoCo C ignores it, so
    # C replays agree while no more than this many points touch at once.
    max_contacts: int = 0
    # ---- speed knobs of the MJX rollout (MjxRollout); defaults keep the original behaviour
    dtype: str = "float64"  # "float32": the rollout runs in single precision (inputs/outputs cast)
    remat_every: int = 1  # jax.checkpoint a block of this many steps; 0 = no checkpoint (memory grows with S)
    # what the checkpoints keep besides their inputs (REMAT_KEEPS): "solution" the contact solver's
    # result (mjx_solver.keep_solution), so reverse mode does not solve each step's contacts again;
    # "none" recomputes everything; "auto": "solution" on a GPU, "none" elsewhere. On the 2-core CPU
    # the default window's loss + gradient took 0.182 against 0.214 s (two runs, README "Speed"),
    # but 4 s of Bandai walk ran no faster (5.3 against 5.5 s a window) and its results moved by
    # rounding (19.0 against 12.9 mm, one run each), so the CPU keeps the tables' arithmetic
    remat_keep: str = "auto"
    # how the solver's fixed-trip loops skip converged trips (mjx_solver.LOOPS): "cond" branches,
    # "select" computes every trip and keeps the converged value (no host sync on a GPU), "while"
    # stops at convergence in the implicit gradient's forward-only solve; "auto": "while" on a GPU,
    # "cond" elsewhere
    solver_loop: str = "auto"
    # how reverse mode goes through the constraint solver (mjx_solver.GRADIENTS): "unrolled" back
    # through its fixed trips; "implicit" one linear solve with the Hessian at the solution
    # (implicit function theorem), the forward unchanged. Equal to 1e-14 once the solve has
    # converged; on one H200 the default window's loss + gradient took 0.256 s against 0.480 s
    # unrolled (4 iterations, README "Speed")
    solver_gradient: str = "implicit"

    @property
    def armature_kg_m2(self) -> float:
        """The armature the model gets: the one given, else the stable minimum for kp and dt_s."""
        return stable_armature(self.kp, self.dt_s) if self.armature is None else float(self.armature)


def world_contact(friction: float, torsional_friction_m: float = TORSIONAL_FRICTION_M) -> dict:
    """condim and friction of the world's geoms (ground, boxes) that the body's capsules touch:
    Coulomb friction, torsion (condim 4 unless torsional_friction_m is 0) and MuJoCo's rolling default."""
    return dict(condim=4 if torsional_friction_m > 0 else 3, friction=[float(friction), torsional_friction_m, 0.0001])


def build_spec(body: BodyShape, scene: Scene, options: SimOptions) -> mujoco.MjSpec:
    """MjSpec of body + ground plane (z = 0) + scene boxes, with options applied."""
    import mujoco

    spec = body_spec(body, kd=options.kd, armature=options.armature_kg_m2, friction=scene.friction,
                     contact=options.contact)
    spec.option.timestep = options.dt_s
    spec.option.iterations = options.solver_iterations
    spec.option.ls_iterations = options.ls_iterations
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    if options.max_contacts < 0:
        raise ValueError(f"SimOptions.max_contacts: {options.max_contacts} must be >= 0 (0 = no cap)")
    if options.max_contacts:
        # read by MJX's collision driver (top-k deepest of the candidate points)
        spec.add_numeric(name="max_contact_points", data=[float(options.max_contacts)])
    # the body collides with the world only (contype 1 / conaffinity 0 on capsules): the rest pose
    # overlaps itself and self-collision made steps 4x slower in MJX (docs/ARCHITECTURE.md)
    # contact time constant at MuJoCo's stable minimum (2 steps, >= 4 ms): the default 20 ms lets an
    # impact sink 2-3 cm into the ground, 4 ms about 1 cm
    solref = [max(2 * options.dt_s, 0.004), 1.0]
    world = dict(contype=0, conaffinity=1, solref=solref,
                 **world_contact(scene.friction, options.torsional_friction_m))
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[50, 50, 0.1],
                            rgba=[0.8, 0.8, 0.8, 1], **world)
    for i, b in enumerate(scene.boxes):
        b.validate()
        spec.worldbody.add_geom(name=f"box_{i}_{b.name}", type=mujoco.mjtGeom.mjGEOM_BOX,
                                pos=list(b.center_m), quat=list(b.quat_wxyz), size=list(b.half_size_m),
                                rgba=[0.6, 0.45, 0.3, 1], **world)
    return spec


def build_model(body: BodyShape, scene: Scene, options: SimOptions = SimOptions()) -> mujoco.MjModel:
    return build_spec(body, scene, options).compile()


def pd_torque(joint_quats: ArrayLike, target_rotvec: ArrayLike, kp: float) -> np.ndarray | jax.Array:
    """kp term of the PD controller, (..., 16, 4) x (..., 16, 3) -> (..., 48) N m in joint frames."""
    err = quat.log(quat.mul(quat.conj(joint_quats), quat.exp(target_rotvec)))
    return kp * err.reshape(err.shape[:-2] + (-1,))


def interpolate_knots(knots: np.ndarray | jax.Array, steps_per_knot: int) -> np.ndarray | jax.Array:
    """Linear interpolation of per-frame control knots (K+1, ...) to per-step controls (K*n, ...).

    Step s uses the target at time s*dt, between knots s//n and s//n + 1 (numpy or JAX)."""
    xp = quat._xp(knots)
    n = steps_per_knot
    a = (xp.arange(n) / n).reshape((1, n) + (1,) * (knots.ndim - 1))
    seg = knots[:-1, None] * (1 - a) + knots[1:, None] * a
    return seg.reshape((-1,) + knots.shape[1:])


def lowpass_knots(knots: np.ndarray | jax.Array, passes: int) -> np.ndarray | jax.Array:
    """knots (K+1, ...) filtered `passes` times over the knot axis by the binomial kernel
    [1, 2, 1] / 4, the end knots repeated (numpy or JAX). The kernel passes a constant and a ramp
    unchanged inside the window and removes a frame-to-frame alternation entirely: the PD targets
    (kinematic rotation + searched offset) cannot jerk from one frame to the next (docs/method.md,
    Optimisation)."""
    xp = quat._xp(knots)
    for _ in range(passes):
        padded = xp.concatenate([knots[:1], knots, knots[-1:]], 0)
        knots = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]
    return knots


DTYPES = ("float64", "float32")


def _cast_floats(tree, dtype):
    """Cast every floating leaf (JAX or numpy) of a pytree to dtype; others untouched."""
    import jax
    import jax.numpy as jnp

    def cast(x):
        if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating):
            return x.astype(dtype)
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def put_model(model: mujoco.MjModel) -> mjx.Model:
    """mjx.put_model, with the one piece of static (trace-time) data that differs between two
    bodies of the same structure set to a canonical value: MJX keeps the geoms' bounding radii for
    height fields (geom_rbound_hfield) as static data, and a model without height fields never
    reads them. Left as they were, every new body gave another traced program (the same compiled
    code) and another disk-cache key (traced_cache): a new clip's first evaluation took 36 s on
    one H100 against 10 s for a clip seen before, and 22 s against 4 s on the 2-core CPU with
    the trace cache on (README, Speed)."""
    from mujoco import mjx

    mx = mjx.put_model(model)
    impl = getattr(mx, "_impl", None)
    if model.nhfield == 0 and impl is not None and hasattr(impl, "geom_rbound_hfield"):
        canonical = np.zeros_like(np.asarray(impl.geom_rbound_hfield))
        mx = mx.replace(_impl=impl.replace(geom_rbound_hfield=canonical))
    return mx


class MjxRollout:
    """Jit-able PD rollout on MJX. Build once per (model, options); call `rollout` inside jit.

    rollout(qpos0 (71,), qvel0 (54,), targets (S, 16, 3)) -> (qpos (S, 71), qvel (S, 54)) after
    each step, in the dtype of qpos0. The scan carries only the state MJX reads from one step to
    the next (qpos, qvel, qacc_warmstart): every other Data field is recomputed by mjx.step, and a
    full-Data carry made the backward pass add up cotangents of ~80 dead arrays per step.
    `jax.checkpoint` on blocks of `options.remat_every` steps keeps reverse-mode memory flat in S.
    """

    def __init__(self, model, options: SimOptions, remat: bool = True):
        import jax
        from mujoco import mjx

        from . import mjx_solver

        if options.dtype not in DTYPES:
            raise ValueError(f"SimOptions.dtype: {options.dtype!r} is not one of {DTYPES}")
        if options.remat_every < 0:
            raise ValueError(f"SimOptions.remat_every: {options.remat_every} must be >= 0 (0 = no checkpoint)")
        self.options = options
        self.model = model
        self._iterations = options.solver_iterations
        self._loop = resolve_solver_loop(options.solver_loop)
        if options.solver_gradient not in mjx_solver.GRADIENTS:
            raise ValueError(f"SimOptions.solver_gradient: {options.solver_gradient!r} is not one of "
                             f"{', '.join(mjx_solver.GRADIENTS)}")
        mjx_solver.install(options.solver_iterations, self._loop, options.solver_gradient)
        self.mx = put_model(model)
        self._dtype = np.dtype(options.dtype)
        if self._dtype != np.float64:
            self.mx = _cast_floats(self.mx, self._dtype)
        self._mjx = mjx
        self._remat_every = options.remat_every if remat else 0
        self._remat_keep = resolve_remat_keep(options.remat_keep)
        self._jax = jax

    def rollout(self, qpos0: jax.Array, qvel0: jax.Array, targets: jax.Array,
                mx: mjx.Model | None = None) -> tuple[jax.Array, jax.Array]:
        """mx: the MJX model to simulate (a traced argument: any model of the same structure as
        this one's, in the options' dtype); default the model this rollout was built with."""
        import contextlib

        import jax
        import jax.numpy as jnp

        out_dtype = jnp.result_type(qpos0)
        # float32: trace MJX with x64 off, so that its own constants and fresh arrays are single
        # precision too (with x64 on, a third of the step's ops were silently promoted to float64)
        ctx = jax.enable_x64(False) if self._dtype == np.float32 else contextlib.nullcontext()
        with ctx:
            qp, qv = self._rollout(qpos0.astype(self._dtype), qvel0.astype(self._dtype), targets.astype(self._dtype),
                                   self.mx if mx is None else mx)
        return qp.astype(out_dtype), qv.astype(out_dtype)

    def _rollout(self, qpos0, qvel0, targets, mx):
        import jax.numpy as jnp

        from . import mjx_solver

        mjx_solver.install(self._iterations, self._loop, self.options.solver_gradient)  # read while tracing
        mjx, kp, dt = self._mjx, self.options.kp, self._dtype
        d0 = mjx.make_data(mx)
        if dt != np.float64:
            d0 = _cast_floats(d0, dt)
        zeros6 = jnp.zeros(6, dt)

        def step(state, target):
            qpos, qvel, warm = state
            tau = pd_torque(qpos[7:].reshape(skeleton.N_JOINTS, 4), target, kp).astype(dt)
            d = d0.replace(qpos=qpos, qvel=qvel, qacc_warmstart=warm,
                           qfrc_applied=jnp.concatenate([zeros6, tau]))
            d = mjx.step(mx, d)
            new = (d.qpos.astype(dt), d.qvel.astype(dt), d.qacc_warmstart.astype(dt))
            return new, new[:2]

        state0 = (qpos0, qvel0, d0.qacc_warmstart)
        return _scan_steps(step, state0, targets, self._remat_every, self._remat_keep)


def resolve_solver_loop(loop: str) -> str:
    """SimOptions.solver_loop with "auto" decided for the default JAX backend."""
    import jax

    from . import mjx_solver

    if loop == "auto":
        return "while" if jax.default_backend() == "gpu" else "cond"
    if loop not in mjx_solver.LOOPS:
        raise ValueError(f"SimOptions.solver_loop: {loop!r} is not one of auto, {', '.join(mjx_solver.LOOPS)}")
    return loop


REMAT_KEEPS = ("none", "solution")


def resolve_remat_keep(keep: str) -> str:
    """SimOptions.remat_keep with "auto" decided for the default JAX backend."""
    import jax

    if keep == "auto":
        return "solution" if jax.default_backend() == "gpu" else "none"
    if keep not in REMAT_KEEPS:
        raise ValueError(f"SimOptions.remat_keep: {keep!r} is not one of auto, {', '.join(REMAT_KEEPS)}")
    return keep


def _scan_steps(step, state0, xs, remat_every: int, keep: str = "none"):
    """lax.scan of step over xs' leading axis, with jax.checkpoint around blocks of remat_every
    steps (0: none). Blocks are an outer scan over an inner one; a remainder of S % k steps runs
    as a last, shorter block. Returns the stacked per-step outputs.

    keep="solution": the checkpoints keep the contact solver's results (mjx_solver.keep_solution:
    54 numbers a step), so the backward pass recomputes each step without solving its contacts
    again; "none" keeps only the checkpoints' inputs."""
    import functools

    import jax
    import jax.numpy as jnp

    from . import mjx_solver

    S = xs.shape[0]
    k = remat_every
    policy = mjx_solver.keep_solution() if keep == "solution" else None
    checkpoint = functools.partial(jax.checkpoint, policy=policy)
    if k == 0:
        return jax.lax.scan(step, state0, xs)[1]
    if k == 1:
        return jax.lax.scan(checkpoint(step), state0, xs)[1]

    @checkpoint
    def block(state, xb):
        return jax.lax.scan(step, state, xb)

    nb, rem = divmod(S, k)
    outs = []
    state = state0
    if nb:
        state, ys = jax.lax.scan(block, state, xs[: nb * k].reshape((nb, k) + xs.shape[1:]))
        outs.append(jax.tree_util.tree_map(lambda y: y.reshape((nb * k,) + y.shape[2:]), ys))
    if rem:
        state, ys = block(state, xs[nb * k:])
        outs.append(ys)
    return jax.tree_util.tree_map(lambda *y: jnp.concatenate(y, 0), *outs)


# ---------------------------------------------------------------- MuJoCo C replay + kinetics
def contact_groups(model: mujoco.MjModel, scene: Scene) -> tuple[str, ...]:
    return ("l_foot", "r_foot", "body") + tuple(f"box:{b.name}" for b in scene.boxes)


def _geom_group(model, scene: Scene):
    """(ngeom,) group index of each geom for contact bookkeeping (-1 for ground/boxes)."""
    import mujoco

    l_ankle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "l_ankle")
    r_ankle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "r_ankle")
    g = np.full(model.ngeom, 2)
    g[model.geom_bodyid == l_ankle] = 0
    g[model.geom_bodyid == r_ankle] = 1
    g[model.geom_bodyid == 0] = -1
    return g


def kinetics(model: mujoco.MjModel, scene: Scene, qpos: np.ndarray, qvel: np.ndarray, targets: np.ndarray,
             options: SimOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint torques and contact forces along a given trajectory, evaluated with MuJoCo C.

    qpos (S, 71), qvel (S, 54) are the states *before* each step and targets (S, 16, 3) the PD
    targets of that step. Returns torques (S, 48) N m (kp term + damping), contact force on the
    body per group (S, C, 3) N in the world frame, centre of pressure per group (S, C, 3) m (NaN
    without contact). Groups: l_foot, r_foot, body (other capsules on the ground), box:<name>
    (everything touching that box). Forces are those the world exerts on the body.
    """
    import mujoco

    d = mujoco.MjData(model)
    S = qpos.shape[0]
    groups = contact_groups(model, scene)
    gg = _geom_group(model, scene)
    box_geoms = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"box_{i}_{b.name}"): 3 + i
                 for i, b in enumerate(scene.boxes)}
    tau = np.zeros((S, 3 * skeleton.N_JOINTS))
    F = np.zeros((S, len(groups), 3))
    cop = np.full((S, len(groups), 3), np.nan)
    f6 = np.zeros(6)
    for s in range(S):
        d.qpos[:] = qpos[s]
        d.qvel[:] = qvel[s]
        jq = qpos[s, 7:].reshape(skeleton.N_JOINTS, 4)
        tp = pd_torque(jq, targets[s], options.kp)
        d.qfrc_applied[:] = 0
        d.qfrc_applied[6:] = tp
        mujoco.mj_forward(model, d)
        tau[s] = tp - options.kd * qvel[s, 6:]
        wsum = np.zeros((len(groups), 3))
        fz = np.zeros(len(groups))
        for c in range(d.ncon):
            con = d.contact[c]
            mujoco.mj_contactForce(model, d, c, f6)
            # contact frame rows: normal first; force on geom2 from geom1 is +frame^T f
            fw = con.frame.reshape(3, 3).T @ f6[:3]
            g1, g2 = con.geom1, con.geom2
            body_geom, world_geom, sign = (g2, g1, 1.0) if gg[g1] == -1 else (g1, g2, -1.0)
            grp = box_geoms.get(world_geom, gg[body_geom])
            fb = sign * fw
            F[s, grp] += fb
            if fb[2] > 0:
                wsum[grp] += fb[2] * con.pos
                fz[grp] += fb[2]
        ok = fz > 1e-6
        cop[s, ok] = wsum[ok] / fz[ok, None]
    return tau, F, cop
