"""Synthetic ground truth (checked with MuJoCo C geometry) and the estimator error model (each
error source's statistics against its parameter, with every other source switched off)."""
from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from diffphy_core import body, camera, estimates, quat, skeleton, synth
from diffphy_core.errors import InputError

FPS = 30.0


@pytest.fixture(scope="module")
def demo():
    spec = synth.motion.load_motion()
    shape = synth.motion.demo_body(spec)
    qpos = synth.motion.motion_qpos(spec, shape)
    Twc, K, size = synth.motion.demo_camera(spec)
    return spec, shape, qpos, Twc, K, size


@pytest.fixture(scope="module")
def mj(demo):
    """MuJoCo C kinematics of the GT poses: geoms, landmark sites, whole-body COM per frame."""
    _, shape, qpos, _, _, _ = demo
    model = body.body_spec(shape).compile()
    data = mujoco.MjData(model)
    sites = body.landmark_site_ids(model)
    geom_body = [model.body(model.geom_bodyid[g]).name for g in range(model.ngeom)]
    out = {"low": [], "sole_z": [], "foot_xy": [], "sites": [], "com": []}
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        half = model.geom_size[:, 1]
        axis = data.geom_xmat.reshape(-1, 3, 3)[:, :, 2]
        ends = np.stack([data.geom_xpos + half[:, None] * axis, data.geom_xpos - half[:, None] * axis], 1)
        out["low"].append(ends[..., 2].min(1) - model.geom_size[:, 0])
        out["sole_z"].append(ends[..., 2])
        out["foot_xy"].append(ends[..., :2])
        out["sites"].append(data.site_xpos[sites].copy())
        out["com"].append(data.subtree_com[model.body("pelvis").id].copy())
    out = {k: np.array(v) for k, v in out.items()}
    out["radius"] = model.geom_size[:, 0].copy()
    out["foot_geoms"] = {s: np.array([g for g in range(model.ngeom) if geom_body[g] == f"{s}_ankle"]) for s in "lr"}
    return out


# ---------------------------------------------------------------- ground-truth motion
def test_gt_feet_never_penetrate_and_do_not_slide_in_stance(mj):
    assert mj["low"].min() > -1e-6  # no capsule below z = 0 in any frame
    for s in "lr":
        g = mj["foot_geoms"][s]
        stance = mj["low"][:, g].min(1) < 1e-6
        assert stance.sum() >= 60  # both feet carry weight most of the clip
        both = stance[1:] & stance[:-1]
        slide = np.linalg.norm(np.diff(mj["foot_xy"][:, g], axis=0), axis=-1).max((1, 2))
        assert slide[both].max() < 2e-3
        # flat foot: every sole capsule end at the same height while planted
        z = mj["sole_z"][stance][:, g]
        assert np.ptp(z, axis=(1, 2)).max() < 1e-6


def test_gt_has_a_swing_phase_a_squat_and_stays_balanced(demo, mj):
    _, shape, qpos, _, _, _ = demo
    g = mj["foot_geoms"]["r"]
    assert mj["low"][:, g].min(1).max() > 0.03  # the right foot lifts during the side step
    idx = {n: i for i, n in enumerate(skeleton.LANDMARKS)}
    s = mj["sites"]
    thigh = s[:, idx["l_knee"]] - s[:, idx["l_hip"]]
    shin = s[:, idx["l_ankle"]] - s[:, idx["l_knee"]]
    knee_deg = np.degrees(np.arccos(np.sum(thigh * shin, -1) / np.linalg.norm(thigh, axis=-1) / np.linalg.norm(shin, axis=-1)))
    assert 50 < knee_deg.max() < 75
    # centre of mass above the support polygon of the planted feet in every frame
    for t in range(len(qpos)):
        pts = []
        for side in "lr":
            gi = mj["foot_geoms"][side]
            if mj["low"][t, gi].min() < 1e-6:
                for gg in gi:
                    for e in range(2):
                        ring = np.linspace(0, 2 * np.pi, 16, endpoint=False)
                        pts.append(mj["foot_xy"][t, gg, e] + mj["radius"][gg] * np.stack([np.cos(ring), np.sin(ring)], -1))
        hull = ConvexHull(np.concatenate(pts))
        margin = -(hull.equations[:, :2] @ mj["com"][t, :2] + hull.equations[:, 2]).max()
        assert margin > 0.01, f"frame {t}: COM {mj['com'][t]} outside the support"


