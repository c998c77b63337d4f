"""Plausibility checks before any compute: each on a clean synthetic clip corrupted one way, each
message naming the file, the frames and the fix; the CLI prints them before the long run."""
from pathlib import Path

import numpy as np
import pytest
from conftest import demo_motion  # pytest puts tests/ on sys.path

from diffphy_core import camera, cli, estimates, pipeline, plausibility, skeleton, synth
from diffphy_core.errors import InputError
from diffphy_core.scene import Box, Scene

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def clip():
    """3 s of the demo motion seen by the demo camera, perfect estimates (COCO-17 and ours)."""
    return demo_motion(3.0)


def _est(clip, convention="diffphy22", noisy=False, seed=0):
    shape, qpos, Twc, K, size, fps = clip
    est = synth.motion.clean_estimates(shape, qpos, Twc, K, size, fps, convention)
    if noisy:
        est = synth.error_model.corrupt(est, np.random.default_rng(seed), synth.error_model.ErrorParams(), Twc)
    return est


def _saved(tmp_path, est, name="est.npz"):
    p = tmp_path / name
    estimates.save(est, p)
    return p, estimates.load(p)


@pytest.mark.parametrize("convention", ["diffphy22", "coco17", "blazepose33"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clean_and_realistically_noisy_clips_pass(clip, convention, seed):
    est = _est(clip, convention, noisy=True, seed=seed)
    assert plausibility.check_estimates(est) == []
    assert plausibility.screened(est) is est


def test_frame_ranges():
    m = np.zeros(12, bool)
    m[[2, 3, 4, 7, 11]] = True
    assert plausibility.frame_ranges(m) == ((2, 4), (7, 7), (11, 11))
    assert plausibility.format_ranges(((5, 5),)) == "frame 5"
    assert plausibility.format_ranges(((2, 4), (7, 7))) == "frames 2-4, 7"


# ---------------------------------------------------------------- (a) 2D inside the image
def test_2d_times_1000_stops_naming_file_frames_and_fix(clip, tmp_path):
    est = _est(clip, noisy=True)
    est.keypoints_2d = est.keypoints_2d * 1000.0
    p, est = _saved(tmp_path, est)
    with pytest.raises(InputError) as e:
        plausibility.check_estimates(est)
    msg = str(e.value)
    assert e.value.field == "keypoints_2d" and str(p) in msg
    assert "frames 0-" in msg and "100% of the frames" in msg
    assert "outside the 1280x720 image" in msg and "x1000" in msg
    with pytest.raises(InputError, match="x1000"):  # and pipeline.prepare refuses it before any IK
        pipeline.prepare(est)


def test_2d_normalised_stops(clip, tmp_path):
    est = _est(clip)
    w, h = est.image_size
    est.keypoints_2d = est.keypoints_2d / [w, h]
    _, est = _saved(tmp_path, est)
    with pytest.raises(InputError, match="normalised") as e:
        plausibility.check_estimates(est)
    assert "multiply x by the image width (1280)" in str(e.value) and "frames 0-" in str(e.value)


def test_2d_of_a_larger_image_asks_for_width_and_height(clip, tmp_path):
    est = _est(clip)
    est.keypoints_2d = est.keypoints_2d * 3.0  # keypoints of a 3840x2160 video ...
    _, est = _saved(tmp_path, est)  # ... stored with image_size 1280x720
    with pytest.raises(InputError, match="--width W --height H") as e:
        plausibility.check_estimates(est)
    assert "fit a" in str(e.value)


def test_2d_out_of_view_in_a_few_frames_warns(clip):
    est = _est(clip)
    T = est.n_frames
    # the subject walks out at the right edge over the last 20 frames (the 3D follow: no jump)
    shift = np.clip(np.arange(T) - (T - 30), 0, None)[:, None, None] * 45.0
    est.keypoints_2d = est.keypoints_2d + shift * [1.0, 0.0]
    ws = plausibility.check_estimates(est)
    off = [w for w in ws if w.check == "offscreen_2d"]
    assert len(off) == 1 and off[0].frames[0][1] == T - 1 and T - 25 < off[0].frames[0][0] < T - 5
    assert "out of view" in off[0].problem and "Bad frames" in off[0].fix


# ---------------------------------------------------------------- (b) 3D size
def test_3d_in_hundredths_stops(clip, tmp_path):
    est = _est(clip, noisy=True)
    est.joints_3d = est.joints_3d * 0.01  # validate's spread check sees nothing wrong with small bodies
    p, est = _saved(tmp_path, est)
    with pytest.raises(InputError) as e:
        plausibility.check_estimates(est)
    msg = str(e.value)
    assert e.value.field == "joints_3d" and str(p) in msg and "frames 0-" in msg
    assert "m tall from its 3D bone lengths" in msg and "outside 0.8-2.5 m" in msg and "metres" in msg


def test_3d_in_feet_stops_naming_the_unit(clip, tmp_path):
    est = _est(clip)
    est.joints_3d = est.joints_3d / 0.3048
    _, est = _saved(tmp_path, est)
    with pytest.raises(InputError, match="they look like feet: multiply by 0.3048"):
        plausibility.check_estimates(est)


def test_3d_height_matches_the_body_the_pipeline_builds(clip):
    from diffphy_core import body

    est = _est(clip, noisy=True)
    est.subject_height_m = None  # else the body takes the stored height
    _, h = plausibility.body_heights_m(est)
    assert h == pytest.approx(body.body_from_estimates(est).height_m, rel=1e-9)
    assert h == pytest.approx(clip[0].height_m, rel=0.05)


# ---------------------------------------------------------------- (c) jumps
def _other_person(est, frames, offset_m=(1.5, 0.0, 0.0), scale=1.0):
    """Frames where the tracker followed someone else: the body moved (and resized) in 3D, re-projected."""
    j = est.joints_3d.copy()
    c = np.nanmean(j[frames], 1, keepdims=True)
    j[frames] = (j[frames] - c) * scale + c + np.asarray(offset_m)
    est.joints_3d = j
    est.keypoints_2d = camera.project(j, est.intrinsics)
    return est


def test_another_person_for_a_while_is_marked_bad_and_named(clip, tmp_path):
    est = _other_person(_est(clip, noisy=True), slice(30, 50))
    p, est = _saved(tmp_path, est)
    ws = plausibility.check_estimates(est)
    jumps = [w for w in ws if w.check == "jump"]
    assert len(jumps) == 1 and jumps[0].frames == ((30, 49),)
    line = str(jumps[0])
    assert str(p) in line and "frames 30-49" in line and "another person or a tracking loss" in line
    assert "marked bad" in line and "Fix:" in line
    out = plausibility.screened(est)
    assert out.bad_frames[30:50].all() and not out.bad_frames[:30].any() and not out.bad_frames[50:].any()
    # pipeline.prepare leaves them out of the losses
    setup = pipeline.prepare(out.slice(0, 60), calibrate=False)
    assert setup.bad_frames[30:50].all() and (setup.confidence[30:50] == 0).all()


def test_one_glitch_frame_and_back(clip):
    est = _est(clip, noisy=True)
    est.joints_3d[40] += [0.0, 0.0, 2.5]  # one frame's depth off by 2.5 m, 2D unchanged
    jumps = [w for w in plausibility.check_estimates(est) if w.check == "jump"]
    assert len(jumps) == 1 and jumps[0].frames == ((40, 40),) and "frame 40" in jumps[0].problem
    assert "3D pelvis" in jumps[0].problem


def test_sudden_change_of_body_size(clip):
    # someone of 60 % the size at the same place (2D and 3D about their centre)
    est = _other_person(_est(clip), slice(60, 75), offset_m=(0, 0, 0), scale=0.6)
    jumps = [w for w in plausibility.check_estimates(est) if w.check == "jump"]
    assert len(jumps) == 1 and jumps[0].frames == ((60, 74),)
    assert "torso length changes x0.5" in jumps[0].problem or "torso length changes x0.6" in jumps[0].problem


def test_the_jump_limits_scale_with_missing_frames(clip):
    """A body that walks on while the detector loses it for a second is no jump."""
    est = _est(clip, noisy=True)
    est.keypoints_2d[20:50] = np.nan
    est.joints_3d[20:50] = np.nan
    est.confidence_2d[20:50] = 0.0
    assert [w for w in plausibility.check_estimates(est) if w.check == "jump"] == []


def test_tracking_all_over_the_place_stops(clip):
    est = _est(clip)
    rng = np.random.default_rng(3)
    T = est.n_frames
    est.joints_3d = est.joints_3d + (rng.uniform(-4, 4, (T, 1, 3)) * [1, 0, 1])  # 3D root wanders, 2D fine
    with pytest.raises(InputError, match="most of the clip") as e:
        plausibility.check_estimates(est, "clip.npz")
    assert "clip.npz" in str(e.value) and "frames" in str(e.value) and "single-person tracking" in str(e.value)


# ---------------------------------------------------------------- (d) ground
def test_ground_far_from_the_feet_warns_with_the_fix(clip, tmp_path):
    shape, qpos, Twc, K, size, fps = clip
    p, est = _saved(tmp_path, _est(clip).slice(0, 45))
    good = pipeline.prepare(est, scene=Scene(world_from_camera=Twc), calibrate=False)
    assert plausibility.check_ground(good, est) == []
    low = Twc.copy()
    low[2, 3] += 0.25  # the world's z = 0 plane 25 cm under the true floor
    setup = pipeline.prepare(est, scene=Scene(world_from_camera=low), calibrate=False)
    (w,) = plausibility.check_ground(setup, est)
    assert w.check == "ground" and w.path == str(p) and w.frames == ((0, 44),)
    assert "25 cm above" in w.problem and "frames 0-44" in w.problem and "set the ground in the studio" in w.fix
    high = Twc.copy()
    high[2, 3] -= 0.2
    (w,) = plausibility.check_ground(pipeline.prepare(est, scene=Scene(world_from_camera=high), calibrate=False), est)
    assert "below" in w.problem
    # the studio's list: every check on the clip and its Setup
    assert [x.check for x in plausibility.setup_warnings(est, setup)] == ["ground"]


def test_ground_ignores_feet_over_a_box(clip):
    shape, qpos, Twc, K, size, fps = clip
    est = _est(clip).slice(0, 45)
    low = Twc.copy()
    low[2, 3] += 0.25
    setup = pipeline.prepare(est, scene=Scene(world_from_camera=low), calibrate=False)
    feet = setup.kin_landmarks_world[:, [skeleton.LANDMARKS.index("l_toe")]].reshape(-1, 3)
    c = feet.mean(0)
    span = np.ptp(feet[:, :2], 0) / 2 + 0.5
    setup.scene.boxes.append(Box(center_m=(c[0], c[1], 0.125), half_size_m=(span[0], span[1], 0.125), name="step"))
    assert plausibility.check_ground(setup, est) == []


# ---------------------------------------------------------------- the CLI
def test_reconstruct_refuses_implausible_estimates_in_one_line(clip, tmp_path, capsys):
    est = _est(clip)
    est.keypoints_2d = est.keypoints_2d * 1000.0
    p, _ = _saved(tmp_path, est)
    assert cli.main(["reconstruct", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "keypoints_2d" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_reconstruct_prints_warnings_before_the_long_run(clip, tmp_path, capsys, monkeypatch):
    est = _other_person(_est(clip, noisy=True), slice(30, 50))
    p, _ = _saved(tmp_path, est)
    seen = {}

    def stop(est_, **kw):
        seen["bad"] = kw["setup"].bad_frames
        raise KeyboardInterrupt  # the long run is not under test

    monkeypatch.setattr(pipeline, "reconstruct", stop)
    assert cli.main(["reconstruct", str(p), "--out", str(tmp_path / "o"), "--seconds", "2"]) == 130
    err = capsys.readouterr().err
    warn = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert any("frames 30-49" in ln and str(p) in ln for ln in warn), err
    assert seen["bad"][30:50].all()


@pytest.mark.shared
def test_shared_clips_pass():
    if not SHARED.is_dir():
        pytest.skip(f"shared data absent: {SHARED}")
    from diffphy_core.importers import bvh, mediapipe_video

    for f in sorted((SHARED / "keypoints").glob("*.npz")):
        assert plausibility.check_estimates(mediapipe_video.load_mediapipe_npz(f)) == [], f
    for f in ("cmu_02_01_walk.bvh", "cmu_131_03_start_hop_stop.bvh"):
        assert plausibility.check_estimates(bvh.load_bvh_estimates(SHARED / "mocap" / f)) == [], f
