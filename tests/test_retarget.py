"""Retargeting: IK recovers known poses from their own landmarks; velocities match MuJoCo's."""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from diffphy_core import body, quat, skeleton
from diffphy_core.errors import InputError
from diffphy_core.retarget import finite_difference_qvel, landmark_error_m, solve_ik

J = {n: i for i, n in enumerate(skeleton.JOINTS)}


def _random_poses(rng, T, scale=0.45):
    """Everyday joint rotation vectors (T, 16, 3) well inside the limits (knees and elbows as
    hinges), any yaw, random root position."""
    lim = skeleton.joint_limits_array()
    mid = 0.5 * (lim[..., 0] + lim[..., 1])
    half = 0.5 * (lim[..., 1] - lim[..., 0])
    rv = mid + scale * half * rng.uniform(-1, 1, size=(T, 16, 3))
    rv[:, [J["l_wrist"], J["r_wrist"]]] = 0.0  # no landmark sees the hands
    rv[:, [J["l_elbow"], J["r_elbow"]], 2] = 0.0  # nor the forearm twist
    rv[:, [J["l_elbow"], J["r_elbow"], J["l_knee"], J["r_knee"]], 0] = 0.0  # hinges
    rv[:, [J["l_knee"], J["r_knee"]], 2] = 0.0
    yaw = rng.uniform(-np.pi, np.pi, T)
    # a camera frame: y down, z forward; the body stands upright in it (up = -y) at any yaw
    cam_from_world = quat.exp(np.array([-np.pi / 2, 0.0, 0.0]))
    root_q = quat.mul(cam_from_world, quat.exp(np.stack([0 * yaw, 0 * yaw, yaw], -1)))
    root_p = rng.uniform(-1, 1, size=(T, 3)) + np.array([0.0, 0.0, 4.0])
    return root_p, root_q, rv


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(7)
    shape = body.make_body(1.70, segment_lengths_m={"thigh": 0.43, "upper_arm": 0.30})
    T = 60
    root_p, root_q, rv = _random_poses(rng, T)
    _, truth, lm = body.forward_kinematics(shape, root_p, root_q, quat.exp(rv))
    noisy = lm + rng.normal(scale=0.002, size=lm.shape)
    w = np.ones((T, skeleton.N_LANDMARKS))
    qpos = solve_ik(shape, noisy, w)
    return shape, lm, rv, qpos, truth


def test_ik_recovers_landmarks(case):
    shape, lm, _, qpos, _ = case
    assert qpos.shape == (lm.shape[0], 71)
    err = landmark_error_m(shape, qpos, lm, np.ones(lm.shape[:2]))
    assert np.max(err) < 0.01, np.max(err)
    assert np.mean(err) < 0.004


def test_ik_recovers_observable_rotations(case):
    shape, _, rv, qpos, truth = case
    got = quat.log(qpos[:, 7:].reshape(-1, 16, 4))
    # hinge flexion (rotation vector y) of knees and elbows: both segments are seen end to end
    for name in ("l_knee", "r_knee", "l_elbow", "r_elbow"):
        err_deg = np.degrees(np.abs(got[:, J[name], 1] - rv[:, J[name], 1]))
        assert np.median(err_deg) < 2.0, (name, np.median(err_deg))
        assert np.percentile(err_deg, 90) < 5.0, (name, np.percentile(err_deg, 90))
    # thighs and upper arms in the world: hip/shoulder rotations relative to a pelvis/chest whose
    # pitch the landmarks barely see (it trades with the spine), so compare the segments themselves
    _, body_q, _ = body.forward_kinematics(shape, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:].reshape(-1, 16, 4))
    for name in ("l_hip", "r_hip", "l_shoulder", "r_shoulder", "l_knee", "r_knee"):
        b = skeleton.BODIES.index(name)
        err_deg = np.degrees(quat.geodesic(body_q[:, b], truth[:, b]))
        assert np.median(err_deg) < 3.0, (name, np.median(err_deg))
        assert np.percentile(err_deg, 90) < 8.0, (name, np.percentile(err_deg, 90))


