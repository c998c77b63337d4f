"""placement: the body's camera-frame translation from its 2D keypoints, checked against hand-made
geometry (a rigid body at a known place, pinhole projections computed here)."""
import dataclasses

import numpy as np
import pytest

from diffphy_core import placement
from diffphy_core.errors import InputError
from diffphy_core.estimates import KinematicEstimates

K = np.array([1000.0, 1100.0, 320.0, 240.0])
FPS = 30.0


def _project(p, k=K):
    return np.stack([k[0] * p[..., 0] / p[..., 2] + k[2], k[1] * p[..., 1] / p[..., 2] + k[3]], -1)


def _body(rng, n=17):
    """n points of a 1.7 m tall, 0.4 m wide, 0.3 m deep body, centred (x right, y down, z away)."""
    return rng.uniform([-0.2, -0.9, -0.15], [0.2, 0.8, 0.15], size=(n, 3))


def _walk(T=90, seed=0):
    """(T, 17, 3) a body walking diagonally away from the camera, 4.5 m off, swaying its arms."""
    rng = np.random.default_rng(seed)
    X = _body(rng)
    t = np.arange(T) / FPS
    path = np.stack([0.3 * t - 0.4, 0.02 * np.sin(2 * np.pi * t), 4.5 + 0.6 * t], -1)
    pose = X[None] + 0.05 * np.sin(2 * np.pi * t)[:, None, None] * rng.normal(size=(1, 17, 3))
    return pose + path[:, None]


def _estimates(joints_3d, uv, conf=None):
    T = joints_3d.shape[0]
    conf = np.full((T, 17), 0.9) if conf is None else conf
    return KinematicEstimates(fps=FPS, image_size=(640, 480), intrinsics=K, convention="coco17",
                              keypoints_2d=uv, confidence_2d=conf, joints_3d=joints_3d)


def _off_in_depth(truth, frac):
    """truth moved along the ray to its centre by frac (T,) of the centre's distance (an estimator's depth error)."""
    c = truth.mean(1, keepdims=True)
    return truth + frac[:, None, None] * c


def test_solve_translation_recovers_known_translation():
    rng = np.random.default_rng(0)
    X = _body(rng, 33)
    t_true = np.array([0.4, -0.3, 3.7])
    t = placement.solve_translation(X, _project(X + t_true), np.ones(33), K)
    assert np.linalg.norm(t - t_true) < 1e-9
    # noisy pixels (1 px) still give the translation to well under 1 cm
    uv = _project(X + t_true) + rng.normal(0, 1.0, (33, 2))
    assert np.linalg.norm(placement.solve_translation(X, uv, np.ones(33), K) - t_true) < 0.01
    assert np.isnan(placement.solve_translation(X[:1], uv[:1], np.ones(1), K)).all()


def test_a_depth_error_that_drifts_is_removed():
    truth = _walk()
    T = truth.shape[0]
    t = np.arange(T) / FPS
    frac = 0.03 + 0.01 * np.sin(0.5 * t)  # 13.5 cm too far, wandering by 4.5 cm over the clip
    est = _estimates(_off_in_depth(truth, frac), _project(truth))
    out = placement.place_by_keypoints(est)
    err = np.linalg.norm(out.joints_3d - truth, axis=-1)
    assert np.linalg.norm(est.joints_3d - truth, axis=-1).mean() > 0.1
    assert err.max() < 0.002  # m
    np.testing.assert_array_equal(out.keypoints_2d, est.keypoints_2d)


def test_keypoint_jitter_is_smoothed_out_of_the_depth():
    """2.5 px of keypoint noise: a per-frame solve's depth jitters by centimetres; the placed depth
    is at least twice as close to the truth, and the sideways position within 5 mm of it (rms)."""
    truth = _walk(seed=1)
    T = truth.shape[0]
    rng = np.random.default_rng(2)
    uv = _project(truth) + rng.normal(0, 2.5, (T, 17, 2))
    est = _estimates(_off_in_depth(truth, np.full(T, -0.025)), uv)
    out = placement.place_by_keypoints(est)
    c_true, c_out = truth.mean(1), out.joints_3d.mean(1)
    per_frame = placement.solve_translations(est.joints_3d - est.joints_3d.mean(1, keepdims=True), uv, est.confidence_2d, K)
    raw_rms = np.sqrt(np.mean((per_frame[:, 2] - c_true[:, 2]) ** 2))
    rms = np.sqrt(np.mean((c_out[:, 2] - c_true[:, 2]) ** 2))
    assert raw_rms > 0.01 and rms < 0.5 * raw_rms
    assert np.sqrt(np.mean((c_out[:, :2] - c_true[:, :2]) ** 2)) < 0.005


