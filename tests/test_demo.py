"""`diffphy demo` / synth.demo.make_demo / ensure_builtin_demo and the capsule renderer: files load with
their readers (estimates.load, np.load, cv2), same seed -> same contents, rendered pixels land where
the camera projects the body."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from diffphy_core import body, camera, cli, estimates, render, skeleton, synth

SECONDS = 1.0


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    assert cli.main(["demo", "--out", str(d), "--seed", "3", "--seconds", str(SECONDS)]) == 0
    return d


def test_demo_writes_loadable_estimates_and_ground_truth(demo_dir):
    info = json.loads((demo_dir / "demo.json").read_text())
    T = int(round(SECONDS * info["fps"]))
    assert info["seed"] == 3 and info["n_frames"] == T
    est = estimates.load(demo_dir / "estimates.npz")
    assert est.convention == "blazepose33" and est.n_frames == T
    assert est.subject_height_m == pytest.approx(info["body"]["height_m"])
    assert est.subject_mass_kg == pytest.approx(info["body"]["mass_kg"])
    gt = estimates.load(demo_dir / "ground_truth.npz")
    assert gt.convention == "diffphy22" and gt.n_frames == T
    with np.load(demo_dir / "ground_truth.npz") as z:
        Twc, qpos = z["world_from_camera"], z["qpos_world"]
    assert Twc.shape == (4, 4) and qpos.shape == (T, 71)
    np.testing.assert_allclose(Twc, np.array(info["camera"]["world_from_camera"]))
    # the GT camera-frame 3D is the GT world pose seen through world_from_camera
    shape = body.make_body(info["body"]["height_m"], info["body"]["mass_kg"])
    _, _, lm_w = body.forward_kinematics(shape, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:].reshape(T, 16, 4))
    np.testing.assert_allclose(camera.transform_points(Twc, gt.joints_3d), lm_w, atol=1e-9)
    # estimates are noisy but close: centimetres in 3D after removing the depth/drift offset, pixels in 2D
    lm3, lm2, c = est.landmarks()
    ok = c > 0
    assert ok.mean() > 0.8
    err2 = np.linalg.norm(lm2 - gt.keypoints_2d, axis=-1)[ok]
    assert 1.0 < np.median(err2) < 15.0
    rel = (lm3 - lm3[:, :1]) - (gt.joints_3d - gt.joints_3d[:, :1])
    assert 0.005 < np.median(np.linalg.norm(rel, axis=-1)[ok]) < 0.1


def test_same_seed_gives_identical_arrays(demo_dir, tmp_path):
    synth.demo.make_demo(tmp_path / "a", seed=3, seconds=SECONDS)
    synth.demo.make_demo(tmp_path / "b", seed=4, seconds=SECONDS, video=False)
    for name in ("estimates.npz", "ground_truth.npz"):
        with np.load(demo_dir / name) as x, np.load(tmp_path / "a" / name) as y:
            assert sorted(x.files) == sorted(y.files)
            for k in x.files:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}:{k}")
    assert (demo_dir / "video.mp4").read_bytes() == (tmp_path / "a" / "video.mp4").read_bytes()
    with np.load(demo_dir / "estimates.npz") as x, np.load(tmp_path / "b" / "estimates.npz") as y:
        assert not np.array_equal(np.nan_to_num(x["joints_3d"]), np.nan_to_num(y["joints_3d"]))
    with np.load(demo_dir / "ground_truth.npz") as x, np.load(tmp_path / "b" / "ground_truth.npz") as y:
        np.testing.assert_array_equal(x["qpos_world"], y["qpos_world"])  # the seed drives errors only


def _read_all(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        frames.append(fr)
    cap.release()
    return frames


def test_video_has_the_frames_and_shows_the_body_where_the_camera_sees_it(demo_dir):
    info = json.loads((demo_dir / "demo.json").read_text())
    w, h = info["camera"]["image_size_px"]
    frames = _read_all(demo_dir / "video.mp4")
    assert len(frames) == info["n_frames"] and frames[0].shape == (h, w, 3)
    gt = estimates.load(demo_dir / "ground_truth.npz")
    K = np.array(info["camera"]["intrinsics_fx_fy_cx_cy_px"])
    Tcw = camera.invert_transform(np.array(info["camera"]["world_from_camera"]))
    bg = cv2.cvtColor(render.background(Tcw, K, (w, h)), cv2.COLOR_RGB2BGR).astype(float)
    idx = skeleton.LANDMARKS.index
    for t in (0, len(frames) - 1):
        fr = frames[t].astype(float)
        diff = np.abs(fr - bg).sum(-1)
        # the body's torso pixels differ from the empty scene; a patch far beside the body does not
        for name in ("spine", "thorax", "l_knee", "r_knee"):
            u, v = np.round(gt.keypoints_2d[t, idx(name)]).astype(int)
            assert diff[v - 2:v + 3, u - 2:u + 3].mean() > 60, (t, name)
        u0 = int(gt.keypoints_2d[t, :, 0].max()) + 150
        v0 = int(gt.keypoints_2d[t, :, 1].mean())
        assert diff[v0 - 5:v0 + 5, u0 - 5:u0 + 5].mean() < 25
        # the skin-coloured left limbs are blue-ish, right limbs orange-ish (BGR)
        lu, lv = np.round(0.5 * (gt.keypoints_2d[t, idx("l_knee")] + gt.keypoints_2d[t, idx("l_hip")])).astype(int)
        ru, rv = np.round(0.5 * (gt.keypoints_2d[t, idx("r_knee")] + gt.keypoints_2d[t, idx("r_hip")])).astype(int)
        assert fr[lv, lu, 0] > fr[lv, lu, 2] and fr[rv, ru, 2] > fr[rv, ru, 0]


def test_rendering_is_deterministic_and_fast():
    import time

    spec = synth.motion.load_motion()
    shape = synth.motion.demo_body(spec)
    q = synth.motion.motion_qpos(spec, shape, 0.3)
    Twc, K, size = synth.motion.demo_camera(spec)
    t0 = time.perf_counter()
    a = list(render.render_frames(shape, q, Twc, K, size))
    dt = (time.perf_counter() - t0) / len(q)
    b = list(render.render_frames(shape, q, Twc, K, size))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert a[0].dtype == np.uint8 and a[0].shape == (size[1], size[0], 3)
    assert dt < 0.25  # 90 frames in well under half a minute even on a busy CI core


def test_builtin_demo_is_made_once_and_reused(tmp_path, monkeypatch):
    calls = []
    real = synth.demo.make_demo

    def short(out, seed=0, **kw):
        calls.append(seed)
        return real(out, seed=seed, seconds=0.2)

    monkeypatch.setattr(synth.demo, "make_demo", short)
    monkeypatch.setenv("DIFFPHY_CACHE", str(tmp_path / "cache"))
    d = synth.demo.ensure_builtin_demo()
    assert d == tmp_path / "cache" / "demo"
    assert (d / "video.mp4").is_file() and estimates.load(d / "estimates.npz").n_frames == 6
    mtime = (d / "estimates.npz").stat().st_mtime_ns
    assert synth.demo.ensure_builtin_demo() == d and len(calls) == 1
    assert (d / "estimates.npz").stat().st_mtime_ns == mtime
    # a half-written demo (file missing) is rebuilt
    (d / "ground_truth.npz").unlink()
    assert synth.demo.ensure_builtin_demo() == d and len(calls) == 2 and (d / "ground_truth.npz").is_file()
    assert not [p for p in d.parent.iterdir() if p.name.startswith(".demo-")]


def test_demo_command_reports_bad_arguments(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main(["demo", "--out", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--seconds", "0.01", "--no-video"]) == 2
    assert "--seconds" in capsys.readouterr().err
    bad = tmp_path / "m.json"
    bad.write_text("{}")
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--motion", str(bad), "--no-video"]) == 2
    assert "missing key" in capsys.readouterr().err