def test_gt_joints_within_anatomical_limits_and_smooth(demo):
    _, _, qpos, _, _, _ = demo
    rv = quat.log(skeleton.split_qpos(qpos)[2])
    lim = skeleton.joint_limits_array()
    assert np.all(rv >= lim[None, :, :, 0] - 1e-9) and np.all(rv <= lim[None, :, :, 1] + 1e-9)
    # no pose jumps: the body moves slowly (< 1 m/s), only the waving hand faster (< 3 m/s)
    _, _, lm = body.forward_kinematics(synth.motion.demo_body(synth.motion.load_motion()), *skeleton.split_qpos(qpos))
    speed = np.linalg.norm(np.diff(lm, axis=0), axis=-1).max(0) * FPS
    arms = np.array([n.endswith(("elbow", "wrist")) for n in skeleton.LANDMARKS])
    assert speed[~arms].max() < 1.0 and speed[arms].max() < 3.0


def test_two_bone_ik_reaches_the_target_exactly():
    rng = np.random.default_rng(3)
    T = 50
    hip = rng.normal(size=(T, 3)) * 0.1 + [0, 0, 0.9]
    hip_R = quat.to_matrix(quat.exp(rng.normal(size=(T, 3)) * 0.3))
    ankle = hip + np.stack([rng.uniform(-0.2, 0.2, T), rng.uniform(-0.2, 0.2, T), -rng.uniform(0.5, 0.75, T)], -1)
    yaw = rng.uniform(-0.5, 0.5, T)
    foot_R = quat.to_matrix(quat.exp(np.stack([0 * yaw, 0 * yaw, yaw], -1)))
    hl, kl, al, reach = synth.motion.two_bone_leg_ik(hip, hip_R, ankle, foot_R, 0.42, 0.40)
    assert np.all(reach < 1)
    R_thigh = hip_R @ hl
    R_shin = R_thigh @ kl
    knee = hip + 0.42 * R_thigh @ np.array([0, 0, -1.0])
    reached = knee + 0.40 * R_shin @ np.array([0, 0, -1.0])
    np.testing.assert_allclose(reached, ankle, atol=1e-9)
    np.testing.assert_allclose(R_shin @ al, foot_R, atol=1e-9)
    # the knee is a hinge about its own y axis that bends forwards (positive y rotation)
    rv = quat.log(quat.from_matrix(kl))
    assert np.abs(rv[:, [0, 2]]).max() < 1e-9 and rv[:, 1].min() > 0


