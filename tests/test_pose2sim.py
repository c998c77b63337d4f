"""Calibration parsing, DLT triangulation and the pose2sim benchmark's reference and ground metrics."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diffphy_core import triangulate as tri
from diffphy_core.bench import accuracy, pose2sim
from diffphy_core.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / pose2sim.CALIB).exists(),
                                reason=f"shared data not found at {DATA} (Pose2Sim calibration + keypoints)")


def _look_at(center, target):
    """World->camera (R, t) of an OpenCV camera at center looking at target, world z up."""
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def _cameras():
    cams = []
    for i, c in enumerate([(3.0, 0.0, 1.5), (0.0, 3.0, 1.2), (-3.0, 0.5, 1.8), (0.5, -3.0, 1.0)]):
        R, t = _look_at(np.array(c), (0.0, 0.0, 1.0))
        K = np.array([[800.0, 0.0, 320.0], [0.0, 810.0, 240.0], [0.0, 0.0, 1.0]])
        cams.append(tri.CalibratedCamera(f"c{i}", K, R, t, (640, 480), np.zeros(5)))
    return cams


def _pinhole(cam, X):
    """Projection written out by hand: u = fx x/z + cx, v = fy y/z + cy of the camera-frame point."""
    p = X @ cam.R.T + cam.t
    return np.stack([cam.K[0, 0] * p[..., 0] / p[..., 2] + cam.K[0, 2],
                     cam.K[1, 1] * p[..., 1] / p[..., 2] + cam.K[1, 2]], -1)


def test_triangulation_recovers_points_seen_by_synthetic_cameras():
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.8], size=(2, 5, 3))  # (T, K, 3)
    cams = _cameras()
    uv = np.stack([_pinhole(c, X) for c in cams])  # (V, T, K, 2)
    conf = np.ones(uv.shape[:3])
    conf[0, 0, 0] = 0.0  # one view missing for one point: 3 views still give it exactly
    uv[1, 0, 1] = np.nan  # a NaN detection is skipped as well
    conf[2:, 1, 2] = 0.1  # only 2 views above min_conf: still triangulated
    conf[1:, 1, 3] = 0.0  # a single view: no point
    pts, n, err = tri.triangulate(uv, conf, cams)
    assert n[0, 0] == 3 and n[0, 1] == 3 and n[1, 2] == 2 and n[1, 3] == 1
    ok = n >= 2
    np.testing.assert_allclose(pts[ok], X[ok], atol=1e-9)
    assert np.isnan(pts[1, 3]).all()
    assert np.nanmax(err) < 1e-6
    assert np.isnan(err[0, 0, 0])  # unused views have no reprojection error


def test_confidence_weighting_and_outlier_rejection():
    X = np.array([[[0.1, 0.2, 1.0]]])
    cams = _cameras()
    uv = np.stack([_pinhole(c, X) for c in cams])
    uv[0, 0, 0] += [60.0, -45.0]  # view 0 is 75 px off (a detector that jumped to someone else)
    conf = np.ones(uv.shape[:3])
    plain, _, _ = tri.triangulate(uv, conf, cams, reject_px=None)
    low = conf.copy()
    low[0] = 0.35  # same views, but the bad one is doubted
    weighted, _, _ = tri.triangulate(uv, low, cams, reject_px=None)
    e_plain = np.linalg.norm(plain - X)
    e_weighted = np.linalg.norm(weighted - X)
    assert e_weighted < 0.6 * e_plain
    rejected, n, err = tri.triangulate(uv, conf, cams, reject_px=40.0)
    assert n[0, 0] == 3
    np.testing.assert_allclose(rejected, X, atol=1e-9)
    assert np.isnan(err[0, 0, 0])


QCA = """<?xml version='1.0' encoding='ASCII'?>
<calibration><cameras>
  <camera serial="top">
    <fov_video bottom="479" left="0" right="639" top="0"/>
    <transform r11="1" r12="0" r13="0" r21="0" r22="1" r23="0" r31="0" r32="0" r33="1" x="0" y="0" z="2000"/>
    <intrinsic centerPointU="20480" centerPointV="15360" focalLengthU="64000" focalLengthV="64000"
      radialDistortion1="-0.05" radialDistortion2="0.1" radialDistortion3="0" tangentalDistortion1="0" tangentalDistortion2="0"/>
  </camera>
