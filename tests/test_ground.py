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
    its camera: the estimated ground is the demo's floor (synth.demo.make_demo's world z = 0)."""
    import tempfile

    from diffphy_core import synth

    with tempfile.TemporaryDirectory() as d:
        z = np.load(synth.demo.make_demo(d, seed=0, video=False)["ground_truth"])
        Twc, qw = z["world_from_camera"], z["qpos_world"]
    shape = synth.motion.demo_body(synth.motion.load_motion())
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


def _hop_in_place(tmp_path, seconds=2.0):
    """World poses (T, 71) at 30 fps and the body of a squat, a hop straight up (both feet 10 cm
    off the floor for about 0.2 s) and a landing squat, leaning forwards 20 degrees in the squats:
    no step, so every contact is the same two footprints, and the trunk is no guide to up. Made
    with the demo's own generator (synth.motion.motion_qpos keeps planted soles flat on z = 0)."""
    import json

    from diffphy_core import synth

    t = [0.0, 0.4, 0.8, 1.0, 1.15, 1.3, 1.5, 2.0]
    zero = [0.0] * len(t)
    spec = {
        "fps": 30.0, "duration_s": seconds, "subject": {"height_m": 1.75, "mass_kg": 70.0},
        "camera": {"image_size_px": [1280, 720], "focal_px": 1000.0, "position_m": [3, 0, 1.5], "look_at_m": [0, 0, 1]},
        "pelvis": {"t": t, "x": zero, "y": zero, "roll": zero, "yaw": zero,
                   "drop": [0.02, 0.15, 0.15, 0.05, 0.0, 0.05, 0.15, 0.02],
                   "pitch": [0.0, 0.35, 0.35, 0.1, 0.0, 0.1, 0.35, 0.0]},
        "feet": {f: {"t": t, "x": zero, "y": [y] * len(t), "yaw": zero,
                     "lift": [0.0, 0.0, 0.0, 0.0, 0.10, 0.0, 0.0, 0.0]} for f, y in (("l_ankle", 0.1), ("r_ankle", -0.1))},
        "joints": {"l_shoulder": {"t": [0.0, 1.0, 2.0], "rotvec": [[0, 0, 0], [0, -0.8, 0], [0, 0, 0]]}},
    }
    path = tmp_path / "hop.json"
    path.write_text(json.dumps(spec))
    motion = synth.motion.load_motion(path)
    shape = synth.motion.demo_body(motion)
    return shape, synth.motion.motion_qpos(motion, shape)


def _tilted_camera():
    """camera_from_world rotation and centre of a camera 3.3 m away, 2 m up, looking down at the
    hips and rolled 7 degrees about its optical axis."""
    from diffphy_core import synth

    Twc = synth.motion.look_at((2.8, -1.6, 2.0), (0.0, 0.0, 0.7))
    Twc[:3, :3] = Twc[:3, :3] @ Rotation.from_euler("z", 7.0, degrees=True).as_matrix()
    return Twc[:3, :3].T, Twc[:3, 3]


def test_hop_in_place_tilted_camera(tmp_path):
    """Not a walk: squat, hop and land on the same two footprints, bent forwards, seen by a pitched
    and rolled camera: clean poses give the floor within a degree."""
    shape, qw = _hop_in_place(tmp_path)
    R_cw, C = _tilted_camera()
    W = estimate_ground(shape, _to_camera(qw, R_cw, C), fps=30.0)
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 1.0
    assert abs(W[2, 3] - C[2]) < 0.02


def test_hop_in_place_monocular_errors(tmp_path):
    """The same hop as a monocular estimator returns it: the body 2 % too far or near, wandering
    frame by frame along the line of sight (a random walk of 2 % per sqrt(s), as synth.error_model.ErrorParams),
    and floating up and down by 3 cm (one sigma, over 0.6 s). Footprints of different frames then
    disagree in height by centimetres along the line of sight, which read as a slope 10 degrees off
    before the ground used still contacts with a wandering height; now within 3 degrees."""
    from scipy.ndimage import gaussian_filter1d

    shape, qw = _hop_in_place(tmp_path)
    R_cw, C = _tilted_camera()
    rng = np.random.default_rng(7)
    T = len(qw)
    qw = qw.copy()
    wander = gaussian_filter1d(rng.standard_normal(T + 60), 18.0)[30:-30]
    qw[:, 2] += 0.03 * wander / wander.std()
    qc = _to_camera(qw, R_cw, C)
    depth = 1.0 + 0.02 + np.concatenate([[0.0], np.cumsum(rng.standard_normal(T - 1) * 0.02 / np.sqrt(30.0))])
    qc[:, :3] *= depth[:, None]
    W = estimate_ground(shape, qc, fps=30.0)
    assert _angle_deg(W[2, :3], R_cw @ np.array([0.0, 0.0, 1.0])) < 3.0


