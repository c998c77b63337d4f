"""Body: de Leva masses, personalisation, FK against MuJoCo's own kinematics."""
import mujoco
import numpy as np

from diffphy_core import body, quat, skeleton


def test_masses_sum_to_total_and_follow_de_leva():
    b = body.make_body(1.80, 82.0)
    m = body.body_spec(b).compile()
    assert np.isclose(m.body_subtreemass[1], 82.0)
    for name, frac in body.DE_LEVA_MASS_FRACTION.items():
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        assert np.isclose(m.body_mass[bid], 82.0 * frac, rtol=1e-9), name
    # de Leva's table: thigh 14.16 %, shank 4.33 %, head 6.94 %
    assert np.isclose(body.DE_LEVA_MASS_FRACTION["l_hip"], 0.1416)
    assert np.isclose(sum(body.DE_LEVA_MASS_FRACTION.values()), 1.0, atol=1e-9)


def test_inertia_comes_from_capsule_geometry():
    b = body.make_body()
    m = body.body_spec(b).compile()
    # the shank is one capsule along z: inertia about z (long axis) is the smallest
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "l_knee")
    assert m.body_inertia[bid].min() < 0.2 * m.body_inertia[bid].max()


def test_forward_kinematics_matches_mujoco():
    rng = np.random.default_rng(1)
    b = body.make_body(1.62, 58.0)
    m = body.body_spec(b).compile()
    d = mujoco.MjData(m)
    for _ in range(3):
        jq = quat.exp(rng.normal(size=(16, 3)) * 0.6)
        rq = quat.exp(rng.normal(size=3))
        d.qpos[:3] = rng.normal(size=3)
        d.qpos[3:7] = rq
        d.qpos[7:] = jq.ravel()
        mujoco.mj_kinematics(m, d)
        bp, bq, lm = body.forward_kinematics(b, d.qpos[:3].copy(), rq, jq)
        assert np.abs(lm - d.site_xpos[body.landmark_site_ids(m)]).max() < 1e-9
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in skeleton.BODIES]
        assert np.abs(bp - d.xpos[ids]).max() < 1e-9


def test_personalised_lengths_follow_measured_bones():
    rest = skeleton.rest_landmarks_default()[None].repeat(3, 0)
    # a person whose shins are 10 % longer than the default
    seg = body.measure_segments(rest)
    seg["shin"] *= 1.10
    b = body.make_body(1.75, 70.0, seg)
    knee = skeleton.BODIES.index("l_ankle")
    assert np.isclose(np.linalg.norm(b.offsets_m[knee]), 0.42 * 1.10)
    # standing: the soles touch z = 0
    bp, bq, _ = body.forward_kinematics(b, b.offsets_m[0], quat.identity(), quat.identity((16,)))
    ends = body.capsule_endpoints_world(b, bp, bq)
    assert abs((ends[..., 2] - b.capsule_radius_m[:, None]).min()) < 1e-9
