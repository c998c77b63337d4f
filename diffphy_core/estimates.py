"""KinematicEstimates: the one input format (a validated .npz), its fields, units and checks.

Every importer produces this; everything downstream consumes it. See README "Formats".
"""
from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

import numpy as np

from . import camera, skeleton
from .errors import InputError

FORMAT_VERSION = 1

#: field -> (shape description, dtype kind, unit/frame) — also the README table's source
FIELDS = {
    "fps": ("()", "float", "frames per second of the video"),
    "image_size": ("(2,)", "int", "width, height in pixels"),
    "intrinsics": ("(4,)", "float", "fx, fy, cx, cy in pixels; optional (default: f = max(w, h), centre)"),
    "convention": ("()", "str", "keypoint convention: one of " + ", ".join(skeleton.CONVENTION_NAMES)),
    "keypoints_2d": ("(T, K, 2)", "float", "pixels, x right, y down; NaN = not detected"),
    "confidence_2d": ("(T, K)", "float", "0..1; 0 = not detected"),
    "joints_3d": ("(T, K, 3)", "float", "metres, camera frame (x right, y down, z forward)"),
    "joint_rotations": ("(T, 16, 4)", "float", "optional; local joint quaternions w-x-y-z on our skeleton"),
    "subject_height_m": ("()", "float", "optional; metres"),
    "subject_mass_kg": ("()", "float", "optional; kilograms"),
    "bad_frames": ("(T,)", "bool", "optional; frames excluded from the image and pose losses"),
}
REQUIRED = ("fps", "image_size", "convention", "keypoints_2d", "confidence_2d", "joints_3d")


@dataclasses.dataclass
class KinematicEstimates:
    """Per-frame output of a kinematic pose estimator, in one camera's frame.

    K keypoints in `convention` (skeleton.CONVENTION_NAMES). 3D joints are in the camera frame in
    metres; 2D keypoints in pixels. NaN marks a keypoint that was not detected.
    """

    fps: float
    image_size: tuple[int, int]
    intrinsics: np.ndarray  # (4,) fx fy cx cy, px
    convention: str
    keypoints_2d: np.ndarray  # (T, K, 2) px
    confidence_2d: np.ndarray  # (T, K) in [0, 1]
    joints_3d: np.ndarray  # (T, K, 3) m, camera frame
    joint_rotations: np.ndarray | None = None  # (T, 16, 4) wxyz
    subject_height_m: float | None = None
    subject_mass_kg: float | None = None
    bad_frames: np.ndarray | None = None  # (T,) bool
    # the file these came from, for messages about them (not saved)
    source: str | None = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def n_frames(self) -> int:
        return int(self.keypoints_2d.shape[0])

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        return skeleton.CONVENTION_NAMES[self.convention]

    def bad_mask(self) -> np.ndarray:
        """(T,) bool: user-marked bad frames plus frames with no detection at all."""
        bad = np.zeros(self.n_frames, bool) if self.bad_frames is None else self.bad_frames.copy()
        return bad | (self.confidence_2d.max(1) <= 0)

    def landmarks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """3D landmarks (T, 22, 3) camera frame, 2D (T, 22, 2) px, confidences (T, 22)."""
        lm3, c3 = skeleton.to_landmarks(self.joints_3d, self.confidence_2d, self.convention)
        lm2, c2 = skeleton.to_landmarks(self.keypoints_2d, self.confidence_2d, self.convention)
        return lm3, lm2, np.minimum(c2, np.where(np.isfinite(lm3).all(-1), 1.0, 0.0))

    def slice(self, start: int, stop: int) -> "KinematicEstimates":
        def cut(a):
            return None if a is None else a[start:stop]

        return dataclasses.replace(
            self, keypoints_2d=self.keypoints_2d[start:stop], confidence_2d=self.confidence_2d[start:stop],
            joints_3d=self.joints_3d[start:stop], joint_rotations=cut(self.joint_rotations),
            bad_frames=cut(self.bad_frames))

    def to_npz_dict(self) -> dict:
        d = {
            "format_version": np.int64(FORMAT_VERSION), "fps": np.float64(self.fps),
            "image_size": np.asarray(self.image_size, np.int64),
            "intrinsics": np.asarray(self.intrinsics, np.float64),
            "convention": np.str_(self.convention),
            "keypoints_2d": np.asarray(self.keypoints_2d, np.float64),
            "confidence_2d": np.asarray(self.confidence_2d, np.float64),
            "joints_3d": np.asarray(self.joints_3d, np.float64),
        }
        if self.joint_rotations is not None:
            d["joint_rotations"] = np.asarray(self.joint_rotations, np.float64)
        if self.subject_height_m is not None:
            d["subject_height_m"] = np.float64(self.subject_height_m)
        if self.subject_mass_kg is not None:
            d["subject_mass_kg"] = np.float64(self.subject_mass_kg)
        if self.bad_frames is not None:
            d["bad_frames"] = np.asarray(self.bad_frames, bool)
        return d


def save(est: KinematicEstimates, path: Path | str) -> None:
    """Write atomically (temp file + rename) so a crash never leaves half a file."""
    path = Path(path)
    validate(est, path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **est.to_npz_dict())
    os.replace(tmp, path)


