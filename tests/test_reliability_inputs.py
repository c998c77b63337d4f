"""Issue 7, bad input: every bad file the issue lists, through the `diffphy` CLI, the
`diffphy-studio` command line and the studio's upload path. Each must give exit code 2 (or an
InputError in the studio) with one line naming the file, what is wrong and the fix, no traceback,
and the studio must keep its previous clip.

The cases are a table (BAD_INPUTS); `distinct_bad_inputs()` counts them for the issue's closing note.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_importers_bvh import TINY as TINY_BVH  # pytest puts tests/ on sys.path
from test_studio_app import make_clip

from diffphy_core import cli
from diffphy_core.errors import InputError

N_FRAMES = 12


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    """A valid 12-frame clip (estimates.npz + video.mp4) and a 5-frame one beside it."""
    root = tmp_path_factory.mktemp("reliability")
    make_clip(root / "short", T=5)
    return make_clip(root / "clip", T=N_FRAMES)


def _valid(clip: Path) -> dict:
    with np.load(clip / "estimates.npz") as z:
        return {k: z[k] for k in z.files}


def _npz(path: Path, d: dict) -> Path:
    np.savez(path, **d)
    return path


# ---------------------------------------------------------------- bad files, one builder each
# Each builder writes the bad file into `d` and returns (kind, path, what the message must say).
# kind: "video" (with the clip's valid estimates) | "estimates" (no video) | "bvh" | "coco17" | "openpose".

def _empty_video(d, clip):
    (d / "empty.mp4").write_bytes(b"")
    return "video", d / "empty.mp4", "empty"


def _truncated_video(d, clip):
    raw = (clip / "video.mp4").read_bytes()
    (d / "truncated.mp4").write_bytes(raw[: len(raw) // 3])
    return "video", d / "truncated.mp4", "truncated"


def _text_named_mp4(d, clip):
    (d / "notes.mp4").write_text("this is a shopping list, not a video\n" * 40)
    return "video", d / "notes.mp4", "not a video"


def _npz_named_mp4(d, clip):
    (d / "estimates.mp4").write_bytes((clip / "estimates.npz").read_bytes())
    return "video", d / "estimates.mp4", "not a video"


def _frame_count_mismatch(d, clip):
    short = d / "short.mp4"
    short.write_bytes((clip.parent / "short" / "video.mp4").read_bytes())
    return "video", short, "has 12 frames but the video has 5"


def _missing_key(d, clip):
    v = _valid(clip)
    del v["joints_3d"]
    return "estimates", _npz(d / "missing.npz", v), "missing required key"


def _wrong_shape(d, clip):
    v = _valid(clip)
    v["keypoints_2d"] = v["keypoints_2d"][:, :10]
    return "estimates", _npz(d / "shape.npz", v), "expected shape"


def _all_nan(d, clip):
    v = _valid(clip)
    v["keypoints_2d"] = np.full_like(v["keypoints_2d"], np.nan)
    v["joints_3d"] = np.full_like(v["joints_3d"], np.nan)
    return "estimates", _npz(d / "nan.npz", v), "no keypoint is detected"


def _nan_3d_only(d, clip):
    v = _valid(clip)
    v["joints_3d"] = np.full_like(v["joints_3d"], np.nan)
    return "estimates", _npz(d / "nan3d.npz", v), "joints_3d"


def _infinite(d, clip):
    v = _valid(clip)
    v["joints_3d"][3, 5, 2] = np.inf
    return "estimates", _npz(d / "inf.npz", v), "infinite"


def _zero_confidence(d, clip):
    v = _valid(clip)
    v["confidence_2d"] = np.zeros_like(v["confidence_2d"])
    return "estimates", _npz(d / "zeroconf.npz", v), "no keypoint is detected"


def _millimetres(d, clip):
    v = _valid(clip)
    v["joints_3d"] = v["joints_3d"] * 1000.0
    return "estimates", _npz(d / "mm.npz", v), "millimetres"


def _height_in_cm(d, clip):
    v = _valid(clip)
    v["subject_height_m"] = np.float64(175.0)
    return "estimates", _npz(d / "height.npz", v), "metres"


def _pickled_estimates(d, clip):
    v = _valid(clip)
    v["convention"] = np.array([{"evil": 1}], dtype=object)
    return "estimates", _npz(d / "pickled.npz", v), "pickle"


def _json_named_npz(d, clip):
    (d / "est.npz").write_text('{"fps": 30}')
    return "estimates", d / "est.npz", "not a .npz (zip) archive"


def _truncated_npz(d, clip):
    raw = (clip / "estimates.npz").read_bytes()
    (d / "cut.npz").write_bytes(raw[: len(raw) // 2])
    return "estimates", d / "cut.npz", "not a readable .npz"


def _bvh_unknown_joints(d, clip):
    (d / "tiny.bvh").write_text(TINY_BVH)
    return "bvh", d / "tiny.bvh", "--bvh-map"


def _bvh_truncated(d, clip):
    (d / "cut.bvh").write_text(TINY_BVH[: len(TINY_BVH) // 2])
    return "bvh", d / "cut.bvh", "cut.bvh"


def _json_not_json(d, clip):
    (d / "keypoints.json").write_text('{"annotations": [1, 2,')
    return "coco17", d / "keypoints.json", "JSON"


def _openpose_not_json(d, clip):
    f = d / "openpose"
    f.mkdir()
    (f / "000000_keypoints.json").write_text("<html>not json</html>")
    return "openpose", f, "JSON"


BAD_INPUTS = {
    "empty video": _empty_video,
    "truncated video": _truncated_video,
    "text file named .mp4": _text_named_mp4,
    "npz file named .mp4": _npz_named_mp4,
    "frame count differs from the video": _frame_count_mismatch,
    "estimates missing a key": _missing_key,
    "estimates with a wrong shape": _wrong_shape,
    "estimates all NaN": _all_nan,
    "estimates with NaN 3D joints only": _nan_3d_only,
    "estimates with an infinite value": _infinite,
    "estimates with zero confidence everywhere": _zero_confidence,
    "millimetres given as metres": _millimetres,
    "height in centimetres": _height_in_cm,
    "estimates holding a pickle": _pickled_estimates,
    "JSON text named .npz": _json_named_npz,
    "truncated estimates .npz": _truncated_npz,
    "BVH with unknown joints": _bvh_unknown_joints,
    "truncated BVH": _bvh_truncated,
    "COCO JSON that is not JSON": _json_not_json,
    "OpenPose JSON that is not JSON": _openpose_not_json,
}


def distinct_bad_inputs() -> int:
    return len(BAD_INPUTS)


def _cli_argv(kind: str, path: Path, clip: Path, out: Path) -> list[str]:
    if kind == "video":
        return ["reconstruct", str(clip / "estimates.npz"), "--video", str(path), "--out", str(out)]
    if kind == "estimates":
        return ["reconstruct", str(path), "--out", str(out)]
    if kind == "bvh":
        return ["import", "bvh", str(path), "--unit", "cm", "--out", str(out / "e.npz")]
    return ["import", kind, str(path), "--fps", "30", "--width", "320", "--height", "240", "--out", str(out / "e.npz")]


def _one_clear_line(err: str, path: Path, needle: str) -> None:
    """One line naming the file (for a frame-count mismatch: the estimates or the video)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    names = (path.name, "estimates.npz") if "frames but the video" in needle else (path.name,)
    assert "Traceback" not in err and any(n in err for n in names), err
    assert needle.lower() in err.lower(), err
    assert "Fix:" in err, err  # what to do about it


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_cli_rejects_with_one_clear_line(case, clip, tmp_path, capsys):
    kind, path, needle = BAD_INPUTS[case](tmp_path, clip)
    out = tmp_path / "out"
    assert cli.main(_cli_argv(kind, path, clip, out)) == 2
    _one_clear_line(capsys.readouterr().err, path, needle)
    assert not (out / "result.npz").exists() and not (out / "e.npz").exists()


