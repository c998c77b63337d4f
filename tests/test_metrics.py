"""Metrics against hand-computed cases and MuJoCo C's geometry."""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffphy_core import metrics
from diffphy_core.body import body_spec, make_body
from diffphy_core.estimates import KinematicEstimates
from diffphy_core.quat import exp, identity
from diffphy_core.result import ReconstructionResult
from diffphy_core.scene import Scene


def _cloud(T=3, J=5, seed=0):
    return np.random.default_rng(seed).normal(size=(T, J, 3))


# ---------------------------------------------------------------- joint errors
def test_mpjpe_g_constant_offset_is_its_length_and_mask_drops_joints():
    ref = _cloud()
    pred = ref + np.array([0.003, 0.004, 0.0])  # 3-4-5 triangle: 5 mm everywhere
    pred[:, 2] += 10.0  # a wild joint...
    mask = np.ones(ref.shape[:2], bool)
    mask[:, 2] = False  # ...that the mask removes
    assert metrics.mpjpe_g(pred, ref, mask) == pytest.approx(5.0)
    pred[0, 1] = np.nan  # a NaN entry drops out as well
    assert metrics.mpjpe_g(pred, ref, mask) == pytest.approx(5.0)
    assert metrics.mpjpe_g(pred, ref, np.zeros_like(mask)) is None


def test_mpjpe_removes_per_frame_translation_about_the_pelvis():
    T, J = 4, 5
    ref = _cloud(T, J)
    pred = ref + np.arange(T)[:, None, None] * np.array([0.5, -0.2, 0.1])  # different shift per frame
    pred[:, 3, 0] += 0.010  # one joint 10 mm off
    assert metrics.mpjpe(pred, ref) == pytest.approx(10.0 / J)
    # MPJPE-G sees the shifts: frame t's joints are off by t * |(0.5, -0.2, 0.1)| (plus the 10 mm joint)
    assert metrics.mpjpe_g(pred, ref) > 100.0


def test_mpjpe_without_pelvis_subtracts_the_mean_of_valid_joints():
    ref = np.zeros((1, 4, 3))
    ref[0, :, 0] = [0.0, 1.0, 2.0, 3.0]
    pred = ref.copy()
    pred[0, 3, 0] += 0.04  # mean moves by 0.01: errors 10, 10, 10, 30 mm
    mask = np.array([[False, True, True, True]])  # pelvis (index 0) masked out
    # valid joints 1..3: mean shift 0.04 / 3; errors |−d|, |−d|, |0.04 − d| with d = 0.04/3
    d = 0.04 / 3
    assert metrics.mpjpe(pred, ref, mask) == pytest.approx((d + d + (0.04 - d)) / 3 * 1000)
    assert metrics.mpjpe(pred, ref, None, root_index=None) == pytest.approx((3 * 0.01 + 0.03) / 4 * 1000)


def test_mpjpe_pa_undoes_a_similarity_transform():
    ref = _cloud(2, 6)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pred = 2.0 * ref @ Rz.T + np.array([1.0, 2.0, 3.0])
    assert metrics.mpjpe_pa(pred, ref) == pytest.approx(0.0, abs=1e-9)
    assert metrics.mpjpe(pred, ref) > 100


