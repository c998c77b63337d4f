"""The scene's vertical from straight lines in the video: the vertical vanishing point.

Door frames, window frames, wall corners, table legs and poles are vertical, and their images
meet in one point, the vertical vanishing point; its ray through the camera is the up direction in
the camera frame. On the Pose2Sim lab clip it agrees with the calibrated vertical to 0.2-0.5
degrees on all four cameras (docs/method.md, "Ground from the video"), where the body alone,
which stands still and leans, leaves the plane 0.7-5 degrees off. A clip without such lines (a
field, a beach, a plain studio backdrop) finds no vertical here, and the body's estimate stays.

A segment's image line and the camera centre span its interpretation plane; a 3D line of
direction v lies in that plane, so the vertical v is the direction most nearly in the planes of
the vertical segments. A segment counts for a candidate v when both its endpoints lie within
`TOLERANCE_PX` of the line from its midpoint to the candidate's vanishing point (the segment
detector's own accuracy: at 2 px and more, lines that are nearly but not exactly vertical outvoted
the true ones on one Pose2Sim view, 2.8 degrees off).

Camera frame: OpenCV axes (x right, y down, z forward), intrinsics (fx, fy, cx, cy) in pixels.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .errors import InputError

#: endpoint distance (px) from the line through the segment's midpoint and the vanishing point
TOLERANCE_PX = 1.0
#: shorter segments than this fraction of the image diagonal are dropped: their direction is
#: known to a few degrees only, and texture (hair, cloth folds) makes many of them
MIN_LENGTH_FRACTION = 0.02
#: the vertical is searched within this angle (deg) of the body's up direction (the ground the
#: feet give is 0.7-5 degrees off on every clip measured; a camera's own roll or pitch can be 30)
MAX_TILT_DEG = 20.0
#: a vertical is reported only with at least this many agreeing segments over the sampled frames
#: and with their midpoints spread across at least this fraction of the image width: one pole or
#: the edges of one box do not fix a direction
MIN_SEGMENTS = 12
MIN_SPREAD_FRACTION = 0.1
#: frames sampled evenly over the clip: a static background repeats, the person's limbs do not
N_FRAMES = 5
#: random pairs of segments tried as candidates (fixed seed: the same video gives the same ground)
CANDIDATES = 2000


@dataclasses.dataclass(frozen=True)
class ImageVertical:
    """The up direction the video's vertical lines give, and how much supports it."""

    up_cam: np.ndarray  # (3,) unit, camera frame, pointing up (away from the floor)
    n_segments: int  # agreeing segments, summed over the sampled frames
    spread_fraction: float  # standard deviation of their midpoints' x over the image width
    n_frames: int

    def describe(self) -> str:
        return f"{self.n_segments} segments in {self.n_frames} frames"


def line_segments_px(gray: np.ndarray) -> np.ndarray:
    """(N, 4) x1, y1, x2, y2 px of the straight segments in a grey image (H, W) uint8 (OpenCV's
    line segment detector, LSD, which reports sub-pixel endpoints without tuning)."""
    import cv2

    g = np.asarray(gray)
    if g.ndim != 2:
        raise InputError(None, f"expected a grey image (H, W), found shape {g.shape}.",
                         "convert the frame to grey first.", "gray")
    found = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD).detect(g.astype(np.uint8))[0]
    return np.zeros((0, 4)) if found is None else found.reshape(-1, 4).astype(np.float64)


