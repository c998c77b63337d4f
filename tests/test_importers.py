"""Importers for MediaPipe, OpenPose/COCO-17, H36M-17 and SMPL-joint outputs, on small files the
tests write, checked against hand-made geometry (known translations, depths, units)."""
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from diffphy_core import camera, estimates, skeleton
from diffphy_core.errors import InputError
from diffphy_core.importers import h36m, mediapipe_video, openpose, smpl_joints

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
K = np.array([1000.0, 1100.0, 320.0, 240.0])


def _project(p, k=K):
    return np.stack([k[0] * p[..., 0] / p[..., 2] + k[2], k[1] * p[..., 1] / p[..., 2] + k[3]], -1)


def _body(rng, n):
    """n points of a 1.7 m tall, 0.4 m wide, 0.3 m deep body, hip-centred (x right, y down, z away)."""
    return rng.uniform([-0.2, -0.9, -0.15], [0.2, 0.8, 0.15], size=(n, 3))


# ------------------------------------------------------------------ translation solver / mediapipe
def test_from_mediapipe_arrays_synthetic():
    rng = np.random.default_rng(1)
    T = 4
    rel = np.stack([_body(rng, 33) for _ in range(T)])
    t_true = np.array([[0.1 * i, 0.05, 3.0 + 0.2 * i] for i in range(T)])
    uv = _project(rel + t_true[:, None])
    vis = rng.uniform(0.5, 1.0, (T, 33))
    kp = np.concatenate([uv, np.zeros((T, 33, 1)), vis[..., None]], -1)
    wl = np.concatenate([rel, vis[..., None]], -1)
    kp[2] = np.nan  # frame 2: no detection
    wl[2] = np.nan
    est = mediapipe_video.from_mediapipe_arrays(kp, wl, 30.0, 640, 480, intrinsics=K)
    estimates.validate(est)
    assert est.convention == "blazepose33"
    for i in (0, 1, 3):
        assert np.abs(est.joints_3d[i] - (rel[i] + t_true[i])).max() < 0.01  # < 1 cm
        assert np.allclose(est.confidence_2d[i], vis[i])
    assert np.isnan(est.joints_3d[2]).all() and np.isnan(est.keypoints_2d[2]).all()
    assert (est.confidence_2d[2] == 0).all()


def test_mediapipe_depth_is_smoothed_over_time():
    """2.5 px of keypoint noise on a body walking away at 1 m/s (60 fps): a per-frame solve's depth
    jitters by centimetres; the importer's is at least twice as close to the truth, and sideways
    within 5 mm (rms)."""
    rng = np.random.default_rng(3)
    T, fps = 120, 60.0
    rel = np.repeat(_body(rng, 33)[None], T, 0)
    t_true = np.stack([0.2 * np.sin(np.arange(T) / 30), np.full(T, 0.05), 3.0 + np.arange(T) / fps], -1)
    uv = _project(rel + t_true[:, None]) + rng.normal(0, 2.5, (T, 33, 2))
    vis = np.full((T, 33), 0.9)
    kp = np.concatenate([uv, np.zeros((T, 33, 1)), vis[..., None]], -1)
    est = mediapipe_video.from_mediapipe_arrays(kp, rel, fps, 640, 480, intrinsics=K)
    t_est = est.joints_3d.mean(1) - rel.mean(1)
    from diffphy_core import placement

    per_frame = placement.solve_translations(rel, uv, vis, K)
    raw_rms = np.sqrt(np.mean((per_frame[:, 2] - t_true[:, 2]) ** 2))
    rms = np.sqrt(np.mean((t_est[:, 2] - t_true[:, 2]) ** 2))
    assert raw_rms > 0.01 and rms < 0.5 * raw_rms
    assert np.sqrt(np.mean((t_est[:, :2] - t_true[:, :2]) ** 2)) < 0.005


def test_mediapipe_npz_missing_key(tmp_path):
    p = tmp_path / "mp.npz"
    np.savez(p, keypoints_2d_px=np.zeros((3, 33, 4)), video_fps=30.0, width=640, height=480)
    with pytest.raises(InputError, match="world_landmarks_3d_m"):
        mediapipe_video.load_mediapipe_npz(p)
    q = tmp_path / "wrong.npz"
    np.savez(q, keypoints_2d_px=np.zeros((3, 17, 4)), world_landmarks_3d_m=np.zeros((3, 17, 4)), video_fps=30.0,
             width=640, height=480)
    with pytest.raises(InputError, match=r"\(T, 33, 4\)"):
        mediapipe_video.load_mediapipe_npz(q)


