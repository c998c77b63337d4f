"""Video frames for the timeline, with keypoints drawn over them (display only).

Frames are read with OpenCV and cached (the studio scrubs back and forth over short clips).
Without a video the frame is a grey canvas of the estimates' image size, so keypoints still show.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

#: longest side of the frames sent to the browser (pixels); keeps each update small
DISPLAY_MAX_PX = 480


class FrameSource:
    def __init__(self, video_path: Path | None, image_size: tuple[int, int], cache_frames: int = 400):
        self.video_path = video_path
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self._cap = None
        self._next = 0
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = cache_frames
        if video_path is not None:
            self._cap = cv2.VideoCapture(str(video_path))
            if not self._cap.isOpened():
                self._cap = None
        w, h = self.image_size
        self.scale = min(1.0, DISPLAY_MAX_PX / max(w, h))

    def frame(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB at display size (`scale` times the video size)."""
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        img = self._read(i)
        self._cache[i] = img
        while len(self._cache) > self._cache_frames:
            self._cache.popitem(last=False)
        return img

    def _read(self, i: int) -> np.ndarray:
        w, h = self.image_size
        dw, dh = max(1, round(w * self.scale)), max(1, round(h * self.scale))
        if self._cap is not None:
            if i != self._next:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, bgr = self._cap.read()
            self._next = i + 1
            if ok:
                return cv2.resize(bgr, (dw, dh), interpolation=cv2.INTER_AREA)[..., ::-1].copy()
        return np.full((dh, dw, 3), 60, np.uint8)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def draw_points(img: np.ndarray, points_px: np.ndarray, scale: float, color_rgb, radius: int = 3,
                valid: np.ndarray | None = None) -> np.ndarray:
    """Copy of img with filled circles at (N, 2) full-resolution pixel positions."""
    out = img.copy()
    pts = np.asarray(points_px, np.float64) * scale
    ok = np.isfinite(pts).all(-1) if valid is None else (valid & np.isfinite(pts).all(-1))
    for x, y in pts[ok]:
        cv2.circle(out, (int(round(x)), int(round(y))), radius, tuple(int(c) for c in color_rgb), -1, cv2.LINE_AA)
    return out


def draw_bad_banner(img: np.ndarray) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1] - 1, out.shape[0] - 1), (220, 40, 40), 6)
    cv2.putText(out, "BAD FRAME", (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (220, 40, 40), 2, cv2.LINE_AA)
    return out