def _camera_matrix(intrinsics) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, np.float64).reshape(4))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def endpoint_distance_px(segments_px: np.ndarray, direction_cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N,) the larger distance (px) of a segment's endpoints from the line through its midpoint
    and the vanishing point of 3D direction (3,); works for a vanishing point at infinity."""
    K = _camera_matrix(intrinsics)
    s = np.asarray(segments_px, np.float64)
    a = np.c_[s[:, :2], np.ones(len(s))]
    m = np.c_[(s[:, :2] + s[:, 2:]) / 2, np.ones(len(s))]
    line = np.cross(m, K @ np.asarray(direction_cam, np.float64))
    return np.abs(np.sum(line * a, 1)) / np.maximum(np.linalg.norm(line[:, :2], axis=1), 1e-12)


def vertical_direction(segments_px: np.ndarray, intrinsics: np.ndarray, up_hint_cam: np.ndarray,
                       max_tilt_deg: float = MAX_TILT_DEG, tolerance_px: float = TOLERANCE_PX,
                       candidates: int = CANDIDATES, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """(up (3,) unit, inlier mask (N,)) of the vanishing direction within max_tilt_deg of
    up_hint_cam that the most segment length agrees with, or None without two candidate segments.

    Candidates are the intersections of random pairs of interpretation planes (longer segments
    drawn more often); the winner is refined by the weighted least squares direction of its
    inliers' planes (weights length squared: a segment's angle error falls with its length).
    """
    s = np.asarray(segments_px, np.float64).reshape(-1, 4)
    hint = np.asarray(up_hint_cam, np.float64)
    hint = hint / np.linalg.norm(hint)
    K_inv = np.linalg.inv(_camera_matrix(intrinsics))
    a = np.c_[s[:, :2], np.ones(len(s))] @ K_inv.T
    b = np.c_[s[:, 2:], np.ones(len(s))] @ K_inv.T
    planes = np.cross(a, b)
    planes /= np.maximum(np.linalg.norm(planes, axis=1, keepdims=True), 1e-12)
    length = np.linalg.norm(s[:, 2:] - s[:, :2], axis=1)
    cos_max = np.cos(np.radians(max_tilt_deg))
    # a segment can be vertical only if its plane comes within max_tilt of the hint
    pool = np.flatnonzero(np.abs(planes @ hint) < np.sin(np.radians(max_tilt_deg)) + 1e-9)
    if len(pool) < 2:
        return None

    def oriented(v):
        return v if v @ hint >= 0 else -v

    rng = np.random.default_rng(seed)
    p = length[pool] / length[pool].sum()
    best_score, best = -1.0, None
    for _ in range(candidates):
        i, j = rng.choice(pool, 2, replace=False, p=p)
        v = np.cross(planes[i], planes[j])
        nv = np.linalg.norm(v)
        if nv < 1e-9:
            continue
        v = oriented(v / nv)
        if v @ hint < cos_max:
            continue
        score = length[endpoint_distance_px(s, v, intrinsics) < tolerance_px].sum()
        if score > best_score:
            best_score, best = score, v
    if best is None:
        return None
    v = best
    for _ in range(5):
        inl = endpoint_distance_px(s, v, intrinsics) < tolerance_px
        if inl.sum() < 2:
            return None
        v = oriented(np.linalg.eigh((planes[inl] * (length[inl] ** 2)[:, None]).T @ planes[inl])[1][:, 0])
    return v, endpoint_distance_px(s, v, intrinsics) < tolerance_px


def vertical_from_frames(frames_gray: list[np.ndarray], intrinsics: np.ndarray, up_hint_cam: np.ndarray,
                         max_tilt_deg: float = MAX_TILT_DEG) -> ImageVertical | None:
    """The vertical of a static camera's frames (grey images, all one size), or None where too
    few segments, or segments in too narrow a strip, agree on one."""
    if not frames_gray:
        return None
    h, w = np.asarray(frames_gray[0]).shape[:2]
    min_len = MIN_LENGTH_FRACTION * float(np.hypot(h, w))
    segs = []
    for g in frames_gray:
        s = line_segments_px(g)
        segs.append(s[np.linalg.norm(s[:, 2:] - s[:, :2], axis=1) >= min_len])
    s = np.concatenate(segs) if segs else np.zeros((0, 4))
    found = vertical_direction(s, intrinsics, up_hint_cam, max_tilt_deg)
    if found is None:
        return None
    up, inl = found
    spread = float(np.std((s[inl, 0] + s[inl, 2]) / 2) / w)
    if inl.sum() < MIN_SEGMENTS or spread < MIN_SPREAD_FRACTION:
        return None
    return ImageVertical(up_cam=up, n_segments=int(inl.sum()), spread_fraction=spread, n_frames=len(frames_gray))


def vertical_from_video(video_path: Path | str, intrinsics: np.ndarray, up_hint_cam: np.ndarray,
                        n_frames: int = N_FRAMES, max_tilt_deg: float = MAX_TILT_DEG) -> ImageVertical | None:
    """`vertical_from_frames` over n_frames frames spread evenly over the video (a fixed camera)."""
    import cv2

    from . import video

    info = video.probe(video_path)
    picks = np.unique(np.linspace(0, info.n_frames - 1, max(1, min(n_frames, info.n_frames))).round().astype(int))
    frames = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in video.read_frames(video_path, picks)]
    return vertical_from_frames(frames, intrinsics, up_hint_cam, max_tilt_deg)