@pytest.mark.shared
def test_mediapipe_reference_output_lands_on_the_lab_floor():
    p = SHARED / "keypoints" / "pose2sim_singleperson_cam01_mediapipe_pose.npz"
    if not p.exists():
        pytest.skip(f"shared data absent: {p}")
    # cam01 of the Qualisys calibration (data README: divide by 64; world_from_camera from R, C)
    R = np.array([[0.5536380477336265, 0.8046719867383512, 0.2144479094331626],
                  [-0.4345300743838753, 0.05946489349975602, 0.8986921279821063],
                  [0.7104002579937896, -0.5907342212870501, 0.3825762057979294]])
    C = np.array([1460.2323709212087, -1909.1590482454608, 1896.5058524092062]) / 1000
    k = np.array([107599.671875, 107588.828125, 34110.316406, 60680.792969]) / 64
    est = mediapipe_video.load_mediapipe_npz(p, intrinsics=k)
    estimates.validate(est)
    err = np.linalg.norm(camera.project(est.joints_3d, k) - est.keypoints_2d, axis=-1)
    assert np.nanmedian(err) < 20.0
    world = est.joints_3d @ (np.diag([1, -1, -1]) @ R) + C  # camera -> world with the calibration
    names = est.keypoint_names
    hip = np.nanmedian(world[:, [names.index("left_hip"), names.index("right_hip")]].mean(1), 0)
    heel = np.nanmedian(world[:, names.index("left_heel")], 0)
    # a standing man on a ~0.12 m platform: hips 0.7-1.2 m, heels near the floor, monocular depth allowing
    assert 0.7 < hip[2] < 1.2 and -0.1 < heel[2] < 0.3


# ------------------------------------------------------------------ openpose / coco17
def _rest_front_view(names_map, depth):
    """Our default rest body seen from the front at `depth` m: camera-frame points per landmark."""
    lm = skeleton.rest_landmarks_default()  # world: x fwd, y left, z up; camera looks along -x
    cam = np.stack([-lm[:, 1], -(lm[:, 2] - 0.925), depth + 0 * lm[:, 0]], -1)
    return {n: cam[skeleton.LANDMARKS.index(lmk)] for n, lmk in names_map.items()}


def test_openpose_folder_lifts_depth_from_torso(tmp_path):
    names = {"LShoulder": "l_shoulder", "RShoulder": "r_shoulder", "LHip": "l_hip", "RHip": "r_hip",
             "LKnee": "l_knee", "RKnee": "r_knee", "MidHip": "pelvis", "LHeel": "l_heel"}
    depths = [3.0, 4.0, 5.0]
    for t, z in enumerate(depths):
        pts = _rest_front_view(names, z)
        flat = np.zeros((25, 3))
        for n, p in pts.items():
            flat[skeleton.BODY25.index(n)] = [*_project(p), 0.9]
        other = flat.copy()
        other[flat[:, 2] > 0, 0] += 300  # a second person further right
        people = [{"pose_keypoints_2d": other.reshape(-1).tolist()}, {"pose_keypoints_2d": flat.reshape(-1).tolist()}]
        if t == 0:
            people[0]["pose_keypoints_2d"] = (other * [1, 1, 0.5]).reshape(-1).tolist()  # less confident at start
        (tmp_path / f"clip_{t:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": people}))
    est = openpose.load_openpose(tmp_path, fps=30, width=640, height=480, intrinsics=K)
    estimates.validate(est)
    assert est.convention == "body25"
    i = skeleton.BODY25.index
    for t, z in enumerate(depths):
        assert est.joints_3d[t, i("LShoulder"), 2] == pytest.approx(z, rel=1e-9)
        # the tracked person, not the one 300 px to the right
        assert np.allclose(est.joints_3d[t, i("LHip")], _rest_front_view({"LHip": "l_hip"}, z)["LHip"], atol=1e-9)
    assert est.confidence_2d[0, i("Nose")] == 0 and np.isnan(est.keypoints_2d[0, i("Nose")]).all()


def test_openpose_errors(tmp_path):
    with pytest.raises(InputError, match="no .json"):
        openpose.load_openpose(tmp_path, 30, 640, 480)
    (tmp_path / "a_keypoints.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        openpose.load_openpose(tmp_path, 30, 640, 480)
    (tmp_path / "a_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": [1, 2, 3]}]}))
    (tmp_path / "b_keypoints.json").write_text(json.dumps({"people": []}))
    with pytest.raises(InputError, match="25 keypoints"):
        openpose.load_openpose(tmp_path, 30, 640, 480)