def test_camera_looks_at_its_target(demo):
    spec, _, _, Twc, K, size = demo
    cam = camera.invert_transform(Twc)
    target = camera.transform_points(cam, np.asarray(spec.camera["look_at_m"]))
    np.testing.assert_allclose(camera.project(target, K), [size[0] / 2, size[1] / 2], atol=1e-9)
    up = camera.project(camera.transform_points(cam, np.asarray(spec.camera["look_at_m"]) + [0, 0, 0.5]), K)
    assert up[1] < size[1] / 2 - 100 and abs(up[0] - size[0] / 2) < 30  # world up is image up
    np.testing.assert_allclose(Twc[:3, :3] @ Twc[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Twc[:3, :3]) > 0
    d = np.linalg.norm(Twc[:3, 3] - [0, 0, Twc[2, 3]])
    assert 3.5 <= d <= 4.0 and 1.2 <= Twc[2, 3] <= 1.5


def test_keypoints_map_onto_mujoco_landmark_sites(demo, mj):
    _, shape, qpos, Twc, K, size = demo
    cam = camera.invert_transform(Twc)
    sites_cam = camera.transform_points(cam, mj["sites"])
    for conv in ("blazepose33", "coco17", "diffphy22"):
        est = synth.motion.clean_estimates(shape, qpos, Twc, K, size, FPS, conv)
        lm3, lm2, _ = est.landmarks()
        ok = np.isfinite(lm3).all(-1)
        np.testing.assert_allclose(lm3[ok], sites_cam[ok], atol=1e-9)
        # 2D of landmarks made from one keypoint = the projected site (averages of several differ
        # by perspective, so they are checked in 3D only)
        single = np.array([len(skeleton.CONVENTION_MAPS[conv].get(n, [])) == 1 for n in skeleton.LANDMARKS])
        np.testing.assert_allclose(lm2[:, single], camera.project(sites_cam, K)[:, single], atol=1e-6)
    bp = synth.motion.keypoints_world(shape, qpos, "blazepose33")
    names = skeleton.BLAZEPOSE33
    nose, eye = bp[:, names.index("nose")], bp[:, names.index("left_eye")]
    assert np.all(np.linalg.norm(nose - eye, axis=-1) < 0.06)
    assert np.all(bp[:, names.index("left_eye"), 2] > bp[:, names.index("mouth_left"), 2] - 0.2)


def test_bad_motion_files_name_the_field(tmp_path):
    raw = json.loads(synth.motion.DEFAULT_MOTION_PATH.read_text())
    raw["feet"]["r_ankle"]["y"] = [-0.1, -0.1, -0.6, -0.6, -0.6]  # out of the leg's reach
    p = tmp_path / "m.json"
    p.write_text(json.dumps(raw))
    spec = synth.motion.load_motion(p)
    with pytest.raises(InputError) as e:
        synth.motion.motion_qpos(spec, synth.motion.demo_body(spec))
    assert "reach" in str(e.value) and e.value.field == "pelvis.drop"
    raw["pelvis"]["t"] = [0.0, 0.0] + raw["pelvis"]["t"][2:]
    p.write_text(json.dumps(raw))
    with pytest.raises(InputError) as e:
        synth.motion.load_motion(p)
    assert e.value.field == "pelvis.t"
    p.write_text("{not json")
    with pytest.raises(InputError):
        synth.motion.load_motion(p)


# ---------------------------------------------------------------- error model
@pytest.fixture(scope="module")
def clean_long(demo):
    """The demo clip tiled 20 times (1800 frames): enough samples for error statistics."""
    _, shape, qpos, Twc, K, size = demo
    q = np.concatenate([qpos, qpos[::-1]] * 10)
    return synth.motion.clean_estimates(shape, q, Twc, K, size, FPS), Twc


def only(**kw) -> synth.error_model.ErrorParams:
    return dataclasses.replace(synth.error_model.ErrorParams.off(), **kw)


def test_corrupt_is_deterministic_per_seed(clean_long):
    clean, Twc = clean_long
    a = synth.error_model.corrupt(clean, np.random.default_rng(7), synth.error_model.ErrorParams(), Twc)
    b = synth.error_model.corrupt(clean, np.random.default_rng(7), synth.error_model.ErrorParams(), Twc)
    c = synth.error_model.corrupt(clean, np.random.default_rng(8), synth.error_model.ErrorParams(), Twc)
    for f in ("keypoints_2d", "confidence_2d", "joints_3d"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert not np.array_equal(np.nan_to_num(getattr(a, f)), np.nan_to_num(getattr(c, f)))


def test_no_error_leaves_keypoints_exact(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(0), synth.error_model.ErrorParams.off(), Twc)
    np.testing.assert_allclose(n.joints_3d, clean.joints_3d, atol=1e-12)
    np.testing.assert_array_equal(n.keypoints_2d, clean.keypoints_2d)


def test_3d_and_2d_jitter_sigma(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(1), only(jitter_3d_m=0.02, jitter_2d_px=3.0), Twc)
    e3 = n.joints_3d - clean.joints_3d
    assert abs(e3.std() / 0.02 - 1) < 0.2 and abs(e3.mean()) < 0.002
    e2 = n.keypoints_2d - clean.keypoints_2d
    depth = clean.joints_3d[..., 2]
    occ = depth > np.median(depth, 1, keepdims=True) + 0.08
    assert 0.05 < occ.mean() < 0.6
    assert abs(e2[~occ].std() / 3.0 - 1) < 0.2
    assert abs(e2[occ].std() / (3.0 * 2.5) - 1) < 0.2  # occluded points jitter more


def test_confidence_lower_for_occluded_and_badly_placed_points(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(2), only(jitter_2d_px=3.0, outlier_fraction=0.02), Twc)
    err = np.linalg.norm(n.keypoints_2d - clean.keypoints_2d, axis=-1)
    depth = clean.joints_3d[..., 2]
    occ = depth > np.median(depth, 1, keepdims=True) + 0.08
    c = n.confidence_2d
    assert c[occ].mean() < c[~occ].mean() - 0.2
    assert np.all((c > 0) & (c <= 1))
    vis = ~occ
    far, near = err[vis] > 40, err[vis] < 3
    assert far.sum() > 50 and c[vis][far].mean() < 0.2 * c[vis][near].mean()
    rank = lambda x: np.argsort(np.argsort(x))  # noqa: E731
    assert np.corrcoef(rank(err[vis]), rank(c[vis]))[0, 1] < -0.5


def test_dropped_frames_fraction_and_format(clean_long, tmp_path):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(3), only(drop_fraction=0.05, drop_burst_frames=3), Twc)
    dropped = n.confidence_2d.max(1) == 0
    assert dropped.sum() == round(0.05 * clean.n_frames)
    assert np.isnan(n.keypoints_2d[dropped]).all() and np.isnan(n.joints_3d[dropped]).all()
    assert np.isfinite(n.keypoints_2d[~dropped]).all()
    starts = np.flatnonzero(dropped & ~np.r_[False, dropped[:-1]])
    assert len(starts) <= dropped.sum() / 2  # they come in runs
    estimates.save(n, tmp_path / "e.npz")
    back = estimates.load(tmp_path / "e.npz")
    np.testing.assert_array_equal(back.bad_mask(), dropped)


def test_swapped_frames_exchange_left_and_right(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(4), only(swap_fraction=0.03), Twc)
    names = skeleton.BLAZEPOSE33
    L, R = names.index("left_wrist"), names.index("right_wrist")
    moved = np.abs(n.keypoints_2d - clean.keypoints_2d).max((1, 2)) > 1e-9
    assert moved.sum() == round(0.03 * clean.n_frames)
    np.testing.assert_array_equal(n.keypoints_2d[moved, L], clean.keypoints_2d[moved, R])
    np.testing.assert_allclose(n.joints_3d[moved, R], clean.joints_3d[moved, L], atol=1e-12)
    nose = names.index("nose")
    np.testing.assert_array_equal(n.keypoints_2d[:, nose], clean.keypoints_2d[:, nose])


def test_depth_error_lies_along_the_camera_ray(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(5), only(depth_bias_frac=0.05, depth_walk_frac_per_sqrt_s=0.05), Twc)
    e = n.joints_3d - clean.joints_3d
    ray = clean.joints_3d / np.linalg.norm(clean.joints_3d, axis=-1, keepdims=True)
    along = np.sum(e * ray, -1)
    lateral = np.linalg.norm(e - along[..., None] * ray, axis=-1)
    assert np.abs(along).mean() > 0.05
    # each point moves parallel to the ray through the body centre, which is within a few degrees
    # of its own ray at 4 m: lateral error is a small fraction of the depth error
    assert lateral.mean() < 0.2 * np.abs(along).mean()
    centre_ray = clean.joints_3d.mean(1) / np.linalg.norm(clean.joints_3d.mean(1), axis=-1, keepdims=True)
    np.testing.assert_allclose(np.cross(e, centre_ray[:, None]), 0, atol=1e-9)
    # the body centre stays on its own ray: its 2D position does not move
    c_clean = camera.project(clean.joints_3d.mean(1), clean.intrinsics)
    c_noisy = camera.project(n.joints_3d.mean(1), clean.intrinsics)
    np.testing.assert_allclose(c_noisy, c_clean, atol=1e-6)


def test_depth_bias_and_walk_statistics(demo):
    spec, shape, qpos, Twc, K, size = demo
    clean = synth.motion.clean_estimates(shape, qpos, Twc, K, size, FPS)
    T = clean.n_frames
    first, growth = [], []
    for seed in range(300):
        n = synth.error_model.corrupt(clean, np.random.default_rng(seed), only(depth_bias_frac=0.05, depth_walk_frac_per_sqrt_s=0.04), Twc)
        s = np.linalg.norm(n.joints_3d.mean(1), axis=-1) / np.linalg.norm(clean.joints_3d.mean(1), axis=-1) - 1
        first.append(s[0])
        growth.append(s[-1] - s[0])
    # truncated at ±2σ: the std of a 2σ-truncated normal is 0.880σ
    assert abs(np.std(first) / (0.05 * 0.880) - 1) < 0.2 and np.max(np.abs(first)) <= 0.1 + 1e-12
    assert abs(np.std(growth) / (0.04 * np.sqrt((T - 1) / FPS)) - 1) < 0.2


def test_drift_is_horizontal_and_at_the_given_speed(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(6), only(drift_m_per_s=0.05), Twc)
    e_w = (camera.transform_points(Twc, n.joints_3d) - camera.transform_points(Twc, clean.joints_3d)).mean(1)
    t = np.arange(clean.n_frames) / FPS
    np.testing.assert_allclose(e_w[:, 2], 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(e_w[:, :2], axis=-1), 0.05 * t, atol=1e-9)


def test_float_is_vertical_smooth_and_has_the_given_sigma(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(7), only(float_m=0.04, float_timescale_s=0.5), Twc)
    e_w = camera.transform_points(Twc, n.joints_3d) - camera.transform_points(Twc, clean.joints_3d)
    np.testing.assert_allclose(e_w[..., :2], 0, atol=1e-9)
    z = e_w[:, 0, 2]
    np.testing.assert_allclose(e_w[..., 2], np.repeat(z[:, None], e_w.shape[1], 1), atol=1e-9)
    assert abs(z.std() / 0.04 - 1) < 0.2
    assert (z > 0.01).any() and (z < -0.01).any()  # floats and penetrates
    assert np.corrcoef(z[1:], z[:-1])[0, 1] > 0.95  # slowly varying


def test_lean_rotates_the_body_about_its_feet(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(8), only(lean_rad=0.05), Twc)
    names = skeleton.BLAZEPOSE33
    a = camera.transform_points(Twc, clean.joints_3d)
    b = camera.transform_points(Twc, n.joints_3d)
    # rigid: pairwise distances kept
    for i, j in ((names.index("nose"), names.index("left_ankle")), (names.index("left_wrist"), names.index("right_hip"))):
        np.testing.assert_allclose(np.linalg.norm(b[:, i] - b[:, j], axis=-1), np.linalg.norm(a[:, i] - a[:, j], axis=-1), atol=1e-9)
    head = np.linalg.norm(b[:, names.index("nose")] - a[:, names.index("nose")], axis=-1)
    heel = np.linalg.norm(b[:, names.index("left_heel")] - a[:, names.index("left_heel")], axis=-1)
    assert heel.mean() < 0.15 * head.mean()
    # head moves by about angle x height; the lean angle per axis has σ 0.05 rad (two axes)
    height = a[:, names.index("nose"), 2] - a[:, names.index("left_heel"), 2]
    angle = head / height
    assert abs(np.sqrt(np.mean(angle ** 2)) / (0.05 * np.sqrt(2)) - 1) < 0.25


def test_foot_skate_moves_only_the_feet(clean_long):
    clean, Twc = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(9), only(skate_m_per_frame=0.005), Twc)
    names = skeleton.BLAZEPOSE33
    e_w = camera.transform_points(Twc, n.joints_3d) - camera.transform_points(Twc, clean.joints_3d)
    np.testing.assert_allclose(e_w[..., 2], 0, atol=1e-9)
    np.testing.assert_allclose(e_w[:, names.index("nose")], 0, atol=1e-9)
    la, lh, ra = (names.index(k) for k in ("left_ankle", "left_heel", "right_ankle"))
    np.testing.assert_allclose(e_w[:, la], e_w[:, lh], atol=1e-9)  # a foot skates as one piece
    inc = np.diff(e_w[:, la, :2], axis=0)
    assert abs(inc.std() / 0.005 - 1) < 0.2
    assert np.corrcoef(e_w[:, la, 0], e_w[:, ra, 0])[0, 1] < 0.5  # the feet skate independently


def test_corrupt_without_camera_uses_a_level_world(clean_long):
    clean, _ = clean_long
    n = synth.error_model.corrupt(clean, np.random.default_rng(10), only(float_m=0.03), None)
    e = n.joints_3d - clean.joints_3d
    # up in a level camera's world is -y of the camera: float moves points along camera y only
    np.testing.assert_allclose(e[..., [0, 2]], 0, atol=1e-9)
    assert e[..., 1].std() > 0.01