def load(path: Path | str, n_video_frames: int | None = None) -> KinematicEstimates:
    """Load and validate an estimates .npz. Raises InputError naming the field and the fix."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found.", "check the path.")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04":
        # np.load takes any non-zip, non-.npy file for a pickle, which would blame the wrong thing
        what = "empty" if not head else f"not a .npz (zip) archive; it starts with {head!r}"
        raise InputError(path, f"is {what}.",
                         "pass a KinematicEstimates .npz, or convert with `diffphy import FORMAT ...`.")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise InputError(path, "contains pickled Python objects, which we never load from an estimates file.",
                             "save plain arrays (np.savez with numeric/str arrays).") from None
        raise InputError(path, f"is not a readable .npz archive ({e}).",
                         "pass a KinematicEstimates .npz, or convert with `diffphy import FORMAT ...`.") from None
    except Exception as e:  # zipfile.BadZipFile, OSError, EOFError, ...
        raise InputError(path, f"is not a readable .npz archive ({type(e).__name__}: {e}).",
                         "pass a KinematicEstimates .npz, or convert with `diffphy import FORMAT ...`.") from None
    return from_dict(raw, path, n_video_frames)


def _scalar(raw, key, path, kind=float):
    a = np.asarray(raw[key])
    if a.size != 1:
        raise InputError(path, f"expected a single number, found shape {a.shape}.", f"store '{key}' as a scalar.", key)
    try:
        v = kind(a.reshape(()).item())
    except (TypeError, ValueError):
        raise InputError(path, f"expected a number, found {a.dtype}.", f"store '{key}' as a number.", key) from None
    return v


def _float_array(raw, key, path):
    """raw[key] as float64; a non-numeric dtype (strings, objects, complex) is the user's error."""
    a = np.asarray(raw[key])
    if a.dtype.kind not in "biuf":
        raise InputError(path, f"expected numbers, found dtype {a.dtype}.", f"store '{key}' as a numeric array.", key)
    return a.astype(np.float64)


def from_dict(raw: dict, path: Path | str = "<estimates>", n_video_frames: int | None = None) -> KinematicEstimates:
    missing = [k for k in REQUIRED if k not in raw]
    if missing:
        raise InputError(path, f"missing required key(s) {missing}; found {sorted(raw)}.",
                         "write the file with diffphy_core.estimates.save or `diffphy import FORMAT ...`.",
                         missing[0])
    conv = str(np.asarray(raw["convention"]).reshape(()).item()) if np.asarray(raw["convention"]).size == 1 else None
    if conv not in skeleton.CONVENTION_NAMES:
        raise InputError(path, f"unknown keypoint convention {conv!r}.",
                         f"use one of {sorted(skeleton.CONVENTION_NAMES)}.", "convention")
    fps = _scalar(raw, "fps", path)
    size = _float_array(raw, "image_size", path).reshape(-1)
    if size.shape != (2,) or not np.all(np.isfinite(size.astype(float))) or np.any(size <= 0):
        raise InputError(path, f"expected (2,) positive width, height in pixels, found {size!r}.",
                         "store image_size = [width, height].", "image_size")
    w, h = int(size[0]), int(size[1])
    est = KinematicEstimates(
        fps=fps, image_size=(w, h),
        intrinsics=_float_array(raw, "intrinsics", path).reshape(-1) if "intrinsics" in raw
        else camera.default_intrinsics(w, h),
        convention=conv,
        keypoints_2d=_float_array(raw, "keypoints_2d", path),
        confidence_2d=_float_array(raw, "confidence_2d", path),
        joints_3d=_float_array(raw, "joints_3d", path),
        joint_rotations=_float_array(raw, "joint_rotations", path) if "joint_rotations" in raw else None,
        subject_height_m=_scalar(raw, "subject_height_m", path) if "subject_height_m" in raw else None,
        subject_mass_kg=_scalar(raw, "subject_mass_kg", path) if "subject_mass_kg" in raw else None,
        bad_frames=np.asarray(raw["bad_frames"]).astype(bool) if "bad_frames" in raw else None,
        source=None if str(path) == "<estimates>" else str(path),
    )
    validate(est, path, n_video_frames)
    # NaN keypoints mean "not detected": confidence 0, never a crash downstream
    undetected = ~np.isfinite(est.keypoints_2d).all(-1) | ~np.isfinite(est.confidence_2d)
    est.confidence_2d = np.where(undetected, 0.0, est.confidence_2d)
    return est


