"""video.py: probe / read / iterate / thumbnail / write, and the errors for bad files."""
from pathlib import Path

import numpy as np
import pytest

from diffphy_core import video
from diffphy_core.errors import InputError

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (0, 255, 255), (255, 0, 255), (128, 128, 128), (255, 255, 255)]


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """8 frames of 64x48, each a solid colour with a white square at a frame-dependent x."""
    p = tmp_path_factory.mktemp("v") / "clip.mp4"
    frames = []
    for c in COLOURS:
        f = np.zeros((48, 64, 3), np.uint8)
        f[:] = c
        frames.append(f)
    assert video.write_video(p, iter(frames), fps=25.0) == 8
    return p


def test_probe_reports_what_was_written(clip):
    info = video.probe(clip)
    assert (info.width, info.height, info.n_frames) == (64, 48, 8)
    assert info.fps == pytest.approx(25.0)
    assert info.duration_s == pytest.approx(8 / 25)


def test_frames_decode_to_the_written_colours(clip):
    frames = list(video.iter_frames(clip))
    assert len(frames) == 8
    for f, c in zip(frames, COLOURS):
        assert f.dtype == np.uint8 and f.shape == (48, 64, 3)
        # mp4v is lossy: the mean colour stays within a few levels; RGB order must be kept
        assert np.abs(f.reshape(-1, 3).mean(0) - c).max() < 12
    for i in (0, 3, 7):
        assert np.abs(video.read_frame(clip, i).astype(int) - frames[i].astype(int)).mean() < 3


def test_read_frame_out_of_range(clip):
    with pytest.raises(InputError, match="out of range"):
        video.read_frame(clip, 8)


def test_thumbnail_keeps_aspect_and_never_upscales():
    f = np.zeros((1920, 1080, 3), np.uint8)
    assert video.thumbnail(f, 320).shape == (320, 180, 3)
    small = np.zeros((10, 20, 3), np.uint8)
    assert video.thumbnail(small, 320).shape == (10, 20, 3)


def test_bad_files(tmp_path, clip):
    with pytest.raises(InputError, match="not found"):
        video.probe(tmp_path / "missing.mp4")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        video.probe(empty)
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 50)
    with pytest.raises(InputError):
        video.probe(text)
    trunc = tmp_path / "trunc.mp4"
    trunc.write_bytes(clip.read_bytes()[:300])
    with pytest.raises(InputError):
        video.probe(trunc)
    with pytest.raises(InputError, match="folder"):
        video.probe(tmp_path)


def test_write_video_rejects_mismatched_sizes(tmp_path):
    frames = [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 10, 3), np.uint8)]
    with pytest.raises(ValueError):
        video.write_video(tmp_path / "x.mp4", frames, 10)
    assert not (tmp_path / "x.mp4").exists() and not (tmp_path / "x.tmp.mp4").exists()


@pytest.mark.shared
def test_shared_video_probe():
    p = SHARED / "video" / "pose2sim_singleperson_cam01.mp4"
    if not p.exists():
        pytest.skip(f"shared data absent: {p}")
    info = video.probe(p)
    # the data README: 100 frames at 60 fps, portrait
    assert info.n_frames == 100 and info.fps == pytest.approx(60.0) and info.height > info.width