def test_ik_rotations_are_unit_and_within_limits(case):
    _, _, _, qpos, _ = case
    q = np.concatenate([qpos[:, 3:7][:, None], qpos[:, 7:].reshape(-1, 16, 4)], 1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    rv = quat.log(qpos[:, 7:].reshape(-1, 16, 4))
    lim = skeleton.joint_limits_array()
    assert np.all(rv >= lim[..., 0] - 0.05) and np.all(rv <= lim[..., 1] + 0.05)


def test_ik_ignores_nan_and_zero_weight_landmarks():
    rng = np.random.default_rng(3)
    shape = body.make_body(1.80)
    T = 12
    root_p, root_q, rv = _random_poses(rng, T, scale=0.4)
    _, _, lm = body.forward_kinematics(shape, root_p, root_q, quat.exp(rv))
    given = lm.copy()
    w = np.ones((T, skeleton.N_LANDMARKS))
    nose = skeleton.LANDMARKS.index("nose")
    given[:, nose] = np.nan  # not detected, even though its weight says 1
    head = skeleton.LANDMARKS.index("head")
    w[:, head] = 0.0
    given[:, head] += 5.0  # a wild value that a weight of 0 must silence
    given[5] = np.nan  # a frame with no detection at all
    qpos = solve_ik(shape, given, w)
    assert np.isfinite(qpos).all()
    seen = np.ones((T, skeleton.N_LANDMARKS))
    seen[:, [nose, head]] = 0.0
    seen[5] = 0.0
    err = landmark_error_m(shape, qpos, lm, seen)
    assert np.nanmax(err) < 0.01
    # the empty frame takes its root from its neighbours, so it stays near them
    assert np.linalg.norm(qpos[5, :3] - qpos[4, :3]) < 3.0


def test_ik_rejects_bad_shapes():
    shape = body.make_body()
    with pytest.raises(InputError, match="landmarks"):
        solve_ik(shape, np.zeros((4, 17, 3)), np.ones((4, 17)))
    with pytest.raises(InputError, match="weights"):
        solve_ik(shape, np.zeros((4, 22, 3)), np.ones((4, 21)))
    with pytest.raises(InputError, match="weights"):
        solve_ik(shape, np.zeros((4, 22, 3)), -np.ones((4, 22)))


def test_finite_difference_qvel_matches_mujoco():
    rng = np.random.default_rng(11)
    shape = body.make_body(1.75)
    model = body.body_spec(shape).compile()
    assert model.nq == 71 and model.nv == 54
    T, dt = 9, 1.0 / 30.0
    t = np.arange(T)[:, None, None] * dt
    rv = 0.4 * np.sin(2.0 * t + rng.uniform(0, 6, (1, 17, 3))) * rng.uniform(0.5, 1.5, (1, 17, 3))
    rv[:, 0] += np.array([0.0, 0.0, 2.5])  # root near a large yaw, where a sign slip would show
    quats = quat.exp(rv)
    quats[1::2] *= -1.0  # q and -q are the same rotation; the velocity must not care
    pos = np.concatenate([np.cos(t[:, 0]), np.sin(t[:, 0]), 0.9 + 0.1 * t[:, 0]], -1)
    qpos = np.concatenate([pos, quats.reshape(T, -1)], -1)
    got = finite_difference_qvel(qpos, dt)
    assert got.shape == (T, 54)
    for i in range(T):
        a, b = max(i - 1, 0), min(i + 1, T - 1)
        ref = np.zeros(model.nv)
        mujoco.mj_differentiatePos(model, ref, (b - a) * dt, qpos[a], qpos[b])
        np.testing.assert_allclose(got[i], ref, atol=1e-9)


def test_calibration_recovers_a_skeleton_with_other_landmark_and_joint_placement():
    """Landmarks made by a body whose spine/thorax/head points sit elsewhere and whose shoulders and
    hips are wider (as a mocap skeleton's do): starting from the default body, calibration recovers
    the true offsets to a few mm and the fit error drops to the noise level."""
    from diffphy_core.pipeline import calibrate_body

    rng = np.random.default_rng(3)
    default = body.make_body(1.75)
    truth = dataclasses.replace(default, landmark_offsets_m=default.landmark_offsets_m.copy(),
                                offsets_m=default.offsets_m.copy())
    L = {n: i for i, n in enumerate(skeleton.LANDMARKS)}
    B = {n: i for i, n in enumerate(skeleton.BODIES)}
    truth.landmark_offsets_m[L["spine"]] += [0.03, 0.0, -0.09]  # a lower, more posterior "spine"
    truth.landmark_offsets_m[L["thorax"]] += [0.0, 0.0, -0.08]
    truth.landmark_offsets_m[L["head_top"]] += [0.02, 0.0, -0.06]
    for side in (1, -1):
        truth.offsets_m[B["l_shoulder" if side > 0 else "r_shoulder"]] += [0.0, side * 0.03, -0.04]
        truth.offsets_m[B["l_hip" if side > 0 else "r_hip"]] += [0.01, side * 0.02, 0.0]
    T = 80
    root_p, root_q, rv = _random_poses(rng, T, scale=0.35)
    _, _, lm = body.forward_kinematics(truth, root_p, root_q, quat.exp(rv))
    lm = lm + rng.normal(scale=0.002, size=lm.shape)
    w = np.ones((T, skeleton.N_LANDMARKS))
    q0 = solve_ik(default, lm, w)
    before = np.nanmean(landmark_error_m(default, q0, lm, w))
    shape, q1 = calibrate_body(default, q0, lm, w, "diffphy22", rounds=3)
    after = np.nanmean(landmark_error_m(shape, q1, lm, w))
    assert before > 0.015, before
    assert after < 0.006, after
    # the spine chain's three joints can trade rotation for a landmark's position along it, so the
    # recovered spine/thorax offsets are not unique; where the landmarks land in the world is
    _, _, lm_fit = body.forward_kinematics(shape, q1[:, :3], q1[:, 3:7], q1[:, 7:].reshape(T, 16, 4))
    per_landmark = np.linalg.norm(lm_fit - lm, axis=-1).mean(0)
    assert np.all(per_landmark < 0.008), dict(zip(skeleton.LANDMARKS, per_landmark.round(4)))
    for name in ("l_shoulder", "r_shoulder", "l_hip", "r_hip"):  # widths are well determined
        assert abs(shape.offsets_m[B[name], 1] - truth.offsets_m[B[name], 1]) < 0.005, name


def test_calibration_keeps_coco_hips():
    """COCO-style hip keypoints are not joint centres: calibration must not widen the pelvis to them."""
    from diffphy_core.pipeline import calibrate_body

    rng = np.random.default_rng(4)
    default = body.make_body(1.75)
    T = 30
    root_p, root_q, rv = _random_poses(rng, T, scale=0.3)
    _, _, lm = body.forward_kinematics(default, root_p, root_q, quat.exp(rv))
    L = {n: i for i, n in enumerate(skeleton.LANDMARKS)}
    lm[:, L["l_hip"]] += 0.05 * (lm[:, L["l_hip"]] - lm[:, L["r_hip"]])  # wider "hips"
    w = np.ones((T, skeleton.N_LANDMARKS))
    shape, _ = calibrate_body(default, solve_ik(default, lm, w), lm, w, "coco17")
    B = {n: i for i, n in enumerate(skeleton.BODIES)}
    np.testing.assert_array_equal(shape.offsets_m[B["l_hip"]], default.offsets_m[B["l_hip"]])