def validate(est: KinematicEstimates, path: Path | str = "<estimates>", n_video_frames: int | None = None) -> None:
    """Check shapes, units and values; raise InputError with the field and the fix."""
    K = len(skeleton.CONVENTION_NAMES[est.convention])
    if not (np.isfinite(est.fps) and 1.0 <= est.fps <= 1000.0):
        raise InputError(path, f"fps must be between 1 and 1000, found {est.fps}.", "store the video's frame rate.", "fps")
    if est.intrinsics.shape != (4,) or not np.all(np.isfinite(est.intrinsics)) or np.any(est.intrinsics[:2] <= 0):
        raise InputError(path, f"expected (4,) finite fx, fy, cx, cy in pixels with positive focal lengths, found {est.intrinsics!r}.",
                         "store intrinsics = [fx, fy, cx, cy] in pixels, or omit the key to use the default.", "intrinsics")
    kp = est.keypoints_2d
    if kp.ndim != 3 or kp.shape[1:] != (K, 2):
        raise InputError(path, f"expected shape (T, {K}, 2) for convention {est.convention}, found {kp.shape}.",
                         "store pixel coordinates per frame and keypoint.", "keypoints_2d")
    T = kp.shape[0]
    if T < 2:
        raise InputError(path, f"needs at least 2 frames, found {T}.", "pass a longer clip.", "keypoints_2d")
    for name, a, shape in (("confidence_2d", est.confidence_2d, (T, K)), ("joints_3d", est.joints_3d, (T, K, 3))):
        if a.shape != shape:
            raise InputError(path, f"expected shape {shape}, found {a.shape}.",
                             "give every frame and keypoint a value (NaN if not detected).", name)
    if np.any(np.isinf(kp)) or np.any(np.isinf(est.joints_3d)):
        raise InputError(path, "contains infinite values.", "mark undetected keypoints with NaN, not inf.",
                         "keypoints_2d" if np.any(np.isinf(kp)) else "joints_3d")
    if np.any(np.isinf(est.confidence_2d)):
        raise InputError(path, "contains infinite confidences.", "store confidences in [0, 1] (0 or NaN = not detected).",
                         "confidence_2d")
    c = est.confidence_2d[np.isfinite(est.confidence_2d)]
    if c.size and (c.min() < 0 or c.max() > 1.0 + 1e-6):
        raise InputError(path, f"confidences must lie in [0, 1], found [{c.min():.3g}, {c.max():.3g}].",
                         "rescale the detector's scores to 0..1.", "confidence_2d")
    detected = np.isfinite(kp).all(-1) & (np.nan_to_num(est.confidence_2d) > 0)
    if not detected.any():
        raise InputError(path, "no keypoint is detected in any frame (all NaN or confidence 0).",
                         "check that the estimator found the person; re-run detection.", "confidence_2d")
    j = est.joints_3d[np.isfinite(est.joints_3d).all(-1)]
    if not j.size:
        # without any 3D joint the IK has nothing to fit: the body would stand still at the
        # origin and a long reconstruction would run on it
        raise InputError(path, "no 3D joint is finite in any frame (joints_3d is all NaN).",
                         "give 3D joints in camera-frame metres, or convert 2D-only keypoints with "
                         "`diffphy import openpose/coco17`, which lifts them to 3D.", "joints_3d")
    if j.size:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN (dropped) frames are expected
            spread = np.nanmedian(np.linalg.norm(est.joints_3d - np.nanmean(est.joints_3d, 1, keepdims=True), axis=-1))
        if spread > 5.0:
            raise InputError(path, f"joints look like millimetres or centimetres, not metres (median distance to the body centre {spread:.1f}).",
                             "divide joints_3d by 1000 (mm) or 100 (cm).", "joints_3d")
        if np.nanmedian(est.joints_3d[..., 2]) <= 0:
            raise InputError(path, "the body is behind the camera (median depth z <= 0).",
                             "joints_3d must be in the camera frame: x right, y down, z forward, in metres.", "joints_3d")
    if est.joint_rotations is not None:
        if est.joint_rotations.shape != (T, skeleton.N_JOINTS, 4):
            raise InputError(path, f"expected shape ({T}, {skeleton.N_JOINTS}, 4), found {est.joint_rotations.shape}.",
                             "store local joint quaternions w-x-y-z on our skeleton, or omit the key.", "joint_rotations")
        n = np.linalg.norm(est.joint_rotations, axis=-1)
        if not np.all(np.isfinite(n)) or np.any(np.abs(n - 1) > 1e-3):
            raise InputError(path, "quaternions must be finite and unit length.", "normalise them, or omit the key.", "joint_rotations")
    if est.subject_height_m is not None and not (0.5 <= est.subject_height_m <= 2.5):
        raise InputError(path, f"height must be in metres between 0.5 and 2.5, found {est.subject_height_m}.",
                         "give the height in metres (e.g. 1.75).", "subject_height_m")
    if est.subject_mass_kg is not None and not (10 <= est.subject_mass_kg <= 300):
        raise InputError(path, f"mass must be in kilograms between 10 and 300, found {est.subject_mass_kg}.",
                         "give the mass in kilograms (e.g. 70).", "subject_mass_kg")
    if est.bad_frames is not None and est.bad_frames.shape != (T,):
        raise InputError(path, f"expected shape ({T},), found {est.bad_frames.shape}.", "one flag per frame.", "bad_frames")
    if n_video_frames is not None and abs(n_video_frames - T) > 1:
        raise InputError(path, f"has {T} frames but the video has {n_video_frames}.",
                         "use the estimates made from this video, or trim one of them.", "keypoints_2d")