@pytest.mark.parametrize("case", [c for c in BAD_INPUTS if BAD_INPUTS[c].__name__ in
                                  ("_truncated_video", "_frame_count_mismatch", "_millimetres")])
def test_studio_command_refuses_before_creating_a_project(case, clip, tmp_path, capsys):
    from app import main

    kind, path, needle = BAD_INPUTS[case](tmp_path, clip)
    video, est = (path, clip / "estimates.npz") if kind == "video" else (clip / "video.mp4", path)
    project = tmp_path / "project"
    assert main.main(["--video", str(video), "--estimates", str(est), "--project", str(project)]) == 2
    _one_clear_line(capsys.readouterr().err, path, needle)
    assert not project.exists()


def test_the_installed_command_prints_no_traceback(clip, tmp_path):
    """The real entry point in a fresh interpreter (no pytest around it): exit 2, one line."""
    kind, path, needle = _millimetres(tmp_path, clip)
    p = subprocess.run([sys.executable, "-m", "diffphy_core.cli", *_cli_argv(kind, path, clip, tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    _one_clear_line(p.stderr, path, needle)


@pytest.fixture(scope="module")
def upload_studio(clip, tmp_path_factory):
    import viser

    from app import studio
    from diffphy_core.session import Session

    session = Session.create(tmp_path_factory.mktemp("upload") / "proj", estimates_path=clip / "estimates.npz",
                             video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8465, verbose=False)
    st = studio.Studio(server, session, max_upload_bytes=5_000_000)
    st.tick()
    yield st
    server.stop()


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_studio_upload_refuses_and_keeps_the_state(case, clip, tmp_path, upload_studio):
    """The upload path: the studio stays up, the previous clip, edits and tracks stay."""
    from viser import UploadedFile

    st = upload_studio
    kind, path, needle = BAD_INPUTS[case](tmp_path, clip)
    if kind in ("bvh", "coco17", "openpose") or path.is_dir():
        kind = "estimates"  # the studio takes .npz estimates only: these must be refused by name
    if path.is_dir():
        path = next(path.iterdir())
    st.session.set_bad_frames(4, 4)
    before = (st.tracks, st.session.estimates_name, st.session.video_name, list(st.session.edits.bad_frames))
    if BAD_INPUTS[case] is _frame_count_mismatch:
        # a good file of another clip is not refused: it waits for its partner, said in one notification
        seen = []
        st.notify = lambda client, title, body, color="blue": seen.append((title, body, color))
        try:
            st._upload(None, UploadedFile(path.name, path.read_bytes()), kind)
        finally:
            del st.notify
        [(title, body, color)] = seen
        assert path.name in title and "Fix:" in body and color == "yellow", body
        assert set(st.pending) == {kind}
        st.pending.clear()
    else:
        with pytest.raises(InputError) as e:
            st._upload(None, UploadedFile(path.name, path.read_bytes()), kind)
        assert path.name.replace(" ", "_") in str(e.value) and "Fix:" in str(e.value), str(e.value)
    assert (st.tracks, st.session.estimates_name, st.session.video_name, st.session.edits.bad_frames) == \
        (before[0], before[1], before[2], before[3])
    st.tick()  # the main loop keeps drawing
    st.session.undo()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["estimates", "video"]), cut=st.floats(0.0, 1.0),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=4))