</cameras></calibration>
"""


def test_qca_convention_on_a_hand_made_camera(tmp_path):
    # R = I and the README's convention: a camera 2 m up looking straight down (its z = world -z);
    # K = sensor units / 64: f = 1000 px, centre (320, 240)
    p = tmp_path / "c.qca.txt"
    p.write_text(QCA)
    cam = tri.load_qca(p)["top"]
    assert cam.image_size == (640, 480)
    np.testing.assert_allclose(cam.intrinsics, [1000.0, 1000.0, 320.0, 240.0])
    np.testing.assert_allclose(cam.center_m, [0.0, 0.0, 2.0])
    # the world point (0.2, 0.1, 0) is 2 m in front; camera x = world x, camera y = -world y
    np.testing.assert_allclose(tri.to_camera(np.array([0.2, 0.1, 0.0]), cam), [0.2, -0.1, 2.0], atol=1e-12)
    np.testing.assert_allclose(tri.project(cam.projection, np.array([0.2, 0.1, 0.0])), [420.0, 190.0])
    # calibration's up (world z) seen from this camera points towards it: camera -z
    np.testing.assert_allclose(cam.R[:, 2], [0.0, 0.0, -1.0])
    p.write_text(QCA.replace('r11="1"', 'r11="2"'))
    with pytest.raises(InputError, match="not a rotation"):
        tri.load_qca(p)
    p.write_text("<calibration><cameras>")
    with pytest.raises(InputError, match="XML"):
        tri.load_qca(p)


def test_ground_angle_and_height_helpers():
    cam = _cameras()[0]
    true_up = cam.R[:, 2]  # world z in the camera frame
    wfc = np.eye(4)
    wfc[:3, :3] = cam.R.T  # a perfectly estimated world rotation
    wfc[:3, 3] = [0.0, 0.0, 1.5 - 0.12]  # ground estimated 12 cm above the calibration's z = 0
    assert accuracy.up_angle_deg(wfc, true_up) == pytest.approx(0.0, abs=1e-6)
    assert pose2sim.ground_height_m(wfc, cam) == pytest.approx(0.12)
    tilt = np.array([[1.0, 0, 0], [0, np.cos(0.05), -np.sin(0.05)], [0, np.sin(0.05), np.cos(0.05)]])
    wfc2 = wfc.copy()
    wfc2[:3, :3] = tilt @ cam.R.T  # world tilted by 0.05 rad after the camera
    assert accuracy.up_angle_deg(wfc2, true_up) == pytest.approx(np.degrees(0.05))


def test_reference_estimates_are_in_the_camera_frame():
    cam = _cameras()[1]
    rng = np.random.default_rng(2)
    pts_w = rng.uniform([-0.3, -0.3, 0.1], [0.3, 0.3, 1.7], size=(3, 33, 3))
    n = np.full((3, 33), 4)
    n[1, 5] = 1
    ref = pose2sim.reference_estimates(pts_w, n, cam, 60.0, (640, 480))
    np.testing.assert_allclose(ref.joints_3d[0], pts_w[0] @ cam.R.T + cam.t)
    np.testing.assert_allclose(ref.keypoints_2d[2], _pinhole(cam, pts_w[2]), atol=1e-9)
    assert np.isnan(ref.joints_3d[1, 5]).all() and ref.confidence_2d[1, 5] == 0
    lm3, _, c = ref.landmarks()
    assert c[0].sum() == 19  # BlazePose maps 19 of our 22 landmarks


@needs_data
def test_shared_pose2sim_views_triangulate_to_about_16_px():
    cams = tri.load_qca(DATA / pose2sim.CALIB)
    assert list(cams) == ["cam01", "cam02", "cam03", "cam04"]
    views = pose2sim.view_estimates(DATA, cams)
    uv = np.stack([v.keypoints_2d for v in views.values()])
    conf = np.stack([v.confidence_2d for v in views.values()])
    _, _, err_all = tri.triangulate(uv, conf, list(cams.values()), reject_px=None)
    assert 10.0 < np.nanmedian(err_all) < 22.0  # README: about 16 px without distortion correction
    pts, n, err = tri.triangulate(uv, conf, list(cams.values()))
    assert np.nanmedian(err) <= np.nanmedian(err_all)
    assert (n >= 2).mean() > 0.95
    # the subject stands on a platform about 0.1 m above the lab floor, head about 1.5 m above it
    feet = [pose2sim.skeleton.BLAZEPOSE33.index(k) for k in pose2sim.FOOT_KEYPOINTS]
    assert 0.0 < np.nanmedian(np.nanmin(pts[:, feet, 2], 1)) < 0.25
    assert 1.2 < np.nanmedian(pts[:, 0, 2]) < 1.9


def test_floor_tilt_of_foot_points_on_a_tilted_plane():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.5, 0.5, size=(200, 2))
    a = np.radians(4.0)
    z = 0.1 + np.tan(a) * xy[:, 0]  # a plane tilted 4 deg about y
    lifted = rng.uniform(0.05, 0.4, size=200) * (rng.uniform(size=200) < 0.5)  # swing feet above it
    pts = np.column_stack([xy, z + lifted])
    assert pose2sim.floor_tilt_deg(pts, lowest_fraction=0.3) == pytest.approx(4.0, abs=0.5)
    assert pose2sim.floor_tilt_deg(pts[:5]) is None