def test_demo_noisy_estimates_ground():
    """The built-in demo's own noisy estimates (seed 0) through pipeline.prepare: the ground is
    within 3 degrees of the demo's floor (13.5 degrees before the ground used still contacts; the
    error model's own lean of the whole body, 1.7 degrees on average for this seed, is a floor)."""
    import tempfile

    from diffphy_core import estimates, pipeline, synth
    from diffphy_core.bench.accuracy import up_angle_deg

    with tempfile.TemporaryDirectory() as d:
        paths = synth.demo.make_demo(d, seed=0, video=False)
        est = estimates.load(paths["estimates"])
        Twc = np.load(paths["ground_truth"])["world_from_camera"]
    setup = pipeline.prepare(est)
    assert up_angle_deg(setup.scene.world_from_camera, Twc[2, :3]) < 3.0


def test_depth_drift_recovers_a_sliding_footprint():
    """Two still footprints (one foot, then the other) seen through a depth error that changes
    every frame: the error along each frame's line of sight comes back to 2 mm (the weak smoothness
    between frames costs a millimetre against 2 cm frame-to-frame jumps), up to the
    one common shift no footprint can show."""
    from diffphy_core.ground import depth_drift_m

    rng = np.random.default_rng(3)
    T = 60
    a = np.array([0.3, 1.2, 4.0]) + rng.normal(0, 0.03, (8, 3))  # a footprint's points, camera frame
    b = a + np.array([-0.4, 0.0, 0.5])
    rays = np.tile(np.array([0.0, 0.25, 1.0]) / np.linalg.norm([0.0, 0.25, 1.0]), (T, 1))
    rays[:, 0] = np.linspace(-0.05, 0.05, T)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    d_true = 0.05 * np.sin(np.arange(T) / 5.0) + 0.02 * rng.standard_normal(T)
    pts = np.concatenate([np.broadcast_to(a, (T, 8, 3)), np.broadcast_to(b, (T, 8, 3))], 1) + d_true[:, None, None] * rays[:, None]
    w = np.zeros((T, 16))
    w[:40, :8] = 1.0 / 8
    w[25:, 8:] = 1.0 / 8  # both feet down in frames 25-39
    d = depth_drift_m(pts, w, rays)
    np.testing.assert_allclose(d - d.mean(), d_true - d_true.mean(), atol=2e-3)


def test_speed_across_view_ignores_the_line_of_sight():
    from diffphy_core.ground import speed_across_view_m_s

    T = 30
    t = np.arange(T) / 30.0
    p0 = np.array([0.5, 1.0, 4.0])
    ray = p0 / np.linalg.norm(p0)
    along = p0 + t[:, None] * ray  # 1 m/s towards the far wall, straight along the line of sight
    side = p0 + t[:, None] * np.array([1.0, 0.0, 0.0]) * 0.5
    v = speed_across_view_m_s(np.stack([along, side], 1), 30.0)
    assert v[:, 0].max() < 0.01
    np.testing.assert_allclose(v[2:-2, 1], 0.5 * np.linalg.norm(np.cross(ray, [1.0, 0, 0])), rtol=0.05)
    jump = np.broadcast_to(p0, (T, 1, 3)).copy()
    jump[15, 0, 0] += 0.2  # a one-frame left/right swap
    assert speed_across_view_m_s(jump, 30.0)[15, 0] > 5.0


def _shared_mocap_ground(name, protocol, start_s, seed=0):
    from diffphy_core import pipeline
    from diffphy_core.bench import accuracy

    DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    path = DATA / "mocap" / name
    if not path.is_file():
        pytest.skip(f"shared mocap not found at {path}")
    est, _, Twc = accuracy.make_inputs(path, protocol, 4.0, start_s, seed)
    return accuracy.up_angle_deg(pipeline.prepare(est).scene.world_from_camera, Twc[2, :3])


@pytest.mark.shared
def test_shared_mocap_hops_ground():
    """CMU 131 (start, hops on the left foot, stop), clean and as the noisy protocol gives it: the
    kinematics-only benchmark's ground_angle_deg within 3 degrees (it was 8.5 and 14.7)."""
    assert _shared_mocap_ground("cmu_131_03_start_hop_stop.bvh", "clean", 1.0) < 3.0
    assert _shared_mocap_ground("cmu_131_03_start_hop_stop.bvh", "noisy", 2.0, seed=0) < 3.0
