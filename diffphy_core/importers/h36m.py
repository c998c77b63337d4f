"""Human3.6M 17-joint 3D arrays (VideoPose3D, MotionBERT) -> KinematicEstimates ("h36m17").

| index | H36M-17 keypoint | our landmark |
|-------|------------------|--------------|
| 0     | pelvis           | pelvis       |
| 1/4   | r_hip / l_hip    | r_hip / l_hip |
| 2/5   | r_knee / l_knee  | r_knee / l_knee |
| 3/6   | r_ankle / l_ankle| r_ankle / l_ankle |
| 7     | spine            | spine        |
| 8     | thorax           | thorax       |
| 9     | neck_nose        | nose         |
| 10    | head_top         | head_top     |
| 11/14 | l_/r_shoulder    | l_/r_shoulder |
| 12/15 | l_/r_elbow       | l_/r_elbow   |
| 13/16 | l_/r_wrist       | l_/r_wrist   |
No heel or toe: the feet's contact points then come from the body model only.

Input: .npy (T, 17, 3) (VideoPose3D `--viz-export`, MotionBERT `X3D.npy`; a leading axis of 1 is
dropped) or .npz with key 'positions_3d' or 'arr_0'. The frame must be the camera's
(x right, y down, z forward), as Human3.6M's camera coordinates are.
Units: given by `unit` (m, cm, mm) or detected from the body's extent E (about its height):
0.3-3 -> metres, 30-300 -> cm, 300-3000 -> mm (common.length_scale).
Root-relative poses (pelvis at the origin in every frame, as VideoPose3D and MotionBERT output
them by default) need the 2D keypoints: the per-frame translation is then solved from them by
linear least squares (placement.solve_translation). 2D keypoints come from `keypoints2d`
((T, 17, 2) or (T, 17, 3) with confidence, pixels) or, if not given, from projecting the 3D with the
intrinsics (confidence 1).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .. import camera, placement
from ..errors import InputError
from ..estimates import KinematicEstimates
from . import common

CONVENTION = "h36m17"
_KEYS = ("positions_3d", "arr_0")


def _load_3d(path, unit):
    raw = common.load_arrays(path)
    key = next((k for k in _KEYS if k in raw), None)
    if key is None:
        raise InputError(path, f"has none of the keys {list(_KEYS)}; found {sorted(raw)}.",
                         "save the (T, 17, 3) joints with np.save, or under 'positions_3d'.", "positions_3d")
    a = common.numeric(raw[key], path, key)
    while a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 3 or a.shape[1:] != (17, 3):
        raise InputError(path, f"expected shape (T, 17, 3) (H36M-17 joints), found {a.shape}.",
                         "store one (17, 3) pose per frame in Human3.6M joint order.", key)
    scale, _ = common.length_scale(a, path, unit, key)
    return a * scale


def _load_2d(path, T):
    raw = common.load_arrays(path)
    key = next((k for k in ("keypoints_2d", "positions_2d", "arr_0") if k in raw), None)
    if key is None:
        raise InputError(path, f"has none of the keys keypoints_2d, positions_2d, arr_0; found {sorted(raw)}.",
                         "save the (T, 17, 2) pixel keypoints with np.save.", "keypoints_2d")
    a = common.numeric(raw[key], path, key)
    while a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 3 or a.shape[0] != T or a.shape[1] != 17 or a.shape[2] not in (2, 3):
        raise InputError(path, f"expected shape ({T}, 17, 2 or 3) matching the 3D frames, found {a.shape}.",
                         "store pixel x, y (and confidence) per frame and H36M joint.", key)
    conf = np.clip(np.nan_to_num(a[..., 2]), 0, 1) if a.shape[2] == 3 else np.ones(a.shape[:2])
    uv = a[..., :2]
    conf = np.where(np.isfinite(uv).all(-1), conf, 0.0)
    return uv, conf


def load_h36m(path: Path | str, fps: float | None, width: int | None, height: int | None,
              intrinsics: Sequence[float] | np.ndarray | None = None, keypoints2d: Path | str | None = None,
              unit: str | None = None) -> KinematicEstimates:
    if fps is None:
        raise InputError(path, "this format stores no frame rate.", "pass --fps (the video's frames per second).", "fps")
    w, h = common.image_size(width, height, path)
    K_px = common.resolve_intrinsics(intrinsics, w, h, path)
    j3 = _load_3d(path, unit)
    T = j3.shape[0]
    uv, conf = _load_2d(keypoints2d, T) if keypoints2d is not None else (None, None)
    pelvis = j3[:, 0]
    root_relative = np.nanmedian(np.linalg.norm(pelvis, axis=-1)) < 0.05
    if root_relative:
        if uv is None:
            raise InputError(path, "the poses are root-relative (pelvis at the origin), so their place in the camera frame is unknown.",
                             "pass the 2D keypoints they were lifted from (--keypoints2d FILE.npy, (T, 17, 2) px) "
                             "to solve the translation.", "positions_3d")
        t = placement.smoothed_translations(j3, uv, conf, K_px, float(fps))
        j3 = j3 + t[:, None, :]
    if uv is None:
        uv = camera.project(j3, K_px)
        conf = np.where(np.isfinite(uv).all(-1) & (j3[..., 2] > 0), 1.0, 0.0)
        uv = np.where(conf[..., None] > 0, uv, np.nan)
    return KinematicEstimates(fps=float(fps), image_size=(w, h), intrinsics=K_px, convention=CONVENTION,
                              keypoints_2d=uv, confidence_2d=conf, joints_3d=j3)