def test_fuzz_uploads_keep_the_studio_up(kind, cut, flips, clip, upload_studio):
    """Valid uploads with bytes flipped and the tail cut off: refused (state kept) or, when they
    still decode, taken as a whole new clip; never another exception, never a half-changed state."""
    from viser import UploadedFile

    st_ = upload_studio
    raw = bytearray((clip / ("estimates.npz" if kind == "estimates" else "video.mp4")).read_bytes())
    for where, xor in flips:
        raw[min(int(where * len(raw)), len(raw) - 1)] ^= xor
    data = bytes(raw[: max(1, int(cut * len(raw)))])
    before = (st_.tracks, st_.session.estimates_name, st_.session.video_name)
    name = "fuzz.npz" if kind == "estimates" else "fuzz.mp4"
    st_.pending.clear()
    st_.notify = lambda *a, **k: None
    try:
        st_._upload(None, UploadedFile(name, data), kind)
    except InputError as e:
        assert "fuzz" in str(e)
        assert (st_.tracks, st_.session.estimates_name, st_.session.video_name) == before
    else:
        if kind in st_.pending:  # decodes, but to another frame count: waits, the clip stays
            assert (st_.tracks, st_.session.estimates_name, st_.session.video_name) == before
        else:
            assert st_.tracks is not before[0] and st_.tracks.n_frames == N_FRAMES
    finally:
        del st_.notify
        st_.pending.clear()
    st_.tick()

