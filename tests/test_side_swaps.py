"""Left/right label swaps: runs of swapped frames planted in a clean synthetic clip are found exactly
and undone; clean clips are left alone; the error model's swapped frames and MediaPipe's swaps on the
Pose2Sim clip (judged against the 4-camera reference) are found; the pipeline's track of a swapped
clip matches the clean clip's, and the 2D metric reads the keypoints as the pipeline did."""
import dataclasses

import numpy as np
import pytest
from conftest import demo_motion, shared_data_or_skip  # pytest puts tests/ on sys.path

from diffphy_core import metrics, pipeline, plausibility, side_swaps, skeleton, synth


@pytest.fixture(scope="module")
def clip():
    """3 s of the demo motion seen by the demo camera: perfect estimates in our convention and BlazePose's."""
    shape, qpos, Twc, K, size, fps = demo_motion(3.0)
    return {c: synth.motion.clean_estimates(shape, qpos, Twc, K, size, fps, c) for c in ("diffphy22", "blazepose33")}, Twc


def _closer_when_exchanged(est, truth) -> np.ndarray:
    """(T,) bool: frames whose 2D lies nearer the truth's with left and right exchanged (the truth of a swap)."""
    perm = skeleton.mirror_permutation(est.convention)
    u, ut = np.asarray(est.keypoints_2d), np.asarray(truth.keypoints_2d)
    with np.errstate(invalid="ignore"):
        d = np.nanmean(np.linalg.norm(u - ut, axis=-1), 1)
        ds = np.nanmean(np.linalg.norm(u[:, perm] - ut, axis=-1), 1)
    return ds < d


def test_mirror_permutation_pairs_the_sides():
    names = skeleton.BLAZEPOSE33
    perm = skeleton.mirror_permutation("blazepose33")
    assert names[perm[names.index("left_heel")]] == "right_heel"
    assert names[perm[names.index("mouth_right")]] == "mouth_left"
    assert perm[names.index("nose")] == names.index("nose")
    assert np.array_equal(perm[perm], np.arange(len(names)))


@pytest.mark.parametrize("convention", ["diffphy22", "blazepose33"])
def test_planted_runs_are_found_and_undone(clip, convention):
    est = clip[0][convention]
    planted = np.zeros(est.n_frames, bool)
    planted[20:36] = True  # a run of 16 frames, as MediaPipe does
    planted[60] = True  # and a single frame
    swapped = side_swaps.exchanged(est, planted)
    found = side_swaps.swapped_frames(swapped)
    assert plausibility.frame_ranges(found) == ((20, 35), (60, 60))
    back, mask = side_swaps.unswapped(swapped)
    assert np.array_equal(mask, planted)
    assert np.array_equal(back.keypoints_2d, est.keypoints_2d)
    assert np.array_equal(back.joints_3d, est.joints_3d)


def test_the_majority_labelling_is_kept(clip):
    """Swapped for 60 of 90 frames: the labelling of the other 30 is then the one exchanged."""
    est = clip[0]["diffphy22"]
    planted = np.zeros(est.n_frames, bool)
    planted[30:] = True
    found = side_swaps.swapped_frames(side_swaps.exchanged(est, planted))
    assert np.array_equal(found, ~planted)


def test_clean_clip_is_left_alone(clip):
    est = clip[0]["blazepose33"]
    back, mask = side_swaps.unswapped(est)
    assert back is est and not mask.any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_error_model_swaps_are_found(clip, seed):
    est_clean = clip[0]["blazepose33"]
    params = dataclasses.replace(synth.error_model.ErrorParams(), swap_fraction=0.05)
    noisy = synth.error_model.corrupt(est_clean, np.random.default_rng(seed), params, clip[1])
    truth = _closer_when_exchanged(noisy, est_clean)
    assert truth.sum() >= 3
    assert np.array_equal(side_swaps.swapped_frames(noisy), truth)


def test_prepared_track_of_a_swapped_clip_matches_the_clean_clip(clip):
    est = clip[0]["blazepose33"]
    planted = np.zeros(est.n_frames, bool)
    planted[25:45] = True
    a = pipeline.prepare(est)
    b = pipeline.prepare(side_swaps.exchanged(est, planted))
    assert np.array_equal(b.swapped_frames, planted) and not a.swapped_frames.any()
    assert np.abs(b.kin_landmarks_world - a.kin_landmarks_world).max() < 1e-6
    w = plausibility.check_side_swaps(b, est)
    assert [(x.check, x.frames) for x in w] == [("side_swap", ((25, 44),))] and "in 20 frames (frames 25-44)" in str(w[0])
    assert plausibility.check_side_swaps(a, est) == []


def test_report_reads_the_2d_as_the_pipeline_did(clip):
    """A result whose frames were exchanged back: its 2D error against the swapped input equals the
    error against the clean input (its own keypoints projected, a hand-made case)."""
    from diffphy_core import camera
    from diffphy_core.result import ReconstructionResult

    est = clip[0]["diffphy22"]
    setup = pipeline.prepare(est)
    planted = np.zeros(est.n_frames, bool)
    planted[10:20] = True
    T = est.n_frames
    res = ReconstructionResult(
        fps=est.fps, sim_dt_s=0.005, body=setup.body, scene=setup.scene, intrinsics=setup.intrinsics,
        image_size=setup.image_size, kin_qpos_frames=setup.kin_qpos_frames, qpos_frames=setup.kin_qpos_frames,
        qpos_steps=setup.kin_qpos_frames, qvel_steps=np.zeros((T, 54)), landmarks_world=setup.kin_landmarks_world,
        kin_landmarks_world=setup.kin_landmarks_world, joint_torques_nm=np.zeros((T, 48)),
        contact_force_n=np.zeros((T, 1, 3)), contact_cop_m=np.zeros((T, 1, 3)), contact_groups=("l_foot",),
        loss_history=np.zeros(1), bad_frames=np.zeros(T, bool),
        settings={"swapped_frames": np.flatnonzero(planted).tolist()})
    swapped_input = side_swaps.exchanged(est, planted)
    err = metrics.report(res, estimates=swapped_input)["physics"]["mpjpe_2d"]
    lm_cam = camera.transform_points(np.asarray(setup.scene.camera_from_world), setup.kin_landmarks_world)
    _, lm2, c2 = est.landmarks()
    assert err == pytest.approx(metrics.mpjpe_2d(camera.project(lm_cam, est.intrinsics), lm2, c2), rel=1e-9)


def test_mediapipe_swaps_on_pose2sim_are_found():
    """cam02 exchanges the sides for about a third of the clip; cam01, 03 and 04 never do. Truth: the
    4-camera triangulation projected into each camera."""
    from diffphy_core import triangulate
    from diffphy_core.bench import pose2sim

    data = shared_data_or_skip()
    cams = triangulate.load_qca(data / pose2sim.CALIB)
    views = pose2sim.view_estimates(data, cams)
    names = list(cams)
    uv = np.stack([views[n].keypoints_2d for n in names])
    conf = np.stack([views[n].confidence_2d for n in names])
    pts_w, n_views, _ = triangulate.triangulate(uv, conf, [cams[n] for n in names])
    for name in names:
        est = views[name]
        ref = pose2sim.reference_estimates(pts_w, n_views, cams[name], est.fps, est.image_size)
        truth = _closer_when_exchanged(est, ref)
        found = side_swaps.swapped_frames(est)
        assert (found == truth).mean() >= 0.95, (name, plausibility.frame_ranges(found), plausibility.frame_ranges(truth))
        assert found.sum() == 0 if name != "cam02" else found.sum() >= 25
