"""A default reconstruction is one continuous simulation: checked on the stored steps themselves
(root displacement = dt x velocity at every step, windows included) and by replaying every stored
window in MuJoCo C from its stored start state and PD targets."""
import dataclasses

import mujoco
import numpy as np
import pytest

from diffphy_core import metrics, optimize, pipeline, sim


@pytest.fixture(scope="module")
def default_join_result(demo_setup, demo_estimates, tiny_settings, tiny_objective):
    settings = dataclasses.replace(tiny_settings, join=optimize.PRESETS[optimize.DEFAULT_PRESET].join)
    return pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=settings,
                                setup=demo_setup, objective=tiny_objective)


def test_the_default_preset_joins_windows_continuously():
    assert optimize.PRESETS[optimize.DEFAULT_PRESET].join == "continuous"
    assert optimize.Settings().join == "continuous"


def test_a_default_run_has_no_jump_at_any_step(default_join_result, demo_estimates):
    res = default_join_result
    assert len(res.settings["window_starts"]) >= 3  # joins exist to be checked
    rep = metrics.report(res, demo_estimates.slice(0, res.n_frames))
    assert rep["physics"]["continuity_max_mm"] <= 1.0
    # independent of the metric's code: no step moves the root further than its velocity allows
    q, v, dt = res.qpos_steps, res.qvel_steps, res.sim_dt_s
    assert np.abs(q[1:, :3] - q[:-1, :3] - dt * v[1:, :3]).max() < 1e-9
    assert rep["physics"]["fell"] is False


def test_pd_targets_run_on_through_every_join(default_join_result):
    """The targets are linear between frames, so their second difference over steps is 0 up to
    and including each frame's knot step k n (it bends at k n + 1); at a join the next window's
    first knot is where its predecessor's targets were heading, so the second difference at the
    join's step is 0 too (a free first knot stepped them: 3-7x the median change per step on
    Bandai walk)."""
    res = default_join_result
    n = res.settings["steps_per_frame"]
    u = res.pd_targets_steps
    joins = [w * n for w in res.settings["window_starts"][1:]]
    assert joins and n >= 2
    for s in joins:
        assert np.abs(u[s] - 2 * u[s - 1] + u[s - 2]).max() < 1e-9, s
    # the check can fail: one step after a frame's knot the targets do bend
    bends = [np.abs(u[k * n + 1] - 2 * u[k * n] + u[k * n - 1]).max() for k in range(1, len(u) // n)]
    assert max(bends) > 1e-4


def test_stored_windows_replay_in_mujoco_c(default_join_result):
    """Each window, from its stored first state under its stored PD targets, stepped by MuJoCo C,
    reproduces the stored steps within the MJX-vs-C tolerance of test_sim (root 2 mm, joint
    quaternion components 0.02)."""
    res = default_join_result
    s = res.settings
    opts = sim.SimOptions(dt_s=res.sim_dt_s, kp=s["kp"], kd=s["kd"], solver_iterations=s["solver_iterations"],
                          contact=s["contact"])
    model = sim.build_model(res.body, res.scene, opts)
    n = s["steps_per_frame"]
    starts = [w * n for w in s["window_starts"]]
    S = res.qpos_steps.shape[0]
    assert res.pd_targets_steps.shape == (S, 16, 3)
    bounds = starts + [S]
    d = mujoco.MjData(model)
    for a, b in zip(bounds[:-1], bounds[1:]):
        d.qpos[:] = res.qpos_steps[a]
        d.qvel[:] = res.qvel_steps[a]
        mujoco.mj_forward(model, d)
        for k in range(a, b - 1):
            d.qfrc_applied[:] = 0
            d.qfrc_applied[6:] = sim.pd_torque(d.qpos[7:].reshape(16, 4), res.pd_targets_steps[k], opts.kp)
            mujoco.mj_step(model, d)
            err = np.abs(d.qpos - res.qpos_steps[k + 1])
            assert err[:3].max() < 2e-3, (a, k, err[:3].max())
            assert err[7:].max() < 2e-2, (a, k, err[7:].max())


def test_a_soft_join_jump_shows_in_continuity(demo_setup, demo_estimates, tiny_settings, tiny_objective):
    soft = dataclasses.replace(tiny_settings, join="soft")
    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=soft, setup=demo_setup,
                               objective=tiny_objective)
    cont = metrics.report(res)["physics"]["continuity_max_mm"]
    jumps = res.settings["join_jumps_mm"]
    assert max(jumps) > 2.0  # the soft joins moved the body
    # at a join the gap is the start's position offset minus dt x its velocity offset (< 1 m/s here)
    assert cont > 1.0
    assert abs(cont - max(jumps)) < 1.0 + 1e3 * res.sim_dt_s


def test_a_free_first_state_never_starts_in_the_floor(demo_setup, tiny_objective):
    """The first window's initial state is a variable; an offset that sinks the root 5 cm would put
    the feet 5 cm into the floor, and the contact would launch the body. The stored first pose
    (checked by forward kinematics in numpy) has its lowest foot point no deeper than 1 mm. A fixed
    initial state (a continuous join's) stays as handed over (its height to the bit)."""
    from diffphy_core import kernel, metrics, optimize, pipeline

    setup = pipeline._settle_initial_height(demo_setup)
    obj = tiny_objective
    q0, v0 = setup.kin_qpos_frames[0], setup.kin_qvel_frames[0]
    x = np.zeros(obj.n_vars)
    x[obj.layout.init_slice.start + 2] = -0.05  # dq: root position z
    for free, expect_low in ((True, -kernel.INIT_CONTACT_M), (False, None)):
        args = optimize._window_args(setup, obj.plan, 0, q0, v0, free_init=free)
        qf = np.asarray(obj.value(x, args)[1][0])
        low = metrics.foot_points(setup.body, qf[:1])[..., 2].min()
        if free:
            assert abs(low - expect_low) < 1e-6, low
        else:
            assert qf[0, 2] == q0[2] and np.allclose(qf[0], q0, atol=1e-12)
