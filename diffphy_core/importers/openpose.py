"""OpenPose BODY_25 JSON (one file per frame) and COCO-17 JSON -> KinematicEstimates (2D + 3D).

Keypoint names and their landmarks:

| BODY_25 (convention "body25")       | COCO-17 (convention "coco17")     | our landmark        |
|-------------------------------------|-----------------------------------|---------------------|
| MidHip                              | left_hip + right_hip (mean)       | pelvis              |
| LHip / RHip                         | left_hip / right_hip              | l_hip / r_hip       |
| LKnee / RKnee                       | left_knee / right_knee            | l_knee / r_knee     |
| LAnkle / RAnkle                     | left_ankle / right_ankle          | l_ankle / r_ankle   |
| LHeel / RHeel                       | -                                 | l_heel / r_heel     |
| LBigToe + LSmallToe (mean), R...    | -                                 | l_toe / r_toe       |
| Neck                                | -                                 | thorax              |
| Nose                                | nose                              | nose                |
| LEar + REar (mean)                  | left_ear + right_ear (mean)       | head                |
| L/RShoulder, L/RElbow, L/RWrist     | left_/right_shoulder, elbow, wrist| l_/r_shoulder, elbow, wrist |
| LEye, REye                          | left_eye, right_eye               | not used            |

Inputs:
- OpenPose: a folder of `*_keypoints.json` (sorted by name = frame order), each
  {"people": [{"pose_keypoints_2d": [x, y, c] * 25}, ...]}. A (0, 0, 0) triplet = not detected.
- COCO-17: a JSON list of per-frame keypoint arrays ((17, 3) / (17, 2) / 51 numbers per frame, or
  null for a frame without detection), or COCO results [{"image_id", "keypoints": [51], "score"}]
  (or {"annotations": [...]}); frames are the sorted image ids, with integer gaps filled as
  undetected frames.
When several people are detected: the first frame takes the highest total confidence, later frames
the person closest (mean pixel distance of confident keypoints) to the previous frame's choice.

3D: these formats are 2D only. Either pass `joints3d` (.npy, (T, K, 3), same K keypoints, camera
frame, metres) or the importer lifts the 2D with a weak-perspective depth:
    z_t = L_torso / l_torso(t),   l_torso = |(du/fx, dv/fy)| between the 2D shoulder and hip midpoints,
L_torso = 0.52 m being our default body's rest hip-to-shoulder height; every keypoint of frame t is
back-projected to that one depth (zero relative depth). Frames whose torso is not visible take the
depth linearly interpolated from their neighbours. Limits, plainly: the lifted body is flat (no
depth between limbs), so 3D poses, bone lengths along the view axis and the ground estimate are
poor; depth is wrong whenever the torso is foreshortened (bending, lying, sitting leaning back) or
the person is shorter/taller than 1.75 m (depth scales with true torso length). Use it to try the
pipeline; give a real 3D estimate for results.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import skeleton
from ..errors import InputError
from ..estimates import KinematicEstimates
from . import common

#: (left shoulder, right shoulder, left hip, right hip) per convention, for the torso length
_TORSO = {
    "body25": ("LShoulder", "RShoulder", "LHip", "RHip"),
    "coco17": ("left_shoulder", "right_shoulder", "left_hip", "right_hip"),
}


def rest_torso_length_m() -> float:
    lm = skeleton.rest_landmarks_default()
    i = skeleton.LANDMARKS.index
    sh = (lm[i("l_shoulder")] + lm[i("r_shoulder")]) / 2
    hp = (lm[i("l_hip")] + lm[i("r_hip")]) / 2
    return float(np.linalg.norm(sh - hp))


def _read_json(path: Path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except UnicodeDecodeError:
        raise InputError(path, "is not a text (UTF-8) file.", "pass a JSON file.") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"is not valid JSON ({e.msg} at line {e.lineno}).", "pass a JSON file written by the estimator.") from None


def _triplets(values, n: int, path, field: str) -> np.ndarray:
    """Flat [x, y, c]*n or nested (n, 2|3) -> (n, 3) float, zeros -> NaN with confidence 0."""
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, "keypoints must be numbers.", f"store '{field}' as a list of numbers.", field) from None
    if a.ndim == 1 and a.size == 3 * n:
        a = a.reshape(n, 3)
    elif a.ndim == 1 and a.size == 2 * n:
        a = a.reshape(n, 2)
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (2, 3):
        raise InputError(path, f"expected {n} keypoints as [x, y, confidence] triplets, found shape {a.shape}.",
                         f"store '{field}' with {n} keypoints per person.", field)
    if a.shape[1] == 2:
        a = np.concatenate([a, np.ones((n, 1))], 1)
    if not np.all(np.isfinite(a[:, :2]) | np.isnan(a[:, :2])) or np.isinf(a).any():
        raise InputError(path, "contains infinite values.", "mark missing keypoints with 0 or NaN.", field)
    missing = ~np.isfinite(a[:, :2]).all(1) | ((a[:, 0] == 0) & (a[:, 1] == 0) & (a[:, 2] == 0))
    a[missing, :2] = np.nan
    a[missing, 2] = 0.0
    a[:, 2] = np.clip(np.nan_to_num(a[:, 2]), 0.0, 1.0)
    return a


def _pick_people(frames: list[list[np.ndarray]]) -> np.ndarray:
    """frames: per frame a list of (K, 3) candidates -> (T, K, 3), tracking one person."""
    K = next((p.shape[0] for f in frames for p in f), 0)
    out = np.full((len(frames), K, 3), np.nan)
    out[..., 2] = 0.0
    prev = None
    for t, cands in enumerate(frames):
        if not cands:
            continue
        if prev is None:
            best = max(cands, key=lambda p: float(np.nansum(p[:, 2])))
        else:
            def dist(p, prev=prev):
                ok = (p[:, 2] > 0) & (prev[:, 2] > 0)
                return float(np.mean(np.linalg.norm(p[ok, :2] - prev[ok, :2], axis=1))) if ok.any() else np.inf
            ds = [dist(p) for p in cands]
            best = cands[int(np.argmin(ds))] if np.isfinite(min(ds)) else max(cands, key=lambda p: float(np.nansum(p[:, 2])))
        out[t] = best
        prev = best
    return out


def read_openpose_folder(folder: Path | str) -> np.ndarray:
    """(T, 25, 3) x px, y px, confidence from a folder of OpenPose BODY_25 per-frame JSON files."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder not found.", "pass the folder OpenPose wrote with --write_json.")
    files = sorted(folder.glob("*.json")) if folder.is_dir() else [folder]
    if not files:
        raise InputError(folder, "contains no .json files.", "pass the folder OpenPose wrote with --write_json.")
    frames = []
    for f in files:
        d = _read_json(f)
        if not isinstance(d, dict) or not isinstance(d.get("people"), list):
            raise InputError(f, "is not an OpenPose frame file (no 'people' list).",
                             "pass OpenPose --write_json output (BODY_25), or use the coco17 format.", "people")
        cands = []
        for p in d["people"]:
            if not isinstance(p, dict) or "pose_keypoints_2d" not in p:
                raise InputError(f, "a person has no 'pose_keypoints_2d'.", "write BODY_25 pose keypoints.", "pose_keypoints_2d")
            if not isinstance(p["pose_keypoints_2d"], list):
                raise InputError(f, f"a person's 'pose_keypoints_2d' is {type(p['pose_keypoints_2d']).__name__}, not a list.",
                                 "store it as a flat list of [x, y, confidence] numbers (BODY_25).", "pose_keypoints_2d")
            if len(p["pose_keypoints_2d"]) == 0:
                continue
            cands.append(_triplets(p["pose_keypoints_2d"], 25, f, "pose_keypoints_2d"))
        frames.append(cands)
    if len(frames) < 2:
        raise InputError(folder, f"needs at least 2 frames, found {len(frames)}.", "pass a folder with one JSON per frame.")
    out = _pick_people(frames)
    if out.shape[1] == 0:
        raise InputError(folder, "no person is detected in any frame.", "check OpenPose's output.", "people")
    return out


