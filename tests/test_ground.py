"""Ground plane (eq. 1): a body walking on a known floor, seen by a known tilted camera."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from diffphy_core import body, camera, quat, skeleton
from diffphy_core.errors import InputError
from diffphy_core.ground import estimate_ground, plane_cost, qpos_to_camera, qpos_to_world, surface_points

J = {n: i for i, n in enumerate(skeleton.JOINTS)}


def _walk_world(shape, T=90, fps=30.0, jump=None, foot_roll_rad=None):
    """A walk in the world (z up) whose lowest capsule point touches z = 0 in every frame, except
    frames in `jump` (a boolean mask) which are lifted 0.3 m. Feet kept level (ankle undoes the
    hip and knee pitch), as a flat-footed stance is, unless foot_roll_rad (T, 2) rolls them
    sideways (an estimate's feet never lie quite flat)."""
    t = np.arange(T) / fps
    ph = 2 * np.pi * t
    rv = np.zeros((T, 16, 3))
    rv[:, J["l_hip"], 1], rv[:, J["r_hip"], 1] = -0.4 * np.sin(ph), 0.4 * np.sin(ph)
    rv[:, J["l_knee"], 1], rv[:, J["r_knee"], 1] = 0.6 * np.maximum(np.sin(ph), 0), 0.6 * np.maximum(-np.sin(ph), 0)
    for s in "lr":
        rv[:, J[f"{s}_ankle"], 1] = -(rv[:, J[f"{s}_hip"], 1] + rv[:, J[f"{s}_knee"], 1])
    rv[:, J["l_shoulder"], 1], rv[:, J["r_shoulder"], 1] = 0.3 * np.sin(ph), -0.3 * np.sin(ph)
    if foot_roll_rad is not None:
        rv[:, J["l_ankle"], 0], rv[:, J["r_ankle"], 0] = foot_roll_rad[:, 0], foot_roll_rad[:, 1]
    root_q = quat.exp(np.stack([0 * t, 0 * t, 0.3 + 0 * t], -1))
    root_p = np.stack([1.2 * t - 1.0, 0.3 * t, np.full(T, 0.9)], -1)
    jq = quat.exp(rv)
    bp, bq, _ = body.forward_kinematics(shape, root_p, root_q, jq)
    ends = body.capsule_endpoints_world(shape, bp, bq)
    root_p[:, 2] -= (ends[..., 2] - shape.capsule_radius_m[None, :, None]).min((1, 2))
    if jump is not None:
        root_p[jump, 2] += 0.3
    return np.concatenate([root_p, root_q, jq.reshape(T, -1)], -1)


def _camera(pitch_deg=20.0, roll_deg=5.0, centre=(-4.0, 0.2, 1.5)):
    """camera_from_world rotation (3, 3) and centre (3,) in the world: the camera looks along
    world +x, pitched down, rolled, 1.5 m above the floor and 4 m from the walk's start."""
    cam_axes0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # columns: cam x, y, z in the world
    R_wc = (cam_axes0 @ Rotation.from_euler("x", -pitch_deg, degrees=True).as_matrix()
            @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix())
    return R_wc.T, np.asarray(centre, float)


def _to_camera(qpos_w, R_cw, C):
    """World poses into the camera frame by hand (scipy rotations), independent of ground.py."""
    q = qpos_w.copy()
    q[:, :3] = (qpos_w[:, :3] - C) @ R_cw.T
    xyzw = (Rotation.from_matrix(R_cw) * Rotation.from_quat(np.roll(qpos_w[:, 3:7], -1, 1))).as_quat()
    q[:, 3:7] = np.roll(xyzw, 1, 1)
    return q


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.fixture(scope="module")
def walk():
    shape = body.make_body(1.75)
    T = 90
    jump = (np.arange(T) >= 40) & (np.arange(T) < 58)
    R_cw, C = _camera()
    qw = _walk_world(shape, T, jump=jump)
    return shape, qw, _to_camera(qw, R_cw, C), R_cw, C, jump


def test_recovers_plane_normal_and_camera_height(walk):
    shape, _, qc, R_cw, C, _ = walk
    W = estimate_ground(shape, qc)
    up_true_cam = R_cw @ np.array([0.0, 0.0, 1.0])
    assert _angle_deg(W[2, :3], up_true_cam) < 1.0
    # the camera centre (camera origin) in the estimated world sits at the true height
    assert abs(W[2, 3] - C[2]) < 0.01
    np.testing.assert_allclose(W[:3, :3] @ W[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(W[:3, :3]) > 0


def test_world_axes_and_origin(walk):
    shape, qw, qc, R_cw, C, _ = walk
    W = estimate_ground(shape, qc)
    # world x = the optical axis projected onto the ground
    optical_w_true = R_cw.T @ np.array([0.0, 0.0, 1.0])
    flat = optical_w_true - optical_w_true[2] * np.array([0, 0, 1.0])
    x_cam = R_cw @ flat
    assert _angle_deg(W[0, :3], x_cam) < 1.0
    # origin under the first frame's pelvis; the pelvis keeps its height above the floor
    p0 = camera.transform_points(W, qc[0, :3])
    assert np.hypot(p0[0], p0[1]) < 1e-9
    assert abs(p0[2] - qw[0, 2]) < 0.01


def test_jumping_frames_do_not_pull_the_plane(walk):
    shape, _, qc, _, C, jump = walk
    W_all = estimate_ground(shape, qc)
    W_ground = estimate_ground(shape, qc[~jump])
    assert abs(W_all[2, 3] - W_ground[2, 3]) < 0.002
    # without clipping the same cost does lift the plane towards the airborne frames
    centres, radii = surface_points(shape, qc)
    n = W_all[2, :3]
    d = W_all[2, 3] - 0.0  # world z of the camera origin = plane offset for points in the camera frame
    lifted = [plane_cost(n, d - h, centres, radii, clip_m=1e3)[0] for h in (0.0, 0.03)]
    assert lifted[1] < lifted[0]
    clipped = [plane_cost(n, d - h, centres, radii)[0] for h in (0.0, 0.03)]
    assert clipped[1] > clipped[0]


def test_steeper_camera_standing_still():
    shape = body.make_body(1.60)
    T = 20
    qw = _walk_world(shape, T)
    qw[:, 7:] = quat.identity((T, 16)).reshape(T, -1)  # standing at rest: feet flat
    qw[:, 2] = shape.standing_root_height_m
    qw[:, 0:2] = 0.0
    R_cw, C = _camera(pitch_deg=35.0, roll_deg=-8.0, centre=(-3.0, 1.0, 2.2))
    W = estimate_ground(shape, _to_camera(qw, R_cw, C))
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 1.0
    assert abs(W[2, 3] - 2.2) < 0.01


def test_qpos_to_world_moves_the_body_rigidly(walk):
    shape, _, qc, _, _, _ = walk
    W = estimate_ground(shape, qc)
    qw = qpos_to_world(qc, W)
    T = qc.shape[0]
    _, _, lm_c = body.forward_kinematics(shape, qc[:, :3], qc[:, 3:7], qc[:, 7:].reshape(T, -1, 4))
    _, _, lm_w = body.forward_kinematics(shape, qw[:, :3], qw[:, 3:7], qw[:, 7:].reshape(T, -1, 4))
    np.testing.assert_allclose(lm_w, camera.transform_points(W, lm_c), atol=1e-9)
    np.testing.assert_array_equal(qw[:, 7:], qc[:, 7:])
    back = qpos_to_camera(qw, W)
    np.testing.assert_allclose(back[:, :3], qc[:, :3], atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(back[:, 3:7] * qc[:, 3:7], -1)), 1.0, atol=1e-9)


def test_plane_cost_gradient_matches_finite_differences(walk):
    shape, _, qc, _, _, _ = walk
    centres, radii = surface_points(shape, qc[:10])
    rng = np.random.default_rng(0)
    n = np.array([0.05, -0.95, -0.3])
    n /= np.linalg.norm(n)
    d = 0.9
    _, g_n, g_d = plane_cost(n, d, centres, radii)
    eps = 1e-6
    num_d = (plane_cost(n, d + eps, centres, radii)[0] - plane_cost(n, d - eps, centres, radii)[0]) / (2 * eps)
    assert abs(num_d - g_d) < 1e-5 * max(1.0, abs(g_d))
    v = rng.normal(size=3)
    num_n = (plane_cost(n + eps * v, d, centres, radii)[0] - plane_cost(n - eps * v, d, centres, radii)[0]) / (2 * eps)
    assert abs(num_n - g_n @ v) < 1e-5 * max(1.0, abs(num_n))


def test_bad_input_is_reported():
    shape = body.make_body()
    with pytest.raises(InputError, match="qpos_cam"):
        estimate_ground(shape, np.zeros((5, 70)))
    q = np.zeros((3, 71))
    q[:, 3] = 1.0
    q[1, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        estimate_ground(shape, q)


def test_straight_walk_across_the_view():
    """Contact points of a straight walk form a narrow strip: the tilt about it must come out right
    (a least-variance fit flips the plane by 90 degrees here)."""
    shape = body.make_body(1.75)
    T = 90
    roll = np.radians(3.0) * np.random.default_rng(5).standard_normal((T, 2))
    qw = _walk_world(shape, T, foot_roll_rad=roll)
    # walk along world y (across the image of a camera looking along +x), no drift sideways
    yaw = np.pi / 2
    qw[:, 3:7] = quat.exp(np.array([0.0, 0.0, yaw]))
    t = np.arange(T) / 30.0
    qw[:, 0] = 0.0
    qw[:, 1] = 1.2 * t - 1.6
    R_cw, C = _camera(pitch_deg=20.0, roll_deg=5.0, centre=(-4.5, 0.0, 1.5))
    W = estimate_ground(shape, _to_camera(qw, R_cw, C))
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 1.0
    assert abs(W[2, 3] - 1.5) < 0.03


@pytest.mark.shared
def test_shared_mocap_walk_ground():
    """Clean Bandai walk seen by the BVH importer's virtual camera: the plane from the retargeted
    capsule body is within a few degrees and centimetres (capsule feet are not the mocap's feet)."""
    DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    path = DATA / "mocap" / "bandai1_walk_normal_001.bvh"
    if not path.is_file():
        pytest.skip(f"shared mocap not found at {path}")
    from diffphy_core.importers import bvh
    from diffphy_core.retarget import solve_ik

    lm_w, fps = bvh.bvh_landmarks_world(bvh.load_bvh(path))
    est, W_true = bvh.mocap_to_estimates(lm_w[:120], fps)
    shape = body.body_from_estimates(est)
    lm3, _, w = est.landmarks()
    W = estimate_ground(shape, solve_ik(shape, lm3, w))
    assert _angle_deg(W[2, :3], W_true[2, :3]) < 2.0
    assert abs(W[2, 3] - W_true[2, 3]) < 0.12


def _still_pose(shape, T, rotvec_by_joint):
    """T identical frames of a pose (joint -> rotation vector) whose lowest capsule point touches
    z = 0, at the origin facing +x, plus small sway of the free arms so frames differ."""
    rv = np.zeros((T, 16, 3))
    for j, v in rotvec_by_joint.items():
        rv[:, J[j]] = v
    rv[:, J["l_shoulder"], 1] += 0.05 * np.sin(np.arange(T) / 3.0)
    jq = quat.exp(rv)
    root_q = quat.identity((T,))
    root_p = np.tile([0.0, 0.0, shape.standing_root_height_m], (T, 1))
    bp, bq, _ = body.forward_kinematics(shape, root_p, root_q, jq)
    ends = body.capsule_endpoints_world(shape, bp, bq)
    root_p[:, 2] -= (ends[..., 2] - shape.capsule_radius_m[None, :, None]).min((1, 2))
    return np.concatenate([root_p, root_q, jq.reshape(T, -1)], -1)


def test_standing_still_bent_forward():
    """Both feet flat on z = 0, the trunk bent 35 degrees forward (the mean trunk direction is no
    guide to up): the 20 lowest points lie along one sole line, about which eq. 1 alone is free to
    pivot; both soles together fix the plane."""
    shape = body.make_body(1.75)
    qw = _still_pose(shape, 30, {"spine1": (0, 0.25, 0), "spine2": (0, 0.2, 0), "spine3": (0, 0.15, 0)})
    R_cw, C = _camera(pitch_deg=25.0, roll_deg=6.0, centre=(-3.0, 1.5, 1.6))
    W = estimate_ground(shape, _to_camera(qw, R_cw, C))
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 1.0
    assert abs(W[2, 3] - 1.6) < 0.01


def test_standing_on_one_foot():
    """Balancing on the flat left foot, right thigh raised 80 degrees, trunk leaning sideways: the
    plane is the one under that sole (its heel and both sole edges), not one pivoted about a sole
    edge towards the trunk's lean (the old estimate was 16 degrees off). One sole is 7 cm wide,
    so the support prior keeps a little say: 2 degrees."""
    shape = body.make_body(1.70)
    qw = _still_pose(shape, 30, {"r_hip": (0, -1.4, 0), "r_knee": (0, 1.5, 0),
                                 "spine1": (0.2, 0, 0), "spine2": (0.2, 0, 0)})
    R_cw, C = _camera(pitch_deg=15.0, roll_deg=-4.0, centre=(-3.5, -1.0, 1.4))
    W = estimate_ground(shape, _to_camera(qw, R_cw, C))
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 2.0
    # the sole rests on the estimated ground (the camera 3.6 m away sees the residual tilt as height)
    qe = qpos_to_world(_to_camera(qw, R_cw, C), W)
    bp, bq, _ = body.forward_kinematics(shape, qe[:, :3], qe[:, 3:7], qe[:, 7:].reshape(len(qe), -1, 4))
    ends = body.capsule_endpoints_world(shape, bp, bq)
    assert np.abs((ends[..., 2] - shape.capsule_radius_m[None, :, None]).min((1, 2))).max() < 0.005


def test_demo_ground_truth_ground():
    """The built-in demo's clean ground-truth motion (feet planted, a squat, a side step) seen by
    its camera: the estimated ground is the demo's floor (synth.make_demo's world z = 0)."""
    import tempfile

    from diffphy_core import synth

    with tempfile.TemporaryDirectory() as d:
        z = np.load(synth.make_demo(d, seed=0, video=False)["ground_truth"])
        Twc, qw = z["world_from_camera"], z["qpos_world"]
    shape = synth.demo_body(synth.load_motion())
    W = estimate_ground(shape, _to_camera(qw, Twc[:3, :3].T, Twc[:3, 3]))
    assert _angle_deg(W[2, :3], Twc[2, :3]) < 1.0
    assert abs(W[2, 3] - Twc[2, 3]) < 0.01


def test_centre_of_mass_matches_mujoco():
    """sample_masses_kg / centre_of_mass against MuJoCo's own whole-body centre of mass of the
    same body (body.body_spec) in a bent pose."""
    import mujoco

    from diffphy_core.ground import centre_of_mass, sample_masses_kg

    shape = body.make_body(1.80, 82.0)
    qw = _still_pose(shape, 1, {"r_hip": (0, -1.0, 0), "l_elbow": (0, -1.2, 0), "spine2": (0.3, 0.2, 0.1)})
    qw[0, 3:7] = quat.exp(np.array([0.1, -0.2, 0.7]))
    model = body.body_spec(shape).compile()
    data = mujoco.MjData(model)
    data.qpos[:] = qw[0]
    mujoco.mj_forward(model, data)
    centres, _ = surface_points(shape, qw)
    m = sample_masses_kg(shape)
    assert abs(m.sum() - model.body_subtreemass[1]) < 1e-9
    np.testing.assert_allclose(centre_of_mass(centres, m)[0], data.subtree_com[1], atol=1e-6)
