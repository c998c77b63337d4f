"""Video access with OpenCV: probe, frame reading (RGB uint8), thumbnails, and writing mp4.

Every failure a user can cause (missing, empty, truncated or non-video file, zero frames) raises
errors.InputError naming the file and what to do; OpenCV's own silence (a closed capture, a None
frame) never reaches the caller.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .errors import InputError

_FIX_VIDEO = "pass a video file OpenCV can decode (mp4 with H.264/MPEG-4, avi, mov), or re-encode it with ffmpeg."


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    path: str
    fps: float  # frames per second
    n_frames: int
    width: int  # pixels
    height: int  # pixels

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps


def _cv2():
    import cv2

    return cv2


def _open(path: Path):
    cv2 = _cv2()
    if not path.exists():
        raise InputError(path, "video file not found.", "check the path.")
    if not path.is_file():
        raise InputError(path, "is a folder, not a video file.", "pass the video file itself.")
    if path.stat().st_size == 0:
        raise InputError(path, "the video file is empty (0 bytes).", "copy or export the video again.")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise InputError(path, "is not a video OpenCV can open (not a video, or truncated).", _FIX_VIDEO)
    return cap


def probe(path: Path | str) -> VideoInfo:
    """Frame rate, frame count and size of a video; decodes the first frame to prove it is readable.

    The frame count comes from the container; when it is missing (<= 0) the frames are counted.
    """
    cv2 = _cv2()
    path = Path(path)
    cap = _open(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        ok, frame = cap.read()
        if not ok or frame is None:
            raise InputError(path, "contains no decodable frame (zero frames, or the file is truncated).", _FIX_VIDEO)
        h, w = frame.shape[:2]
        if n <= 0:
            n = 1
            while cap.grab():
                n += 1
    finally:
        cap.release()
    if not np.isfinite(fps) or fps <= 0 or fps > 1000:
        raise InputError(path, f"the container reports an invalid frame rate ({fps}).",
                         "re-encode the video with a frame rate, e.g. ffmpeg -i IN -r 30 OUT.mp4.", "fps")
    return VideoInfo(path=str(path), fps=fps, n_frames=n, width=int(w), height=int(h))


def read_frame(path: Path | str, i: int) -> np.ndarray:
    """Frame i (0-based) as RGB uint8 (H, W, 3)."""
    return read_frames(path, [i])[0]


def read_frames(path: Path | str, indices: Iterable[int]) -> list[np.ndarray]:
    """Frames at the given 0-based indices, as RGB uint8 (H, W, 3), in the order asked: one probe
    and one open for all of them (each seek decodes from the nearest key frame)."""
    cv2 = _cv2()
    path = Path(path)
    info = probe(path)
    idx = [int(i) for i in indices]
    for i in idx:
        if not 0 <= i < info.n_frames:
            raise InputError(path, f"frame {i} is out of range: the video has {info.n_frames} frames.",
                             f"use a frame index in 0..{info.n_frames - 1}.", "frame")
    cap = _open(path)
    frames = []
    try:
        for i in idx:
            cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, frame = cap.read()
            if not ok or frame is None:
                raise InputError(path, f"frame {i} could not be decoded (the file may be truncated).", _FIX_VIDEO, "frame")
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    return frames


def iter_frames(path: Path | str, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
    """Yield RGB uint8 (H, W, 3) frames start..stop-1 in order (decoding sequentially)."""
    cv2 = _cv2()
    path = Path(path)
    probe(path)
    cap = _open(path)
    try:
        if start > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(start))
        i = start
        while stop is None or i < stop:
            ok, frame = cap.read()
            if not ok or frame is None:
                return
            yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


def thumbnail(frame: np.ndarray, max_side: int) -> np.ndarray:
    """Downscale (area averaging) so the longer side is at most max_side pixels; never upscales."""
    cv2 = _cv2()
    h, w = frame.shape[:2]
    s = max_side / max(h, w)
    if s >= 1.0:
        return frame.copy()
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def write_video(path: Path | str, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB uint8 (H, W, 3) frames to an mp4 (MPEG-4 Part 2, fourcc mp4v). Returns the count.

    Written to a temporary file beside `path` and renamed at the end, so a failure never leaves a
    half-written video under the final name. All frames must have the first frame's size.
    """
    cv2 = _cv2()
    path = Path(path)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    tmp = path.with_name(path.stem + ".tmp" + (path.suffix or ".mp4"))
    writer = None
    n = 0
    try:
        for frame in frames:
            frame = np.asarray(frame)
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise ValueError(f"frames must be uint8 (H, W, 3) RGB, got {frame.dtype} {frame.shape}")
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise OSError(f"OpenCV could not open {tmp} for writing (mp4v)")
            elif frame.shape[:2] != (h, w):
                raise ValueError(f"frame {n} has size {frame.shape[:2]}, expected {(h, w)}")
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            n += 1
        if writer is None:
            raise ValueError("no frames to write")
        writer.release()
        writer = None
        os.replace(tmp, path)
    finally:
        if writer is not None:
            writer.release()
        if tmp.exists():
            tmp.unlink()
    return n