def test_mpjpe_pa_hand_case_with_scale():
    # a cross: stretching the y arms by 2 is best answered by scale 0.6, no rotation:
    # residuals 0.4, 0.4 (x arms) and 0.2, 0.2 (y arms) -> mean 0.3 m
    ref = np.array([[[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]], float)
    pred = ref * np.array([1.0, 2.0, 1.0])
    assert metrics.mpjpe_pa(pred, ref) == pytest.approx(300.0)


def test_mpjpe_pa_never_reflects():
    ref = _cloud(1, 8, seed=3)
    mirrored = ref * np.array([-1.0, 1.0, 1.0])
    assert metrics.mpjpe_pa(mirrored, ref) > 1.0  # a reflection would make this 0
    # frames with fewer than 3 valid joints are skipped
    assert metrics.mpjpe_pa(ref, ref, np.array([[True, True] + [False] * 6])) is None


def test_mpjpe_2d_plain_and_weighted():
    ref = np.zeros((1, 3, 2))
    pred = ref.copy()
    pred[0, :, 0] = [3.0, 6.0, 100.0]
    conf = np.array([[1.0, 0.5, 0.0]])  # third keypoint not detected
    assert metrics.mpjpe_2d(pred, ref, conf) == pytest.approx(4.5)
    assert metrics.mpjpe_2d(pred, ref, conf, weighted=True) == pytest.approx((3 + 3) / 1.5)
    assert metrics.mpjpe_2d(pred, ref, np.zeros((1, 3))) is None


# ---------------------------------------------------------------- smoothness, feet, ground
def test_tv_is_zero_for_constant_acceleration_and_8e_over_terms_for_a_spike():
    t = np.arange(10.0)
    x = np.zeros((10, 2, 3))
    x[:, 0, 0] = 0.5 * 0.01 * t ** 2  # constant acceleration: no jerk
    x[:, 1, 1] = 0.3 * t  # constant velocity
    assert metrics.total_variation(x) == pytest.approx(0.0, abs=1e-12)
    y = np.zeros((10, 2, 3))
    y[5, 1, 2] = 0.01  # one sample 1 cm off: accelerations +e, -2e, +e; their differences e, -3e, 3e, -e
    assert metrics.total_variation(y) == pytest.approx(8 * 0.01 / (10 - 3))
    assert metrics.total_variation(y[:3]) is None


def _foot(T, xy_per_frame, z):
    """(T, 1, 2, 3): a two-point foot at height z translating by xy_per_frame each frame."""
    p = np.zeros((T, 1, 2, 3))
    p[:, 0, 1, 0] = 0.2  # toe 20 cm ahead of the heel
    p[..., :2] += np.arange(T)[:, None, None, None] * np.asarray(xy_per_frame)
    p[..., 2] = z
    return p


def test_foot_skate_cases():
    assert metrics.foot_skate_pct(_foot(5, (0.0, 0.0), 0.0)) == 0.0  # planted
    assert metrics.foot_skate_pct(_foot(5, (0.03, 0.0), 0.0)) == 100.0  # sliding 3 cm per frame
    assert metrics.foot_skate_pct(_foot(5, (0.012, 0.016), 0.004)) == 100.0  # 2 cm exactly counts
    # the paper's contact band is 5 mm: a foot sliding 1 cm above the floor is in the air there, and
    # in contact only for the older 2 cm band
    assert metrics.foot_skate_pct(_foot(5, (0.03, 0.0), 0.005)) == 100.0
    assert metrics.foot_skate_pct(_foot(5, (0.03, 0.0), 0.01)) == 0.0
    assert metrics.foot_skate_pct(_foot(5, (0.03, 0.0), 0.01), metrics.CONTACT_HEIGHT_2CM_M) == 100.0
    assert metrics.foot_skate_pct(_foot(5, (0.01, 0.0), 0.0)) == 0.0  # 1 cm is not skating
    assert metrics.foot_skate_pct(_foot(5, (0.05, 0.0), 0.10)) == 0.0  # in the air
    # heel planted while the toe sweeps (pivot): one contact point stays still -> not skating
    pivot = _foot(5, (0.0, 0.0), 0.0)
    pivot[:, 0, 1, 1] = 0.05 * np.arange(5)
    assert metrics.foot_skate_pct(pivot) == 0.0
    # two feet: the right one slides in 2 of the 4 frame pairs -> 50 %
    two = np.concatenate([_foot(5, (0.0, 0.0), 0.0), _foot(5, (0.0, 0.0), 0.0)], 1)
    two[3:, 1, :, 0] += 0.05
    two[4:, 1, :, 0] += 0.05
    assert metrics.foot_skate_pct(two) == 50.0
    # a foot touching down (in contact in only one frame of a pair) is not skating
    land = _foot(3, (0.05, 0.0), 0.0)
    land[0, ..., 2] = 0.2
    land[2, ..., 2] = 0.2
    assert metrics.foot_skate_pct(land) == 0.0
    assert metrics.contact_share(metrics.foot_contacts(land)) == pytest.approx(100 / 3)


def test_continuity_is_zero_for_an_euler_rollout_and_the_jump_otherwise():
    dt = 0.005
    S = 40
    v = np.zeros((S, 54))
    v[:, 0] = 1.0 + 0.1 * np.arange(S)  # accelerating along x
    q = np.zeros((S, 71))
    for k in range(1, S):  # semi-implicit Euler: x_{k+1} = x_k + dt v_{k+1}
        q[k, :3] = q[k - 1, :3] + dt * v[k, :3]
    assert metrics.continuity_max_mm(q, v, dt) == pytest.approx(0.0, abs=1e-9)
    q[20:, 1] += 0.012  # the body is moved 12 mm sideways at step 20
    assert metrics.continuity_max_mm(q, v, dt) == pytest.approx(12.0)
    assert metrics.continuity_max_mm(q[:1], v[:1], dt) is None


def test_fell_needs_a_second_a_third_of_a_metre_below():
    fps = 30.0
    kin = np.full(90, 0.9)
    z = kin.copy()
    z[10:39] = 0.5  # 29 frames low: under a second
    assert not metrics.fell(z, kin, fps)
    z[10:40] = 0.5  # 30 frames = 1 s
    assert metrics.fell(z, kin, fps)
    z[:] = kin - 0.29  # low for the whole clip but not by 0.3 m
    assert not metrics.fell(z, kin, fps)


def test_penetration_mean_and_max():
    mean, mx = metrics.penetration_mm(np.array([0.01, -0.002, -0.004, 0.0]))
    assert mean == pytest.approx(1.5)
    assert mx == pytest.approx(4.0)
    assert metrics.penetration_mm(np.array([np.nan])) == (None, None)


def test_surface_low_points_match_mujoco_c_geometry():
    mujoco = pytest.importorskip("mujoco")
    shape = make_body(1.8, 80.0)
    model = body_spec(shape).compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    T = 3
    q = np.zeros((T, 71))
    q[:, :3] = rng.normal(size=(T, 3)) * 0.3 + [0, 0, 1.0]
    q[:, 3:7] = exp(rng.normal(size=(T, 3)) * 0.5)
    q[:, 7:] = exp(rng.normal(size=(T, 16, 3)) * 0.4).reshape(T, 64)
    pts, _ = metrics.surface_low_points(shape, q)
    feet = metrics.foot_points(shape, q)
    caps = np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE)
    foot_geoms = {f: [g for g in caps if model.body(model.geom_bodyid[g]).name == f] for f in metrics.FOOT_BODIES}
    for t in range(T):
        data.qpos[:] = q[t]
        mujoco.mj_forward(model, data)
        # lowest point of a capsule: centre z - |half length * axis z| - radius
        low = {g: data.geom_xpos[g, 2] - abs(model.geom_size[g, 1] * data.geom_xmat[g].reshape(3, 3)[2, 2])
               - model.geom_size[g, 0] for g in caps}
        assert pts[t, ..., 2].min() == pytest.approx(min(low.values()), abs=1e-9)
        for fi, f in enumerate(metrics.FOOT_BODIES):
            assert feet[t, fi, :, 2].min() == pytest.approx(min(low[g] for g in foot_geoms[f]), abs=1e-9)


