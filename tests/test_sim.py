"""Physics: MJX rollout vs MuJoCo C, stability, gradients vs finite differences, kinetics."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from diffphy_core import body, pipeline, quat, sim, skeleton
from diffphy_core.scene import Box, Scene


def _c_rollout(model, qpos0, qvel0, targets, kp):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    out = []
    for u in targets:
        d.qfrc_applied[:] = 0
        d.qfrc_applied[6:] = sim.pd_torque(d.qpos[7:].reshape(16, 4).copy(), u, kp)
        mujoco.mj_step(model, d)
        out.append(d.qpos.copy())
    return np.array(out)


def _c_states(model, qpos0, targets, kp):
    """MuJoCo C from qpos0 at rest under PD targets (S, 16, 3): the states (qpos (S, nq), qvel
    (S, nv)) *before* each step, as sim.kinetics takes them."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos0
    qs, vs = [], []
    for u in targets:
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
        d.qfrc_applied[:] = 0
        d.qfrc_applied[6:] = sim.pd_torque(d.qpos[7:].reshape(16, 4).copy(), u, kp)
        mujoco.mj_step(model, d)
    return np.array(qs), np.array(vs)


@pytest.fixture(scope="module")
def standing():
    b = body.make_body(1.75, 70.0)
    opts = sim.SimOptions(dt_s=0.002)
    scene = Scene(boxes=[Box(center_m=(0.45, 0.0, 0.2), half_size_m=(0.2, 0.2, 0.2), name="crate")])
    model = sim.build_model(b, scene, opts)
    q0 = model.qpos0.copy()
    q0[2] -= 0.001  # slightly in contact
    return b, scene, opts, model, q0


def _swing_targets(S, dt_s):
    t = np.arange(S) * dt_s
    u = np.zeros((S, 16, 3))
    u[:, 4, 1] = -0.8 * np.sin(2 * np.pi * t)  # left shoulder swings
    u[:, 10, 1] = -0.3 * (1 - np.cos(2 * np.pi * t))  # left hip flexes
    return u


#: every speed option away from its default at once: single precision, no checkpointing, a cap of
#: 12 contact points
LEAN = dict(dtype="float32", remat_every=0, max_contacts=12)


#: the branch-free solver loops (mjx_solver: jnp.where instead of lax.cond), forced on here
SELECT = dict(solver_loop="select")
#: the GPU's default: real while loops in the implicit gradient's forward-only solve
WHILE = dict(solver_loop="while")


@pytest.mark.parametrize("speed", [{}, LEAN, SELECT, WHILE], ids=["stock", "lean", "select", "while"])
def test_mjx_matches_mujoco_c(standing, speed):
    import dataclasses

    b, scene, opts, model, q0 = standing
    S = 150
    u = _swing_targets(S, opts.dt_s)
    lean = dataclasses.replace(opts, **speed)
    # MuJoCo C ignores the contact cap: standing touches the ground with fewer than 12 points, so
    # the C rollout of the uncapped model is the reference for both
    roll = sim.MjxRollout(sim.build_model(b, scene, lean), lean, remat=False)
    qp, _ = jax.jit(roll.rollout)(jnp.asarray(q0), jnp.zeros(model.nv), jnp.asarray(u))
    assert qp.dtype == jnp.float64  # outputs in the dtype of the inputs, whatever the rollout ran in
    qc = _c_rollout(model, q0, np.zeros(model.nv), u, opts.kp)
    err = np.abs(np.asarray(qp) - qc)
    assert err[:, :3].max() < 2e-3, err[:, :3].max()  # root position, m
    assert err[:, 7:].max() < 2e-2  # joint quaternion components
    # and the motion is real: the shoulder moved by tens of degrees
    assert quat.geodesic(qc[-50, 7 + 16:7 + 20], np.array([1.0, 0, 0, 0])) > 0.3


@pytest.fixture(scope="module")
def long_rollout(standing):
    b, scene, opts, model, q0 = standing
    roll = sim.MjxRollout(model, opts)
    return jax.jit(roll.rollout)


