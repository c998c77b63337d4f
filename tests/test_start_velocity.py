"""The kinematic track's velocities that start the simulation (pipeline.smoothed_qvel): the root's
linear velocity is a least-squares line's slope over ROOT_VELOCITY_SPAN_S, checked on hand-made
root tracks against numpy's polyfit and known slopes."""
import numpy as np

from diffphy_core import pipeline, skeleton


def _track(root_m: np.ndarray) -> np.ndarray:
    """(T, 71) poses: this root path (T, 3), identity rotations everywhere."""
    q = np.zeros((len(root_m), 7 + 4 * skeleton.N_JOINTS))
    q[:, :3] = root_m
    q[:, 3::4] = 1.0  # w of the root and of every joint quaternion
    return q


def test_a_constant_velocity_root_gives_that_velocity_at_every_frame_ends_included():
    fps, T = 60.0, 40
    v = np.array([0.7, -0.3, 0.05])
    qvel = pipeline.smoothed_qvel(_track(np.arange(T)[:, None] / fps * v + [0.1, 0.2, 0.9]), fps)
    np.testing.assert_allclose(qvel[:, :3], np.broadcast_to(v, (T, 3)), atol=1e-12)
    np.testing.assert_allclose(qvel[:, 3:], 0.0, atol=1e-12)


def test_a_jump_in_the_first_frames_does_not_set_the_start_velocity():
    # Pose2Sim cam02's shape: 8 cm in the first two frames at 60 fps, then 1 cm a frame (0.6 m/s)
    fps, T = 60.0, 60
    x = np.concatenate([[0.0, -0.048], -0.082 - 0.01 * np.arange(T - 2)])
    root = np.stack([x, np.zeros(T), np.full(T, 0.9)], 1)
    qvel = pipeline.smoothed_qvel(_track(root), fps)
    span = int(round(pipeline.ROOT_VELOCITY_SPAN_S * fps)) | 1  # 13 frames
    want = np.polyfit(np.arange(span) / fps, x[:span], 1)[0]
    assert abs(qvel[0, 0] - want) < 1e-9
    assert -1.0 < qvel[0, 0] < -0.6  # the one-frame difference says -2.9 m/s
    # inside the clip the line is centred on the frame: the steady 0.6 m/s
    np.testing.assert_allclose(qvel[span:T - span, 0], -0.6, atol=1e-9)


def test_short_clips_fall_back_to_frame_differences():
    fps = 30.0
    for T in (2, 3, 4):
        root = np.stack([np.arange(T) * 0.02, np.zeros(T), np.full(T, 0.9)], 1)
        qvel = pipeline.smoothed_qvel(_track(root), fps)
        np.testing.assert_allclose(qvel[:, 0], 0.6, atol=1e-9)