# ---------------------------------------------------------------- tracks and reports
def _standing(T=6, dx=0.0):
    """Default body standing (soles at z = 0), root moving dx per frame along world x."""
    shape = make_body()
    q = np.zeros((T, 71))
    q[:, 0] = dx * np.arange(T)
    q[:, 2] = shape.standing_root_height_m
    q[:, 3:7] = identity()
    q[:, 7:] = identity((T, 16)).reshape(T, 64)
    from diffphy_core.body import forward_kinematics

    _, _, lm = forward_kinematics(shape, q[:, :3], q[:, 3:7], q[:, 7:].reshape(T, 16, 4))
    return shape, q, lm


#: camera 3 m behind the origin along world -x, 1 m up, looking along +x (OpenCV axes)
WORLD_FROM_CAMERA = np.array([[0.0, 0.0, 1.0, -3.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0, 0, 0, 1.0]])
K = np.array([1000.0, 1000.0, 320.0, 240.0])


def _to_camera_by_hand(p_world):
    # x_cam = -y_w, y_cam = -(z_w - 1), z_cam = x_w + 3
    return np.stack([-p_world[..., 1], 1.0 - p_world[..., 2], p_world[..., 0] + 3.0], -1)


def _estimates(lm_cam, px_offset=(0.0, 0.0)):
    u = K[0] * lm_cam[..., 0] / lm_cam[..., 2] + K[2] + px_offset[0]
    v = K[1] * lm_cam[..., 1] / lm_cam[..., 2] + K[3] + px_offset[1]
    T = lm_cam.shape[0]
    return KinematicEstimates(fps=30.0, image_size=(640, 480), intrinsics=K, convention="diffphy22",
                              keypoints_2d=np.stack([u, v], -1), confidence_2d=np.ones((T, 22)),
                              joints_3d=lm_cam.copy())