def read_coco17_json(path: Path | str) -> np.ndarray:
    """(T, 17, 3) x px, y px, confidence from a COCO-17 JSON (see module docstring)."""
    path = common.require_file(path)
    d = _read_json(path)
    if isinstance(d, dict) and isinstance(d.get("annotations"), list):
        d = d["annotations"]
    if not isinstance(d, list) or not d:
        raise InputError(path, "expected a non-empty JSON list (per-frame keypoints or COCO results).",
                         "write a list with one entry per frame, or COCO results with image_id + keypoints.")
    if all(isinstance(x, dict) for x in d):
        by_image: dict = {}
        for r in d:
            if "image_id" not in r or "keypoints" not in r:
                raise InputError(path, f"a COCO result lacks {'image_id' if 'image_id' not in r else 'keypoints'}.",
                                 "each result needs image_id and keypoints (51 numbers).",
                                 "image_id" if "image_id" not in r else "keypoints")
            kp = _triplets(r["keypoints"], 17, path, "keypoints")
            try:
                score = float(r.get("score", np.nansum(kp[:, 2])))
            except (TypeError, ValueError):
                raise InputError(path, "a score is not a number.", "store score as a number.", "score") from None
            by_image.setdefault(r["image_id"], []).append((score, kp))
        ids = list(by_image)
        if all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            order = list(range(min(ids), max(ids) + 1))
            if len(order) > 10 * len(ids) + 100:
                raise InputError(path, f"image ids span {len(order)} frames but only {len(ids)} have results.",
                                 "number image_id by frame index.", "image_id")
        else:
            try:
                order = sorted(ids)
            except TypeError:
                raise InputError(path, "image ids mix types and cannot be ordered.", "use frame numbers as image_id.", "image_id") from None
        frames = [[kp for _, kp in sorted(by_image.get(i, []), key=lambda s: -s[0])] for i in order]
        out = _pick_people(frames)
        if out.shape[1] == 0:
            raise InputError(path, "has no keypoints.", "check the estimator's output.", "keypoints")
        return out
    rows = []
    for t, x in enumerate(d):
        if x is None or (isinstance(x, list) and len(x) == 0):
            rows.append(np.concatenate([np.full((17, 2), np.nan), np.zeros((17, 1))], 1))
        elif isinstance(x, (list, tuple)):
            rows.append(_triplets(x, 17, path, f"frame {t}"))
        else:
            raise InputError(path, f"frame {t} is a {type(x).__name__}, not a keypoint list.",
                             "store each frame as 17 [x, y, confidence] triplets (or null).", f"frame {t}")
    return np.stack(rows)