def test_limp_body_drops_and_rests(standing, long_rollout):
    b, scene, opts, model, q0 = standing
    limp = sim.SimOptions(dt_s=opts.dt_s, kp=0.0)
    m2 = sim.build_model(b, Scene(), limp)
    roll = jax.jit(sim.MjxRollout(m2, limp).rollout)
    qd = q0.copy()
    qd[3:7] = quat.exp(np.array([0.0, np.pi / 2, 0.0]))  # lying face down...
    qd[2] += 0.05 - pipeline.lowest_surface_z(b, qd[None])[0]  # ...dropped from 5 cm
    S = 2000  # 4 s
    qp, qv = roll(jnp.asarray(qd), jnp.zeros(m2.nv), jnp.zeros((S, 16, 3)))
    qp, qv = np.asarray(qp), np.asarray(qv)
    assert np.isfinite(qp).all() and np.isfinite(qv).all()
    low = pipeline.lowest_surface_z(b, qp[::10])
    assert low.min() > -0.01, low.min()  # never more than 1 cm into the ground
    assert np.abs(qv[-20:, :3]).max() < 0.05  # at rest at the end
    assert qp[-1, 2] < qd[2] - 0.04  # it fell


def test_pd_tracking_of_standing_motion_stays_bounded(standing, long_rollout, demo_dir):
    b, scene, opts, model, q0 = standing
    gt = np.load(demo_dir / "ground_truth.npz")["qpos_world"]
    S = 2000  # 4 s at 2 ms, targets from the demo's squat/wave motion held at its end
    idx = np.minimum((np.arange(S) * opts.dt_s * 30).astype(int), len(gt) - 1)
    u = quat.log(gt[idx, 7:].reshape(S, 16, 4))
    q0 = q0.copy()
    q0[7:] = gt[0, 7:]
    q0[2] -= pipeline.lowest_surface_z(b, q0[None])[0] + 0.001  # start 1 mm in contact
    qp, qv = long_rollout(jnp.asarray(q0), jnp.zeros(model.nv), jnp.asarray(u))
    qp, qv = np.asarray(qp), np.asarray(qv)
    assert np.isfinite(qp).all()
    assert np.abs(qv[:, 6:]).max() < 30.0  # rad/s: no explosion or chatter
    assert pipeline.lowest_surface_z(b, qp[::10]).min() > -0.02


def test_quiet_standing_ground_reaction_equals_body_weight(standing):
    b, scene, opts, model, q0 = standing
    S = 500
    u = np.zeros((S, 16, 3))
    qs, vs = _c_states(model, q0, u, opts.kp)
    tau, F, cop = sim.kinetics(model, scene, qs, vs, u, opts)
    weight = 70.0 * 9.81
    fz = F[250:, 0, 2] + F[250:, 1, 2]  # both feet, after the first 0.5 s
    assert abs(fz.mean() / weight - 1) < 0.05
    assert np.allclose(F[250:, 3], 0)  # nothing touches the crate
    # centre of pressure of each foot lies under that foot
    lz = cop[250:, 0]
    assert np.all(lz[:, 1] > 0) and np.all(cop[250:, 1, 1] < 0)


