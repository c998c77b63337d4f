"""Fuzz the loaders: mutated estimates .npz, JSON, BVH, array files and videos must either load as
valid data or raise InputError, never another exception."""
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diffphy_core import estimates, video
from diffphy_core.errors import InputError
from diffphy_core.importers import bvh, h36m, mediapipe_video, openpose, smpl_joints

FUZZ = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _valid_estimates_dict(T=5, K=17):
    rng = np.random.default_rng(0)
    j = rng.uniform(-0.3, 0.3, (T, K, 3)) + [0, 0, 3.0]
    est = estimates.KinematicEstimates(
        fps=30.0, image_size=(640, 480), intrinsics=np.array([640.0, 640, 320, 240]), convention="coco17",
        keypoints_2d=rng.uniform(0, 400, (T, K, 2)), confidence_2d=rng.uniform(0, 1, (T, K)), joints_3d=j)
    return est.to_npz_dict()


def _check_estimates(path):
    try:
        est = estimates.load(path)
    except InputError:
        return
    estimates.validate(est)


MUTATIONS = ["drop", "shape", "nan", "inf", "mm", "zero_conf", "dtype", "str", "scalar"]


def _mutate(d, mut, key):
    if mut == "drop":
        d.pop(key)
    elif mut == "shape":
        d[key] = np.zeros((3, 2))
    elif mut in ("nan", "inf") and np.asarray(d[key]).dtype.kind == "f":
        d[key] = np.full(np.shape(d[key]), np.nan if mut == "nan" else np.inf)
    elif mut == "mm":
        if "joints_3d" in d and np.asarray(d["joints_3d"]).dtype.kind == "f":
            d["joints_3d"] = d["joints_3d"] * 1000.0
    elif mut == "zero_conf":
        d["confidence_2d"] = np.zeros((5, 17))
    elif mut == "dtype":
        d[key] = np.asarray(d[key]).astype(np.complex128) if np.asarray(d[key]).dtype.kind in "fi" else np.int8(3)
    elif mut == "str":
        d[key] = np.str_("hello")
    elif mut == "scalar":
        d[key] = np.float64(1.0)
    return d


@FUZZ
@given(key=st.sampled_from(sorted(_valid_estimates_dict())), cut=st.floats(0.0, 1.0),
       muts=st.lists(st.sampled_from(MUTATIONS), min_size=1, max_size=2))
def test_fuzz_estimates_npz(tmp_path, key, cut, muts):
    # every single mutation of the drawn key, then the drawn combination, each also truncated
    for ms in [[m] for m in MUTATIONS] + [muts]:
        d = _valid_estimates_dict()
        for m in ms:
            if m != "drop" or key in d:
                # once the drawn key is dropped, a second mutation hits a field still there
                d = _mutate(d, m, key if key in d else ("fps" if "fps" in d else sorted(d)[0]))
        p = tmp_path / "est.npz"
        np.savez(p, **d)
        _check_estimates(p)
        raw = p.read_bytes()
        q = tmp_path / "cut.npz"
        q.write_bytes(raw[: int(len(raw) * cut)])
        _check_estimates(q)


@FUZZ
@given(data=st.binary(max_size=400))
def test_fuzz_random_bytes_everywhere(tmp_path, data):
    for name, fn in (("a.npz", estimates.load),
                     ("a.mp4", video.probe),
                     ("a.bvh", bvh.load_bvh),
                     ("a.json", lambda p: openpose.load_coco17(p, 30, 640, 480)),
                     ("a.npy", lambda p: h36m.load_h36m(p, 30, 640, 480)),
                     ("b.npz", lambda p: smpl_joints.load_smpl_joints(p, 30, 640, 480)),
                     ("c.npz", mediapipe_video.load_mediapipe_npz)):
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(InputError):
            fn(p)


JSONISH = st.recursive(st.none() | st.booleans() | st.integers(-5, 5) | st.floats(allow_nan=True) | st.text(max_size=4),
                       lambda c: st.lists(c, max_size=6) | st.dictionaries(
                           st.sampled_from(["people", "pose_keypoints_2d", "image_id", "keypoints", "score", "annotations"]),
                           c, max_size=4), max_leaves=30)


@FUZZ
@given(doc=JSONISH)
def test_fuzz_json_structure(tmp_path, doc):
    p = tmp_path / "k.json"
    p.write_text(json.dumps(doc))
    for fn in (lambda: openpose.load_coco17(p, 30, 640, 480), lambda: openpose.load_openpose(p, 30, 640, 480)):
        try:
            est = fn()
        except InputError:
            continue
        estimates.validate(est)


@FUZZ
@given(n=st.integers(0, 400), extra=st.sampled_from(["", "JOINT Foo { OFFSET 1 2 3 }", "nan", "}", "CHANNELS 2 a b"]))
def test_fuzz_bvh_truncated(n, extra):
    from test_importers_bvh import TINY

    text = TINY[:n] + extra
    try:
        m = bvh.parse_bvh(text)
    except InputError:
        return
    with pytest.raises(InputError):  # the tiny skeleton is unknown: mapping error, never a crash
        bvh.bvh_landmarks_world(m, unit="cm")


@FUZZ
@given(shape=st.lists(st.integers(0, 30), min_size=0, max_size=4), scale=st.sampled_from([1.0, 1000.0, 1e9, np.nan]),
       dtype=st.sampled_from(["f8", "i4", "U3", "?"]))
def test_fuzz_array_importers(tmp_path, shape, scale, dtype):
    a = np.random.default_rng(0).uniform(-1, 1, shape) + (3.0 if shape and shape[-1] == 3 else 0.0)
    a = (a * scale).astype(dtype) if dtype != "U3" else a.astype(dtype)
    np.save(tmp_path / "a.npy", a)
    np.savez(tmp_path / "b.npz", joints=a, cam_t=a)
    np.savez(tmp_path / "c.npz", keypoints_2d_px=a, world_landmarks_3d_m=a, video_fps=30.0, width=640, height=480)
    for fn in (lambda: h36m.load_h36m(tmp_path / "a.npy", 30, 640, 480),
               lambda: smpl_joints.load_smpl_joints(tmp_path / "b.npz", 30, 640, 480),
               lambda: mediapipe_video.load_mediapipe_npz(tmp_path / "c.npz")):
        try:
            est = fn()
        except InputError:
            continue
        estimates.validate(est)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 0.95))
def test_fuzz_truncated_mp4(tmp_path, cut):
    p = tmp_path / "ok.mp4"
    if not p.exists():
        video.write_video(p, [np.full((32, 32, 3), i * 20, np.uint8) for i in range(6)], 10)
    raw = p.read_bytes()
    q = tmp_path / "t.mp4"
    q.write_bytes(raw[: int(len(raw) * cut)])
    try:
        info = video.probe(q)
    except InputError:
        return
    for f in video.iter_frames(q):
        assert f.shape == (info.height, info.width, 3)


def test_openpose_keypoints_that_are_not_a_list_are_named(tmp_path):
    # the fuzzer's find: 'pose_keypoints_2d': null crashed with a TypeError
    p = tmp_path / "k.json"
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": None}]}))
    with pytest.raises(InputError, match="pose_keypoints_2d.*NoneType, not a list") as e:
        openpose.load_openpose(p, 30, 640, 480)
    assert e.value.field == "pose_keypoints_2d"
