"""MediaPipe Pose (BlazePose, 33 landmarks): raw video -> KinematicEstimates, and the `mediapipe-npz`
importer for files holding MediaPipe's raw arrays. MediaPipe itself runs in an environment of its
own (mediapipe_env: it needs numpy<2, jax needs numpy>=2); this module only converts its arrays.

Convention "blazepose33": the 33 landmarks keep MediaPipe's order and names
(skeleton.BLAZEPOSE33). How they reach our landmarks (skeleton.CONVENTION_MAPS["blazepose33"]):

| BlazePose keypoint(s)                 | our landmark        |
|---------------------------------------|---------------------|
| left_hip + right_hip (mean)           | pelvis              |
| left_/right_hip, _knee, _ankle        | l_/r_hip, knee, ankle |
| left_/right_heel                      | l_/r_heel           |
| left_/right_foot_index                | l_/r_toe            |
| left_/right_shoulder, _elbow, _wrist  | l_/r_shoulder, elbow, wrist |
| nose                                  | nose                |
| left_ear + right_ear (mean)           | head                |
| (eyes, mouth, pinky, index, thumb)    | not used            |

2D: image landmarks in pixels (MediaPipe's normalised x, y times width, height); confidence = the
landmark's `visibility`. 3D: MediaPipe's world landmarks are metric (metres) and hip-centred. Their
axes, checked against the 2D projection of the Pose2Sim reference output
(../shared/data/keypoints/pose2sim_singleperson_cam01_mediapipe_pose.npz with the Qualisys
intrinsics): they are already the camera's OpenCV axes: x right, y down, z away from the camera
(the nose has negative z when the person faces the camera). Solving for a translation with axes as
given reprojects with a median error of 12 px and puts the body 3.3 m in front of the camera; any
sign flip either puts it behind the camera or raises the error to 29-490 px.

The global translation t of each frame is not assumed: it is the least-squares solution of the
linearised reprojection of (world landmark + t) onto the 2D landmarks, weighted by visibility
(placement.solve_translation), the way the paper places VIBE's root-relative poses, with its depth
smoothed over 0.6 s (placement.smoothed_translations): per frame it jitters by centimetres and
jumps with every change of the world landmarks' scale (Pose2Sim cam02: 25 cm between neighbouring
frames at 60 fps), which no body does. Frames without a detection get NaN keypoints and confidence 0.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import placement, skeleton
from ..errors import InputError
from ..estimates import KinematicEstimates
from . import common

CONVENTION = "blazepose33"
K = len(skeleton.BLAZEPOSE33)
#: how a video gets estimated (MediaPipe cannot be installed beside jax: see mediapipe_env)
INSTALL_HINT = ("`diffphy estimate VIDEO --out est.npz` installs mediapipe==0.10.21 in its own environment on first "
                "use (or `diffphy estimate --setup` beforehand)")


def from_mediapipe_arrays(keypoints_2d_px: np.ndarray, world_landmarks_3d_m: np.ndarray, fps: float, width: int,
                          height: int, intrinsics: Sequence[float] | np.ndarray | None = None,
                          path: Path | str = "<mediapipe arrays>") -> KinematicEstimates:
    """MediaPipe Pose arrays -> KinematicEstimates (convention blazepose33).

    keypoints_2d_px (T, 33, 4): x px, y px, relative z, visibility (NaN rows: no detection).
    world_landmarks_3d_m (T, 33, 3 or 4): metres, hip-centred, camera-aligned axes (+ visibility).
    intrinsics (4,) fx, fy, cx, cy in px, default camera.default_intrinsics(width, height).
    """
    kp = common.numeric(keypoints_2d_px, path, "keypoints_2d_px", ndim=3)
    wl = common.numeric(world_landmarks_3d_m, path, "world_landmarks_3d_m", ndim=3)
    if kp.shape[1:] != (K, 4):
        raise InputError(path, f"expected shape (T, {K}, 4) (x px, y px, z, visibility), found {kp.shape}.",
                         "store MediaPipe Pose's 33 image landmarks in pixels with visibility.", "keypoints_2d_px")
    if wl.shape[1] != K or wl.shape[2] not in (3, 4) or wl.shape[0] != kp.shape[0]:
        raise InputError(path, f"expected shape ({kp.shape[0]}, {K}, 3 or 4), found {wl.shape}.",
                         "store MediaPipe Pose's 33 world landmarks per frame, same frames as the 2D.",
                         "world_landmarks_3d_m")
    w, h = common.image_size(width, height, path)
    K_px = common.resolve_intrinsics(intrinsics, w, h, path)
    uv = kp[..., :2]
    vis = np.clip(np.nan_to_num(kp[..., 3], nan=0.0), 0.0, 1.0)
    rel = wl[..., :3]
    detected = np.isfinite(uv).all(-1) & np.isfinite(rel).all(-1)
    vis = np.where(detected, vis, 0.0)
    uv = np.where(detected[..., None], uv, np.nan)
    fps = float(np.asarray(fps, np.float64).reshape(-1)[0]) if np.size(fps) else float("nan")
    t = placement.smoothed_translations(rel, uv, vis, K_px, fps)
    joints = rel + t[:, None, :]
    joints[~detected] = np.nan
    return KinematicEstimates(fps=fps, image_size=(w, h), intrinsics=K_px, convention=CONVENTION,
                              keypoints_2d=uv, confidence_2d=vis, joints_3d=joints)


def load_mediapipe_npz(path: Path | str, intrinsics: Sequence[float] | np.ndarray | None = None, fps: float | None = None) -> KinematicEstimates:
    """Importer `mediapipe-npz`: a .npz with keys keypoints_2d_px (T,33,4), world_landmarks_3d_m
    (T,33,4), video_fps, width, height (the layout of ../shared/data/keypoints/*.npz)."""
    raw = common.load_arrays(path)
    need = ("keypoints_2d_px", "world_landmarks_3d_m", "video_fps", "width", "height")
    missing = [k for k in need if k not in raw]
    if fps is not None and "video_fps" in missing:
        missing.remove("video_fps")
    if missing:
        raise InputError(path, f"missing key(s) {missing} for a MediaPipe npz; found {sorted(raw)}.",
                         "save keypoints_2d_px, world_landmarks_3d_m, video_fps, width, height "
                         "(or use the importer for your file's format).", missing[0])
    for key in ("width", "height", "video_fps"):
        if key in raw and (np.asarray(raw[key]).size != 1 or np.asarray(raw[key]).dtype.kind not in "biuf"):
            raise InputError(path, f"expected a single number, found {np.asarray(raw[key]).dtype} {np.asarray(raw[key]).shape}.",
                             f"store '{key}' as a scalar.", key)
    f = float(fps) if fps is not None else float(np.asarray(raw["video_fps"]).reshape(()))
    return from_mediapipe_arrays(raw["keypoints_2d_px"], raw["world_landmarks_3d_m"], f,
                                 int(np.asarray(raw["width"]).reshape(())), int(np.asarray(raw["height"]).reshape(())),
                                 intrinsics, path)


def estimate_video(path: Path | str, intrinsics: Sequence[float] | np.ndarray | None = None, model_complexity: int = 1,
                   progress: Callable[[int, int], None] | None = None,
                   max_frames: int | None = None) -> KinematicEstimates:
    """Run MediaPipe Pose (solutions.pose, video mode) on every frame of a video (or its first
    max_frames), in MediaPipe's own environment (mediapipe_env; created on first use).

    progress(frames_done, n_frames) is called after each frame.
    """
    from .. import video
    from . import mediapipe_env

    path = Path(path)
    info = video.probe(path)
    T = info.n_frames if max_frames is None else max(0, min(info.n_frames, int(max_frames)))
    raw = mediapipe_env.run_worker(path, T, model_complexity, progress)
    n = int(np.asarray(raw.get("n_decoded", len(raw["keypoints_2d_px"]))).reshape(()))
    if n < 2:
        raise InputError(path, f"only {n} frame(s) could be decoded.", "pass a longer or intact video.")
    return from_mediapipe_arrays(raw["keypoints_2d_px"][:n], raw["world_landmarks_3d_m"][:n], info.fps,
                                 info.width, info.height, intrinsics, path)
