"""The scene's vertical from the video's straight lines (image_vertical.py), against cameras whose
up direction is known: hand-drawn scenes and the calibrated Pose2Sim cameras."""
import numpy as np
import pytest
from conftest import SHARED_DATA

from diffphy_core import image_vertical, pipeline, triangulate
from diffphy_core.bench import pose2sim

W, H = 960, 720
INTRINSICS = np.array([800.0, 800.0, W / 2, H / 2])


def _camera(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """camera_from_world rotation (3, 3) of a camera at the origin looking along world +y, world z
    up, pitched down by pitch_deg and rolled by roll_deg (OpenCV camera axes)."""
    base = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # world x -> cam x, z -> -y, y -> z
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    pitch = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    roll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return roll @ pitch @ base


def _draw(R: np.ndarray, segments_w: list[tuple[np.ndarray, np.ndarray]], rng) -> np.ndarray:
    """A grey image of world segments seen from the camera R at 1.5 m height, with sensor noise."""
    import cv2

    img = np.full((H, W), 120, np.float64)
    fx, fy, cx, cy = INTRINSICS
    cam_pos = np.array([0.0, 0.0, 1.5])
    for a, b in segments_w:
        pa, pb = R @ (a - cam_pos), R @ (b - cam_pos)
        if pa[2] < 0.2 or pb[2] < 0.2:
            continue
        ua = (fx * pa[0] / pa[2] + cx, fy * pa[1] / pa[2] + cy)
        ub = (fx * pb[0] / pb[2] + cx, fy * pb[1] / pb[2] + cy)
        tone = float(rng.choice([30.0, 220.0]))
        cv2.line(img, (int(round(ua[0] * 16)), int(round(ua[1] * 16))), (int(round(ub[0] * 16)), int(round(ub[1] * 16))),
                 tone, 3, cv2.LINE_AA, shift=4)
    img += rng.normal(0.0, 4.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _room(rng, verticals: bool) -> list:
    """Posts and door frames (vertical) and floor and table edges (horizontal) in front of the camera."""
    segs = []
    if verticals:
        for _ in range(25):
            x, y = rng.uniform(-5, 5), rng.uniform(3, 10)
            segs.append((np.array([x, y, rng.uniform(0, 0.5)]), np.array([x, y, rng.uniform(1.8, 3.0)])))
    for _ in range(25):  # horizontal edges in two directions, and a few at random headings
        x, y, z = rng.uniform(-4, 4), rng.uniform(3, 9), rng.uniform(0, 1.0)
        d = rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)])
        u = np.array([np.cos(d), np.sin(d), 0.0])
        segs.append((np.array([x, y, z]), np.array([x, y, z]) + rng.uniform(0.8, 2.0) * u))
    return segs


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.mark.parametrize("pitch, roll", [(20.0, 7.0), (35.0, -4.0), (5.0, 12.0)])
def test_vertical_of_a_drawn_room_matches_the_camera_that_drew_it(pitch, roll):
    rng = np.random.default_rng(int(pitch))
    R = _camera(pitch, roll)
    frames = [_draw(R, _room(rng, verticals=True), rng) for _ in range(2)]
    true_up = R @ np.array([0.0, 0.0, 1.0])
    # the hint, like the feet's ground, several degrees off
    hint = true_up + 0.12 * np.array([1.0, 0.0, 0.5])
    found = image_vertical.vertical_from_frames(frames, INTRINSICS, hint)
    assert found is not None
    assert _angle_deg(found.up_cam, true_up) < 0.3
    assert found.n_segments >= image_vertical.MIN_SEGMENTS and found.n_frames == 2


def test_a_room_without_vertical_lines_gives_no_vertical():
    rng = np.random.default_rng(5)
    R = _camera(20.0, 7.0)
    frames = [_draw(R, _room(rng, verticals=False), rng) for _ in range(2)]
    assert image_vertical.vertical_from_frames(frames, INTRINSICS, R @ np.array([0.0, 0.0, 1.0])) is None


def test_endpoint_distance_is_zero_for_a_segment_towards_the_vanishing_point():
    # a vanishing point at (500, 2000) px: the segment on the line to it has zero distance, one
    # turned by 1 degree about its midpoint a distance of half its length x sin(1 deg)
    fx, fy, cx, cy = INTRINSICS
    vp = np.array([500.0, 2000.0])
    d = np.array([(vp[0] - cx) / fx, (vp[1] - cy) / fy, 1.0])
    m = np.array([300.0, 200.0])
    u = (vp - m) / np.linalg.norm(vp - m)
    t = np.radians(1.0)
    u_turned = np.array([np.cos(t) * u[0] - np.sin(t) * u[1], np.sin(t) * u[0] + np.cos(t) * u[1]])
    segs = np.array([np.r_[m - 50 * u, m + 50 * u], np.r_[m - 50 * u_turned, m + 50 * u_turned]])
    dist = image_vertical.endpoint_distance_px(segs, d, INTRINSICS)
    assert dist[0] < 1e-6
    assert dist[1] == pytest.approx(50 * np.sin(t), rel=1e-3)


def _pose2sim_or_skip():
    if not (SHARED_DATA / pose2sim.CALIB).exists() or not (SHARED_DATA / pose2sim.VIDEO.format(cam="cam01")).exists():
        pytest.skip(f"needs the Pose2Sim videos and calibration under {SHARED_DATA} (absent here)")
    return triangulate.load_qca(SHARED_DATA / pose2sim.CALIB)


def test_the_lab_videos_give_the_calibrated_vertical_on_all_four_cameras():
    cams = _pose2sim_or_skip()
    for name, cam in cams.items():
        found = image_vertical.vertical_from_video(SHARED_DATA / pose2sim.VIDEO.format(cam=name), cam.intrinsics,
                                                   np.array([0.0, -1.0, 0.0]), max_tilt_deg=30.0)
        assert found is not None, name
        assert _angle_deg(found.up_cam, cam.R[:, 2]) < 1.0, name  # R's third column: world up in the camera


def test_prepare_with_the_video_puts_the_ground_along_its_vertical():
    cams = _pose2sim_or_skip()
    cam = cams["cam04"]  # the view whose feet alone leave the ground the most off
    est = pose2sim.view_estimates(SHARED_DATA, {"cam04": cam})["cam04"]
    video = SHARED_DATA / pose2sim.VIDEO.format(cam="cam04")
    setup = pipeline.prepare(est, video=video)
    assert setup.ground_from == "video" and "vertical lines (" in pipeline.ground_line(setup)
    assert _angle_deg(setup.scene.world_from_camera[2, :3], cam.R[:, 2]) < 1.0
    assert pipeline.prepare(est).ground_from == "feet"