def lift_weak_perspective(uv_px: np.ndarray, conf: np.ndarray, convention: str, intrinsics: np.ndarray,
                          path: Path | str) -> np.ndarray:
    """(T, K, 2) px -> (T, K, 3) camera metres at one depth per frame (see module docstring)."""
    names = skeleton.CONVENTION_NAMES[convention]
    ls, rs, lh, rh = (names.index(n) for n in _TORSO[convention])
    fx, fy, cx, cy = intrinsics
    xn = np.stack([(uv_px[..., 0] - cx) / fx, (uv_px[..., 1] - cy) / fy], -1)
    ok = (conf[:, [ls, rs, lh, rh]] > 0).all(1) & np.isfinite(xn[:, [ls, rs, lh, rh]]).all((1, 2))
    l_torso = np.linalg.norm((xn[:, ls] + xn[:, rs]) / 2 - (xn[:, lh] + xn[:, rh]) / 2, axis=-1)
    ok &= l_torso > 1e-4
    if not ok.any():
        raise InputError(path, "the torso (both shoulders and hips) is visible in no frame, so depth cannot be lifted.",
                         "pass --joints3d FILE.npy with 3D joints in camera metres.", "keypoints")
    z_ok = rest_torso_length_m() / l_torso[ok]
    t = np.arange(len(uv_px))
    z = np.interp(t, t[ok], z_ok)
    return np.concatenate([xn * z[:, None, None], np.broadcast_to(z[:, None, None], xn.shape[:2] + (1,))], -1)


def to_estimates(kp: np.ndarray, convention: str, fps: float | None, width: int | None, height: int | None,
                 intrinsics: Sequence[float] | np.ndarray | None = None, joints3d: Path | str | None = None,
                 path: Path | str = "<keypoints>", unit: str | None = None) -> KinematicEstimates:
    if fps is None:
        raise InputError(path, "this format stores no frame rate.", "pass --fps (the video's frames per second).", "fps")
    w, h = common.image_size(width, height, path)
    K_px = common.resolve_intrinsics(intrinsics, w, h, path)
    uv, conf = kp[..., :2], kp[..., 2]
    if joints3d is not None:
        j3 = common.numeric(_first_array(joints3d), joints3d, "joints3d", ndim=3, last=(3,))
        if j3.shape[:2] != kp.shape[:2]:
            raise InputError(joints3d, f"expected shape {kp.shape[:2] + (3,)} to match the 2D keypoints, found {j3.shape}.",
                             f"store (T, K, 3) 3D joints in the {convention} order, camera frame.", "joints3d")
        scale, _ = common.length_scale(j3, joints3d, unit)
        j3 = j3 * scale
    else:
        j3 = lift_weak_perspective(uv, conf, convention, K_px, path)
    return KinematicEstimates(fps=float(fps), image_size=(w, h), intrinsics=K_px, convention=convention,
                              keypoints_2d=uv, confidence_2d=conf, joints_3d=j3)


def _first_array(path):
    raw = common.load_arrays(path)
    for key in ("joints_3d", "joints3d", "positions_3d", "arr_0"):
        if key in raw:
            return raw[key]
    raise InputError(path, f"has none of the keys joints_3d, joints3d, positions_3d, arr_0; found {sorted(raw)}.",
                     "save the 3D joints with np.save (a .npy) or under one of those keys.", "joints3d")


def load_openpose(folder: Path | str, fps: float | None, width: int | None, height: int | None,
                  intrinsics: Sequence[float] | np.ndarray | None = None, joints3d: Path | str | None = None,
                  unit: str | None = None) -> KinematicEstimates:
    return to_estimates(read_openpose_folder(folder), "body25", fps, width, height, intrinsics, joints3d, folder, unit)


def load_coco17(path: Path | str, fps: float | None, width: int | None, height: int | None,
                intrinsics: Sequence[float] | np.ndarray | None = None, joints3d: Path | str | None = None,
                unit: str | None = None) -> KinematicEstimates:
    return to_estimates(read_coco17_json(path), "coco17", fps, width, height, intrinsics, joints3d, path, unit)
