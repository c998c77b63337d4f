"""SMPL-joint outputs of WHAM, TRAM, GVHMR, 4D-Humans... -> KinematicEstimates ("smpl24").

We use the joints these methods store, never the SMPL model files (their licence forbids shipping
them). Joint order is SMPL's 24 (skeleton.SMPL24); arrays with more joints (e.g. 45 from an SMPL
layer with extra joints) use their first 24.

| SMPL joint (index)               | our landmark          |
|----------------------------------|-----------------------|
| pelvis (0)                       | pelvis                |
| left_/right_hip (1/2)            | l_/r_hip              |
| left_/right_knee (4/5)           | l_/r_knee             |
| left_/right_ankle (7/8)          | l_/r_ankle            |
| left_/right_foot (10/11)         | l_/r_toe              |
| spine2 (6)                       | spine                 |
| neck (12)                        | thorax                |
| head (15)                        | head                  |
| left_/right_shoulder (16/17)     | l_/r_shoulder         |
| left_/right_elbow (18/19)        | l_/r_elbow            |
| left_/right_wrist (20/21)        | l_/r_wrist            |
| spine1, spine3, collars, hands   | not used              |

Keys looked up (first match wins; override with joints_key / transl_key):
- 3D joints: joints_cam, joints_incam (camera frame, used as is), or joints, joints3d, j3d,
  pred_joints, pred_keypoints_3d, smpl_joints (camera-aligned, relative to the translation);
- camera translation (T, 3), added to the latter: cam_t, pred_cam_t, pred_cam_t_full, transl,
  trans, cam_trans. Without one, the joints must already be in the camera frame.
- optional 2D (T, 24, 2|3) px: joints2d, keypoints_2d, pred_keypoints_2d; else the 3D is projected.
Files: .npz / .npy of plain arrays (never unpickled). Pickles (.pkl, .pt, .pth, .joblib) run code
when loaded, so they are read only with allow_pickle=True (CLI: --allow-pickle) and only from a
source you trust. A dict of per-person dicts (WHAM's {track_id: {...}}) takes the first track.
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import camera
from ..errors import InputError
from ..estimates import KinematicEstimates
from . import common

CONVENTION = "smpl24"
CAMERA_JOINT_KEYS = ("joints_cam", "joints_incam")
JOINT_KEYS = ("joints", "joints3d", "j3d", "pred_joints", "pred_keypoints_3d", "smpl_joints")
TRANSL_KEYS = ("cam_t", "pred_cam_t", "pred_cam_t_full", "transl", "trans", "cam_trans")
KP2D_KEYS = ("joints2d", "keypoints_2d", "pred_keypoints_2d")
PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".joblib")


def _to_numpy(x):
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return x


def _load_pickle(path: Path) -> dict:
    try:
        if path.suffix in (".pt", ".pth"):
            try:
                import torch
            except ImportError:
                raise InputError(path, "reading a PyTorch file needs torch, which is not installed.",
                                 "pip install torch, or save the arrays with np.savez.") from None
            obj = torch.load(path, map_location="cpu", weights_only=False)
        else:
            try:
                import joblib

                obj = joblib.load(path)
            except ImportError:
                with open(path, "rb") as f:
                    obj = pickle.load(f)
    except InputError:
        raise
    except Exception as e:
        raise InputError(path, f"could not be unpickled ({type(e).__name__}: {e}).",
                         "check the file is the estimator's output, or save plain arrays with np.savez.") from None
    while isinstance(obj, dict) and obj and all(isinstance(v, dict) for v in obj.values()):
        obj = next(iter(obj.values()))  # per-track dicts: the first track
    if not isinstance(obj, dict):
        raise InputError(path, f"holds a {type(obj).__name__}, not a dict of arrays.", "save a dict of arrays.")
    return {str(k): _to_numpy(v) for k, v in obj.items()}


def load_smpl_joints(path: Path | str, fps: float | None, width: int | None, height: int | None,
                     intrinsics: Sequence[float] | np.ndarray | None = None, allow_pickle: bool = False,
                     unit: str | None = None,
                     joints_key: str | None = None, transl_key: str | None = None) -> KinematicEstimates:
    path = common.require_file(path)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        if not allow_pickle:
            raise InputError(path, "is a pickle file, which can run arbitrary code when loaded.",
                             "if you trust its source, pass --allow-pickle (allow_pickle=True); "
                             "otherwise save the arrays with np.savez and import the .npz.")
        raw = _load_pickle(path)
    else:
        raw = common.load_arrays(path)
    if fps is None and "fps" in raw and np.asarray(raw["fps"]).size == 1:
        fps = float(np.asarray(raw["fps"], np.float64).reshape(()))
    if fps is None:
        raise InputError(path, "this file stores no frame rate.", "pass --fps (the video's frames per second).", "fps")
    w, h = common.image_size(width, height, path)
    K_px = common.resolve_intrinsics(intrinsics, w, h, path)

    in_camera = False
    if joints_key is not None:
        if joints_key not in raw:
            raise InputError(path, f"has no key {joints_key!r}; found {sorted(raw)}.", "pass an existing key.", joints_key)
        jk = joints_key
        in_camera = joints_key in CAMERA_JOINT_KEYS
    else:
        jk = next((k for k in CAMERA_JOINT_KEYS if k in raw), None)
        in_camera = jk is not None
        jk = jk or next((k for k in JOINT_KEYS if k in raw), None)
    if jk is None:
        if "arr_0" in raw:
            jk = "arr_0"
        else:
            raise InputError(path, f"has no 3D joints: none of the keys {list(CAMERA_JOINT_KEYS + JOINT_KEYS)}; found {sorted(raw)}.",
                             "store SMPL joints (T, 24, 3) under 'joints', or pass joints_key.", "joints")
    j3 = common.numeric(raw[jk], path, jk)
    while j3.ndim == 4 and j3.shape[0] == 1:
        j3 = j3[0]
    if j3.ndim != 3 or j3.shape[2] != 3 or j3.shape[1] < 24:
        raise InputError(path, f"expected SMPL joints of shape (T, 24, 3) (or more joints, first 24 SMPL), found {j3.shape}.",
                         "store the 24 SMPL joints per frame.", jk)
    j3 = j3[:, :24]
    T = j3.shape[0]
    tk = transl_key if transl_key is not None else next((k for k in TRANSL_KEYS if k in raw), None)
    if transl_key is not None and transl_key not in raw:
        raise InputError(path, f"has no key {transl_key!r}; found {sorted(raw)}.", "pass an existing key.", transl_key)
    scale, _ = common.length_scale(j3, path, unit, jk)
    j3 = j3 * scale
    if tk is not None and not in_camera:
        t = common.numeric(raw[tk], path, tk)
        t = t.reshape(-1, 3) if t.size == 3 * T else t
        if t.shape != (T, 3):
            raise InputError(path, f"expected a translation of shape ({T}, 3), found {t.shape}.",
                             "store one camera translation per frame (metres).", tk)
        j3 = j3 + t[:, None, :] * scale
    if np.nanmedian(j3[..., 2]) <= 0:
        raise InputError(path, "the joints are not in front of the camera (median depth <= 0).",
                         "store joints in the camera frame (x right, y down, z forward), or the camera translation under 'cam_t'.",
                         jk)
    kk = next((k for k in KP2D_KEYS if k in raw), None)
    if kk is not None:
        a = common.numeric(raw[kk], path, kk)
        if a.ndim != 3 or a.shape[0] != T or a.shape[1] < 24 or a.shape[2] not in (2, 3):
            raise InputError(path, f"expected 2D keypoints of shape ({T}, 24, 2 or 3), found {a.shape}.",
                             "store pixel x, y (and confidence) per SMPL joint, or drop the key.", kk)
        a = a[:, :24]
        uv = a[..., :2]
        conf = np.clip(np.nan_to_num(a[..., 2]), 0, 1) if a.shape[2] == 3 else np.ones((T, 24))
        conf = np.where(np.isfinite(uv).all(-1), conf, 0.0)
    else:
        uv = camera.project(j3, K_px)
        conf = np.where(np.isfinite(uv).all(-1) & (j3[..., 2] > 0), 1.0, 0.0)
        uv = np.where(conf[..., None] > 0, uv, np.nan)
    return KinematicEstimates(fps=float(fps), image_size=(w, h), intrinsics=K_px, convention=CONVENTION,
                              keypoints_2d=uv, confidence_2d=conf, joints_3d=j3)