def _coco_frame(z):
    names = {"left_shoulder": "l_shoulder", "right_shoulder": "r_shoulder", "left_hip": "l_hip",
             "right_hip": "r_hip", "left_ankle": "l_ankle", "right_ankle": "r_ankle"}
    kp = np.zeros((17, 3))
    for n, p in _rest_front_view(names, z).items():
        kp[skeleton.COCO17.index(n)] = [*_project(p), 0.8]
    return kp


def test_coco17_list_and_results(tmp_path):
    a = tmp_path / "list.json"
    a.write_text(json.dumps([_coco_frame(3.0).tolist(), None, _coco_frame(5.0).reshape(-1).tolist()]))
    est = openpose.load_coco17(a, 25, 640, 480, intrinsics=K)
    estimates.validate(est)
    ls = skeleton.COCO17.index("left_shoulder")
    assert est.joints_3d[0, ls, 2] == pytest.approx(3.0) and est.joints_3d[2, ls, 2] == pytest.approx(5.0)
    assert est.joints_3d[1, ls, 2] == pytest.approx(4.0)  # interpolated through the empty frame
    assert (est.confidence_2d[1] == 0).all()
    b = tmp_path / "results.json"
    res = [{"image_id": 10, "category_id": 1, "keypoints": _coco_frame(3.0).reshape(-1).tolist(), "score": 0.9},
           {"image_id": 12, "category_id": 1, "keypoints": _coco_frame(4.0).reshape(-1).tolist(), "score": 0.8}]
    b.write_text(json.dumps(res))
    est = openpose.load_coco17(b, 25, 640, 480, intrinsics=K)
    assert est.n_frames == 3 and (est.confidence_2d[1] == 0).all()  # image 11 missing -> undetected
    c = tmp_path / "bad.json"
    c.write_text(json.dumps([{"image_id": 1}]))
    with pytest.raises(InputError, match="keypoints"):
        openpose.load_coco17(c, 25, 640, 480)
    with pytest.raises(InputError, match="--fps"):
        openpose.load_coco17(a, None, 640, 480)


def test_coco17_with_joints3d_file_in_mm(tmp_path):
    a = tmp_path / "list.json"
    a.write_text(json.dumps([_coco_frame(3.0).tolist(), _coco_frame(3.0).tolist()]))
    rng = np.random.default_rng(2)
    j3 = (np.stack([_body(rng, 17), _body(rng, 17)]) + [0, 0, 3.0]) * 1000.0
    np.save(tmp_path / "j3.npy", j3)
    est = openpose.load_coco17(a, 25, 640, 480, joints3d=tmp_path / "j3.npy")
    assert np.allclose(est.joints_3d, j3 / 1000.0)
    np.save(tmp_path / "short.npy", j3[:1])
    with pytest.raises(InputError, match="match the 2D"):
        openpose.load_coco17(a, 25, 640, 480, joints3d=tmp_path / "short.npy")


# ------------------------------------------------------------------ h36m17
def test_h36m_mm_camera_frame_and_projection(tmp_path):
    rng = np.random.default_rng(3)
    j = np.stack([_body(rng, 17) + [0.2, 0.1, 4.0] for _ in range(5)])
    np.save(tmp_path / "pose.npy", j * 1000.0)
    est = h36m.load_h36m(tmp_path / "pose.npy", 50, 640, 480, intrinsics=K)
    estimates.validate(est)
    assert np.allclose(est.joints_3d, j)
    assert np.allclose(est.keypoints_2d, _project(j))
    np.savez(tmp_path / "vp3d.npz", positions_3d=j)
    assert np.allclose(h36m.load_h36m(tmp_path / "vp3d.npz", 50, 640, 480).joints_3d, j)


def test_h36m_root_relative_needs_2d(tmp_path):
    rng = np.random.default_rng(4)
    rel = np.stack([_body(rng, 17) for _ in range(3)])
    rel -= rel[:, :1]  # pelvis at the origin, as VideoPose3D outputs it
    t_true = np.array([0.3, 0.2, 3.5])
    np.save(tmp_path / "rel.npy", rel)
    with pytest.raises(InputError, match="root-relative"):
        h36m.load_h36m(tmp_path / "rel.npy", 50, 640, 480)
    np.save(tmp_path / "kp2d.npy", _project(rel + t_true))
    est = h36m.load_h36m(tmp_path / "rel.npy", 50, 640, 480, intrinsics=K, keypoints2d=tmp_path / "kp2d.npy")
    assert np.abs(est.joints_3d - (rel + t_true)).max() < 1e-6