def test_track_metrics_standing_body_against_hand_made_camera_and_reference():
    shape, q, lm = _standing()
    scene = Scene(world_from_camera=WORLD_FROM_CAMERA)
    lm_cam = _to_camera_by_hand(lm)
    est = _estimates(lm_cam, px_offset=(3.0, 4.0))
    ref = _estimates(lm_cam + np.array([0.0, 0.0, 0.02]))  # 2 cm further away
    bad = np.zeros(q.shape[0], bool)
    bad[0] = True
    ref.joints_3d[0] += 5.0  # a bad frame's error must not count
    m = metrics.track_metrics(shape, q, lm, scene, est, ref, bad_frames=bad)
    assert set(m) == {"tv", "foot_skate_pct", "contact_pct", "penetration_mm", "penetration_max_mm",
                      "foot_skate_2cm_band_pct", "contact_2cm_band_pct", "mpjpe_2d", "mpjpe_g", "mpjpe", "mpjpe_pa"}
    assert m["mpjpe_2d"] == pytest.approx(5.0)
    assert m["mpjpe_g"] == pytest.approx(20.0)
    assert m["mpjpe"] == pytest.approx(0.0, abs=1e-9)
    assert m["mpjpe_pa"] == pytest.approx(0.0, abs=1e-6)
    assert m["tv"] == pytest.approx(0.0, abs=1e-12)
    assert m["contact_pct"] == 100.0  # soles at z = 0
    assert m["foot_skate_pct"] == 0.0
    assert m["penetration_mm"] == pytest.approx(0.0, abs=1e-9)
    # without estimates and reference: no image error, no ground-truth errors
    m0 = metrics.track_metrics(shape, q, lm, scene)
    assert m0["mpjpe_2d"] is None and "mpjpe_g" not in m0


def test_track_metrics_sliding_sunken_body():
    shape, q, lm = _standing(dx=0.03)  # slides 3 cm per frame
    q[:, 2] -= 0.01
    lm = lm - np.array([0, 0, 0.01])
    m = metrics.track_metrics(shape, q, lm, Scene(world_from_camera=WORLD_FROM_CAMERA))
    assert m["foot_skate_pct"] == 100.0
    assert m["penetration_mm"] == pytest.approx(10.0)
    assert m["penetration_max_mm"] == pytest.approx(10.0)


