"""The kinematic track's velocities (pipeline.smoothed_qvel): the first window's start velocity.
Checked against the analytic velocity of a hand-made motion, clean and with estimator-like noise."""
import numpy as np

from diffphy_core import pipeline, quat, retarget

FPS = 30.0
T = 60


def _motion(rng, noise_rad=0.0, noise_m=0.0):
    """A walk-like track: root accelerating forward and swaying, turning at 0.8 rad/s, a hip and a
    knee swinging at 1 Hz. Returns (qpos (T, 71), its exact qvel (T, 54))."""
    t = np.arange(T) / FPS
    q = np.zeros((T, 71))
    q[:, 0], q[:, 1], q[:, 2] = 1.2 * t + 0.3 * t ** 2, 0.1 * np.sin(2 * t), 0.9
    q[:, 3:7] = quat.exp(np.stack([0 * t, 0 * t, 0.8 * t], 1))
    rv = np.zeros((T, 16, 3))
    rv[:, 10, 1] = 0.6 * np.sin(2 * np.pi * t)
    rv[:, 11, 1] = 0.4 * np.sin(2 * np.pi * t + 1.0)
    q[:, 7:] = quat.exp(rv).reshape(T, -1)
    v = np.zeros((T, 54))
    v[:, 0], v[:, 1], v[:, 5] = 1.2 + 0.6 * t, 0.2 * np.cos(2 * t), 0.8
    v[:, 6 + 30 + 1] = 0.6 * 2 * np.pi * np.cos(2 * np.pi * t)
    v[:, 6 + 33 + 1] = 0.4 * 2 * np.pi * np.cos(2 * np.pi * t + 1.0)
    if noise_rad or noise_m:
        q[:, :3] += rng.normal(0, noise_m, (T, 3))
        r = quat.mul(q[:, 3:].reshape(T, 17, 4), quat.exp(rng.normal(0, noise_rad, (T, 17, 3))))
        q[:, 3:] = r.reshape(T, -1)
    return q, v


def test_a_clean_track_gives_its_analytic_velocity():
    q, v = _motion(np.random.default_rng(0))
    got = pipeline.smoothed_qvel(q, FPS)
    # the forward translation (quadratic) and the constant turn are exact; the root's sway (fit
    # over 0.4 s) and the 1 Hz swings (over 0.2 s) are bent by the quadratic by per cent of
    # their peaks: 0.2 m/s, 3.8 and 2.5 rad/s
    np.testing.assert_allclose(got[:, [0, 2, 3, 4, 5]], v[:, [0, 2, 3, 4, 5]], atol=1e-9)
    assert np.abs(got[:, 1] - v[:, 1]).max() < 0.3 * 0.2
    assert np.abs(got[:, 6:] - v[:, 6:]).max() < 0.15 * 3.8
    assert np.abs(got[5:-5, 6:] - v[5:-5, 6:]).max() < 0.06 * 3.8


def test_estimator_noise_reaches_the_first_frames_velocity_weaker_than_differences():
    rng = np.random.default_rng(1)
    err_new, err_fd = [], []
    for _ in range(30):
        q, v = _motion(rng, noise_rad=0.03, noise_m=0.012)  # 12 mm, 1.7 degrees per frame
        err_new.append(np.abs(pipeline.smoothed_qvel(q, FPS)[0] - v[0]))
        err_fd.append(np.abs(retarget.finite_difference_qvel(q, 1.0 / FPS)[0] - v[0]))
    err_new, err_fd = np.mean(err_new, 0), np.mean(err_fd, 0)
    # a one-sided difference passes the per-frame noise as sqrt(2) x 30 x noise; the edge of a
    # quadratic fitted to 13 frames (the root) as 0.28 x 30 x noise, to 7 (the joints) 0.68 x
    for part in (slice(0, 3), slice(3, 6)):
        assert err_new[part].mean() < err_fd[part].mean() / 3
    assert err_new[6:].mean() < err_fd[6:].mean() / 1.5
    assert err_new[:3].mean() < 0.12  # m/s, against 0.4 m/s from differences


def test_short_tracks_fall_back_to_differences():
    q, _ = _motion(np.random.default_rng(2))
    np.testing.assert_allclose(pipeline.smoothed_qvel(q[:3], FPS), retarget.finite_difference_qvel(q[:3], 1 / FPS))