def test_gradient_matches_finite_differences(tiny_objective, demo_setup):
    obj = tiny_objective
    plan = obj.plan
    from diffphy_core.optimize import _window_args

    setup = pipeline._settle_initial_height(demo_setup)
    args = _window_args(setup, plan, 0, setup.kin_qpos_frames[0], setup.kin_qvel_frames[0], True)
    rng = np.random.default_rng(0)
    x = 0.02 * rng.normal(size=obj.n_vars)
    f, g, aux = obj.value_and_grad(x, args)
    assert np.all(np.isfinite(g))
    # the feet are in contact during this window
    assert (aux[0][:, 2] < setup.body.standing_root_height_m + 0.05).all()
    F = plan.frames
    knot = lambda k, j, c: k * 48 + j * 3 + c  # noqa: E731
    # PD targets of shoulder, spine and wrist, the root's forward position, the left shoulder's
    # initial angular velocity: none of them makes or breaks a foot contact (a vertical root
    # velocity does, and its loss is not differentiable there)
    dirs = [knot(1, 4, 1), knot(F // 2, 7, 0), knot(F, 0, 1), obj.n_knot + 0, obj.n_knot + 54 + 6 + 3 * 4 + 1]
    for i in dirs:
        e = np.zeros_like(x)
        h = 1e-5
        e[i] = h
        fd = (obj.value(x + e, args)[0] - obj.value(x - e, args)[0]) / (2 * h)
        assert abs(fd - g[i]) <= 1e-4 * max(abs(fd), 1e-3 * np.abs(g).max()), (i, fd, g[i])


def _rollout_loss(roll, q0, u):
    qp, qv = roll.rollout(q0, jnp.zeros(54, q0.dtype), u)
    return jnp.sum(qp[:, :3] ** 2) + jnp.sum(qp[:, 7:] ** 2) + 1e-3 * jnp.sum(qv ** 2)


#: steps of the speed-option gradient checks: whole blocks of 7 (the remainder block is checked on a
#: toy step below; compiling a second MJX block for it doubled this test's time)
SPEED_STEPS = 42


@pytest.fixture(scope="module")
def stock_rollout_loss(standing):
    """The stock float64 rollout loss, jitted once for every speed option it is compared with."""
    b, scene, opts, model, q0 = standing
    stock = sim.MjxRollout(model, opts)
    return jax.jit(lambda uu: _rollout_loss(stock, jnp.asarray(q0), uu))


#: checkpoint blocks of 7 steps, the branch-free solver loops and reverse mode back through the
#: solver's trips, in one program: with the implicit gradient (the default) reverse mode never enters
#: the loops, so only the unrolled one differentiates through "select"; one compile instead of three
#: (each was 70-100 s of the suite on the 2-core CPU)
BLOCKS_SELECT_UNROLLED = dict(remat_every=7, solver_gradient="unrolled", **SELECT)


#: what "auto" picks on a GPU (real while loops in the forward-only solve, checkpoints that keep the
#: solver's result), in blocks of 7 steps, float64; the contact cap changes nothing while standing
GPU_DEFAULTS = dict(remat_every=7, remat_keep="solution", max_contacts=12, **WHILE)


@pytest.mark.parametrize("speed,rtol", [(BLOCKS_SELECT_UNROLLED, 1e-4), (GPU_DEFAULTS, 1e-4), (LEAN, 3e-2)],
                         ids=["blocks_select_unrolled", "gpu_defaults", "lean"])
def test_speed_options_gradient_matches_float64_finite_differences(standing, stock_rollout_loss, speed, rtol):
    """Directional derivative of a 42-step rollout loss (feet on the ground) along a PD-target
    direction: autodiff with the speed options vs central differences of the stock float64 rollout
    (the stock gradient itself: test_gradient_matches_finite_differences)."""
    import dataclasses

    b, scene, opts, model, q0 = standing
    S = SPEED_STEPS
    u = jnp.asarray(_swing_targets(S, opts.dt_s))
    rng = np.random.default_rng(3)
    e = np.zeros((S, 16, 3))
    e[:, [4, 7, 10], :] = rng.normal(size=(S, 3, 3))  # shoulder, spine, hip: keeps the feet down
    e = jnp.asarray(e)
    fast = dataclasses.replace(opts, **speed)
    g = jax.jit(jax.grad(lambda uu: _rollout_loss(sim.MjxRollout(sim.build_model(b, scene, fast), fast), jnp.asarray(q0), uu)))(u)
    f = stock_rollout_loss
    h = 1e-4
    fd = (float(f(u + h * e)) - float(f(u - h * e))) / (2 * h)
    ad = float(jnp.sum(g * e))
    assert np.isfinite(ad) and abs(fd) > 1e-3  # the direction matters for the loss
    assert abs(ad - fd) <= rtol * abs(fd), (ad, fd)


@pytest.mark.parametrize("S,k", [(40, 7), (5, 7), (14, 7), (9, 1), (9, 0)])
def test_checkpointed_blocks_give_the_plain_scan_and_its_gradient(S, k):
    """sim._scan_steps in blocks of k (with a shorter last block when k does not divide S) against
    an unblocked lax.scan of the same nonlinear step: same outputs, same gradient."""
    def step(state, x):
        nxt = jnp.sin(state) * 0.9 + x * state + 0.1 * x ** 2
        return nxt, nxt ** 2

    xs = jnp.asarray(np.random.default_rng(S + k).normal(size=(S, 3)))
    s0 = jnp.asarray([0.3, -0.2, 0.5])
    blocked = lambda x: sim._scan_steps(step, s0, x, k)  # noqa: E731
    plain = lambda x: jax.lax.scan(step, s0, x)[1]  # noqa: E731
    np.testing.assert_allclose(np.asarray(blocked(xs)), np.asarray(plain(xs)), rtol=1e-12)
    gb = jax.grad(lambda x: jnp.sum(blocked(x) * jnp.cos(x)))(xs)
    gp = jax.grad(lambda x: jnp.sum(plain(x) * jnp.cos(x)))(xs)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(gp), rtol=1e-10)


def test_bad_speed_options_name_the_field(standing):
    b, scene, opts, model, q0 = standing
    with pytest.raises(ValueError, match="SimOptions.dtype"):
        sim.MjxRollout(model, sim.SimOptions(dtype="float16"))
    with pytest.raises(ValueError, match="max_contacts"):
        sim.build_model(b, scene, sim.SimOptions(max_contacts=-1))
    with pytest.raises(ValueError, match="SimOptions.solver_loop"):
        sim.MjxRollout(model, sim.SimOptions(solver_loop="unroll"))
    with pytest.raises(ValueError, match="SimOptions.remat_keep"):
        sim.MjxRollout(model, sim.SimOptions(remat_keep="all"))
    with pytest.raises(ValueError, match="SimOptions.solver_gradient"):
        sim.MjxRollout(model, sim.SimOptions(solver_gradient="adjoint"))


def test_bent_knee_stance_at_the_fast_step_holds_body_weight_without_chatter():
    """Both feet down, knees bent, PD targets held, the fast preset's gains and step (kp 1000,
    1/210 s): the ground force must stay at body weight (m g, the independent reference). With the
    explicit PD stiffness too large for the links' inertia (armature 0.01: kp dt^2 / I = 2.3) the
    feet chattered, the force swinging 0.3 body weights and dropping to zero (feet off the floor)."""
    b = body.make_body(1.75, 70.0)
    opts = sim.SimOptions(dt_s=1.0 / 210, kp=1000.0, kd=20.0)
    assert opts.armature_kg_m2 * sim.ARMATURE_STEP_RATIO >= opts.kp * opts.dt_s**2 - 1e-12
    model = sim.build_model(b, Scene(), opts)
    rv = np.zeros((16, 3))
    for side in "lr":  # a squat in the sagittal plane: hip and ankle flexed, knee bent back
        rv[[skeleton.JOINTS.index(f"{side}_{j}") for j in ("hip", "knee", "ankle")], 1] = (0.4, -0.8, 0.4)
    q = np.zeros(71)
    q[3] = 1.0
    q[7:] = quat.exp(rv).reshape(-1)
    q[2] = -pipeline.lowest_surface_z(b, q[None])[0] - 0.001
    S = int(round(1.5 / opts.dt_s))
    u = np.repeat(rv[None], S, 0)
    qs, vs = _c_states(model, q, u, opts.kp)
    _, F, _ = sim.kinetics(model, Scene(), qs, vs, u, opts)
    fz = F[S // 3:, :, 2].sum(1) / (b.mass_kg * 9.81)  # after the first 0.5 s
    assert abs(fz.mean() - 1.0) < 0.02
    assert fz.std() < 0.05
    assert fz.min() > 0.8  # the feet never leave the floor