def test_h36m_bad_shapes_and_units(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((4, 16, 3)))
    with pytest.raises(InputError, match=r"\(T, 17, 3\)"):
        h36m.load_h36m(tmp_path / "a.npy", 50, 640, 480)
    rng = np.random.default_rng(5)
    np.save(tmp_path / "km.npy", np.stack([_body(rng, 17) + [0, 0, 4]] * 3) * 1e5)
    with pytest.raises(InputError, match="--unit"):
        h36m.load_h36m(tmp_path / "km.npy", 50, 640, 480)
    np.savez(tmp_path / "k.npz", foo=np.zeros(3))
    with pytest.raises(InputError, match="positions_3d"):
        h36m.load_h36m(tmp_path / "k.npz", 50, 640, 480)


# ------------------------------------------------------------------ smpl joints
def test_smpl_joints_npz_with_translation(tmp_path):
    rng = np.random.default_rng(6)
    T = 4
    j = np.stack([_body(rng, 24) for _ in range(T)])
    cam_t = np.array([[0.1, 0.2, 3.0 + i * 0.1] for i in range(T)])
    np.savez(tmp_path / "wham.npz", joints=j, cam_t=cam_t)
    est = smpl_joints.load_smpl_joints(tmp_path / "wham.npz", 30, 640, 480, intrinsics=K)
    estimates.validate(est)
    assert est.convention == "smpl24"
    assert np.allclose(est.joints_3d, j + cam_t[:, None])
    assert np.allclose(est.keypoints_2d, _project(j + cam_t[:, None]))
    # 45 joints (SMPL layer + extras): the first 24 are used
    np.savez(tmp_path / "x.npz", joints_cam=np.concatenate([j + cam_t[:, None], np.zeros((T, 21, 3))], 1))
    assert np.allclose(smpl_joints.load_smpl_joints(tmp_path / "x.npz", 30, 640, 480).joints_3d, j + cam_t[:, None])


def test_smpl_pickle_needs_the_flag(tmp_path):
    rng = np.random.default_rng(7)
    j = np.stack([_body(rng, 24) + [0, 0, 3.0] for _ in range(3)])
    p = tmp_path / "out.pkl"
    with open(p, "wb") as f:
        pickle.dump({0: {"joints_cam": j, "frame_ids": np.arange(3)}}, f)
    with pytest.raises(InputError, match="--allow-pickle"):
        smpl_joints.load_smpl_joints(p, 30, 640, 480)
    est = smpl_joints.load_smpl_joints(p, 30, 640, 480, allow_pickle=True)
    assert np.allclose(est.joints_3d, j)


def test_smpl_missing_joints(tmp_path):
    np.savez(tmp_path / "a.npz", betas=np.zeros(10))
    with pytest.raises(InputError, match="no 3D joints"):
        smpl_joints.load_smpl_joints(tmp_path / "a.npz", 30, 640, 480)
    np.savez(tmp_path / "b.npz", joints=np.zeros((3, 24, 3)) + [0, 0, -3.0] + np.random.default_rng(0).uniform(-0.5, 0.5, (3, 24, 3)))
    with pytest.raises(InputError, match="in front of the camera"):
        smpl_joints.load_smpl_joints(tmp_path / "b.npz", 30, 640, 480)


# ------------------------------------------------------------------ CLI
def test_cli_import_roundtrip(tmp_path, capsys):
    from diffphy_core import cli
    rng = np.random.default_rng(8)
    j = np.stack([_body(rng, 17) + [0, 0, 4.0] for _ in range(6)])
    np.save(tmp_path / "pose.npy", j)
    out = tmp_path / "est.npz"
    rc = cli.main(["import", "h36m17", str(tmp_path / "pose.npy"), "--out", str(out), "--fps", "50",
                   "--width", "640", "--height", "480", "--intrinsics", "1000", "1100", "320", "240"])
    assert rc == 0 and "6 frames" in capsys.readouterr().out
    est = estimates.load(out)
    assert np.allclose(est.joints_3d, j) and np.allclose(est.intrinsics, K)
    rc = cli.main(["import", "h36m17", str(tmp_path / "pose.npy"), "--out", str(out)])
    assert rc == 2 and "--fps" in capsys.readouterr().err