def test_joints_that_already_fit_their_keypoints_stay_where_they_are():
    truth = _walk(seed=3)
    est = _estimates(truth, _project(truth))
    assert placement.place_by_keypoints(est) is est  # not even moved by rounding


def test_frames_without_enough_keypoints_take_their_neighbours_correction():
    truth = _walk(seed=4)
    T = truth.shape[0]
    est3d = _off_in_depth(truth, np.full(T, 0.03))
    conf = np.full((T, 17), 0.9)
    conf[40:44, 3:] = 0.0  # 3 keypoints left: too few to solve
    j = est3d.copy()
    j[60] = np.nan  # no 3D at all: stays NaN
    out = placement.place_by_keypoints(_estimates(j, _project(truth), conf)).joints_3d
    assert np.isnan(out[60]).all()
    keep = np.ones(T, bool)
    keep[60] = False
    assert np.linalg.norm(out[keep] - truth[keep], axis=-1).max() < 0.003


def test_placement_names_its_choices():
    truth = _walk(T=12)
    est = _estimates(_off_in_depth(truth, np.full(12, 0.05)), _project(truth))
    assert placement.placed(est, "estimator") is est
    # the correction grows as the body walks away; an order-2 fit of it is within 0.1 mm
    assert np.abs(placement.placed(est, "keypoints").joints_3d - truth).max() < 1e-4
    with pytest.raises(InputError, match="placement"):
        placement.placed(est, "gps")


def test_the_user_is_told_how_far_the_keypoints_moved_the_body():
    truth = _walk(seed=5)
    T = truth.shape[0]
    far = _estimates(_off_in_depth(truth, np.full(T, 0.03)), _project(truth))
    moved = placement.correction_summary(far)
    # the centre is 4.5-5.4 m away, so 3 % of it is 13.5-16.2 cm; the keypoints put the body nearer
    depth_cm = float(moved.split(" cm nearer")[0].split()[-1])
    true_cm = 100 * np.median(0.03 * truth.mean(1)[:, 2])  # the error moved the centre by 3 % of it
    assert abs(depth_cm - true_cm) < 0.2 and "--placement estimator" in moved
    assert placement.correction_summary(_estimates(truth, _project(truth))) is None


def test_a_clip_with_every_frame_marked_bad_is_left_where_it_is():
    """The studio reopens a project whose user marked every frame bad (found by the crash test):
    nothing can be solved, so nothing moves, and nothing raises."""
    truth = _walk(T=12, seed=5)
    est3d = _off_in_depth(truth, np.full(12, 0.03))
    est = dataclasses.replace(_estimates(est3d, _project(truth)), bad_frames=np.ones(12, bool))
    out = placement.place_by_keypoints(est).joints_3d
    assert np.allclose(out, est3d)


def test_the_retargeted_body_is_moved_to_where_its_own_landmarks_fit_the_keypoints():
    """The demo body walking, its 2D its own landmarks' projection; the kinematic root placed 12 %
    too near (as an estimator whose 3D is 12 % small places it). pipeline.placed_body puts the root
    back within 2 mm; a track that already fits is returned as it is."""
    from diffphy_core import body as body_mod
    from diffphy_core import pipeline, skeleton, synth

    spec = synth.motion.load_motion()
    shape = synth.motion.demo_body(spec)
    q_world = synth.motion.motion_qpos(spec, shape, 2.0)
    Twc, Kd, _ = synth.motion.demo_camera(spec)
    from diffphy_core import ground

    q_cam = ground.qpos_to_camera(q_world, Twc)
    _, _, lm = body_mod.forward_kinematics(shape, *skeleton.split_qpos(q_cam))
    uv = _project(lm, Kd)
    w = np.full(uv.shape[:2], 0.9)
    assert pipeline.placed_body(shape, q_cam, uv, w, Kd, spec.fps) is q_cam
    near = q_cam.copy()
    near[:, :3] = q_cam[:, :3] - 0.12 * lm.mean(1)  # every landmark's centre 12 % nearer along its ray
    out = pipeline.placed_body(shape, near, uv, w, Kd, spec.fps)
    assert np.linalg.norm(near[:, :3] - q_cam[:, :3], axis=-1).min() > 0.3
    assert np.linalg.norm(out[:, :3] - q_cam[:, :3], axis=-1).max() < 0.002
    np.testing.assert_array_equal(out[:, 3:], q_cam[:, 3:])