def test_report_on_a_result_is_json_ready_and_rejects_other_clips():
    shape, q_kin, lm_kin = _standing(T=6)
    _, q_phys, lm_phys = _standing(T=6, dx=0.03)
    T = q_kin.shape[0]
    res = ReconstructionResult(
        fps=30.0, sim_dt_s=0.002, body=shape, scene=Scene(world_from_camera=WORLD_FROM_CAMERA),
        intrinsics=K, image_size=(640, 480), kin_qpos_frames=q_kin, qpos_frames=q_phys,
        qpos_steps=q_phys, qvel_steps=np.zeros((T, 54)), landmarks_world=lm_phys, kin_landmarks_world=lm_kin,
        joint_torques_nm=np.zeros((T, 48)), contact_force_n=np.zeros((T, 2, 3)),
        contact_cop_m=np.zeros((T, 2, 3)), contact_groups=("l_foot", "r_foot"), loss_history=np.zeros(1),
        bad_frames=np.zeros(T, bool))
    ref = _estimates(_to_camera_by_hand(lm_kin))
    rep = metrics.report(res, reference=ref)
    assert rep["kinematics"]["mpjpe_g"] == pytest.approx(0.0, abs=1e-9)
    # physics drifts 3 cm per frame along world x = camera z: mean drift over frames 0..5
    assert rep["physics"]["mpjpe_g"] == pytest.approx(30.0 * np.arange(T).mean())
    assert rep["physics"]["foot_skate_pct"] == 100.0 and rep["kinematics"]["foot_skate_pct"] == 0.0
    assert rep["physics"]["mpjpe_2d"] is None
    text = json.dumps(rep, allow_nan=False)  # no NaN anywhere
    assert "mpjpe_pa" in text
    table = metrics.format_table(rep)
    assert "kinematics" in table and "physics" in table and "–" in table
    from diffphy_core.errors import InputError

    with pytest.raises(InputError, match="frames"):
        metrics.report(res, reference=ref.slice(0, 4))


def test_evaluate_command_writes_json_and_table(tmp_path, capsys):
    from diffphy_core import estimates as est_mod
    from diffphy_core.cli import main

    shape, q, lm = _standing(T=6)
    T = q.shape[0]
    res = ReconstructionResult(
        fps=30.0, sim_dt_s=0.002, body=shape, scene=Scene(world_from_camera=WORLD_FROM_CAMERA),
        intrinsics=K, image_size=(640, 480), kin_qpos_frames=q, qpos_frames=q, qpos_steps=q,
        qvel_steps=np.zeros((T, 54)), landmarks_world=lm, kin_landmarks_world=lm,
        joint_torques_nm=np.zeros((T, 48)), contact_force_n=np.zeros((T, 2, 3)),
        contact_cop_m=np.zeros((T, 2, 3)), contact_groups=("l_foot", "r_foot"), loss_history=np.zeros(1),
        bad_frames=np.zeros(T, bool))
    res.save(tmp_path / "result.npz")
    lm_cam = _to_camera_by_hand(lm)
    est_mod.save(_estimates(lm_cam + np.array([0.003, 0.004, 0.0])), tmp_path / "ref.npz")
    est_mod.save(_estimates(lm_cam, px_offset=(0.0, 2.0)), tmp_path / "est.npz")
    rc = main(["evaluate", str(tmp_path / "result.npz"), "--reference", str(tmp_path / "ref.npz"),
               "--estimates", str(tmp_path / "est.npz"), "--json", str(tmp_path / "out" / "m.json")])
    assert rc == 0
    out = json.loads((tmp_path / "out" / "m.json").read_text())
    for row in ("kinematics", "physics"):
        assert out[row]["mpjpe_g"] == pytest.approx(5.0)
        assert out[row]["mpjpe_2d"] == pytest.approx(2.0)
    assert "MPJPE-G" in capsys.readouterr().out
    # a reference of another length is a user error naming the file, not a traceback
    est_mod.save(_estimates(lm_cam[:4]), tmp_path / "short.npz")
    assert main(["evaluate", str(tmp_path / "result.npz"), "--reference", str(tmp_path / "short.npz")]) == 2
    assert "short.npz" in capsys.readouterr().err


def test_estimates_metrics_of_raw_input():
    _, _, lm = _standing(T=6)
    lm_cam = _to_camera_by_hand(lm)
    ref = _estimates(lm_cam)
    est = _estimates(lm_cam + np.array([0.0, 0.03, 0.04]), px_offset=(0.0, 0.0))
    est.confidence_2d[:, 5] = 0.0  # an undetected landmark drops out
    est.joints_3d[:, 5] += 9.0
    m = metrics.estimates_metrics(est, ref)
    assert m["mpjpe_g"] == pytest.approx(50.0)
    assert m["mpjpe"] == pytest.approx(0.0, abs=1e-9)
    assert m["mpjpe_2d"] > 0 and m["tv"] == pytest.approx(0.0, abs=1e-12)
    assert "input" in metrics.format_table({"input": m, "kinematics": {}, "physics": {}})
