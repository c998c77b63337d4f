"""The synthetic ground truth: a procedural motion (keyframed pelvis, feet and upper body, legs by
analytic IK) read from static/demo_motion.json, the virtual camera that films it, and the perfect
estimates (keypoints of a convention) that camera would see.

Units: metres, seconds, radians, pixels. World: z up, ground at z = 0, the demo person faces +x.
Camera frame: OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.interpolate import PchipInterpolator

from .. import body as body_mod
from .. import camera, quat, skeleton
from ..errors import InputError
from ..estimates import KinematicEstimates
from ..skeleton import split_qpos

DEFAULT_MOTION_PATH = Path(__file__).resolve().parents[2] / "static" / "demo_motion.json"

_UPPER_JOINTS = ("spine1", "spine2", "spine3", "neck", "l_shoulder", "l_elbow", "l_wrist",
                 "r_shoulder", "r_elbow", "r_wrist")
_FEET = ("l_ankle", "r_ankle")


# ---------------------------------------------------------------- motion description
@dataclasses.dataclass
class Track:
    """Keyframed channels: times (K,) s and values (K, C); PCHIP-interpolated, held outside."""

    t_s: np.ndarray
    values: np.ndarray

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.clip(t_s, self.t_s[0], self.t_s[-1])
        if len(self.t_s) == 1:
            return np.repeat(self.values[:1], len(t), 0)
        return PchipInterpolator(self.t_s, self.values, axis=0)(t)


@dataclasses.dataclass
class Wave:
    """A sine added to one rotation-vector component of a joint, faded in and out (sin² window)."""

    joint: str
    component: int
    amplitude_rad: float
    frequency_hz: float
    t_start: float
    t_end: float

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        span = max(self.t_end - self.t_start, 1e-9)
        u = np.clip((t_s - self.t_start) / span, 0.0, 1.0)
        # the window reaches full amplitude within 0.15 s of each end so the wave starts gently
        ramp = min(0.15 / span, 0.5)
        env = np.minimum(np.minimum(u, 1 - u) / ramp, 1.0)
        env = np.sin(0.5 * np.pi * env) ** 2
        return self.amplitude_rad * env * np.sin(2 * np.pi * self.frequency_hz * (t_s - self.t_start))


@dataclasses.dataclass
class MotionSpec:
    """The demo generator's inputs (static/demo_motion.json)."""

    fps: float
    duration_s: float
    height_m: float
    mass_kg: float
    camera: dict
    pelvis: dict[str, Track]  # x, y, drop, roll, pitch, yaw
    feet: dict[str, dict[str, Track]]  # l_ankle / r_ankle -> x, y, lift, yaw
    joints: dict[str, Track]  # upper-body joint -> rotation vector track (C = 3)
    waves: list[Wave]
    source: str = "<motion>"


def _track(raw: dict, channels, path, where: str) -> dict[str, Track]:
    try:
        t = np.asarray(raw["t"], np.float64)
    except KeyError:
        raise InputError(path, f"track '{where}' has no key times 't'.", "add 't': [times in seconds].", f"{where}.t") from None
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(path, f"key times of '{where}' must be a non-empty, strictly increasing list of seconds.",
                         "sort the key times and remove duplicates.", f"{where}.t")
    out = {}
    for ch in channels:
        if ch not in raw:
            raise InputError(path, f"track '{where}' lacks channel '{ch}'.", f"add '{ch}' with one value per key time.", f"{where}.{ch}")
        v = np.asarray(raw[ch], np.float64)
        if v.shape[0] != t.size or not np.all(np.isfinite(v)):
            raise InputError(path, f"'{where}.{ch}' needs {t.size} finite values (one per key time), found shape {v.shape}.",
                             "give one value per key time.", f"{where}.{ch}")
        out[ch] = Track(t, v if v.ndim == 2 else v[:, None])
    return out


def load_motion(path: Path | str | None = None) -> MotionSpec:
    """Read and check a motion description (default: static/demo_motion.json)."""
    path = Path(path) if path is not None else DEFAULT_MOTION_PATH
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "motion file not found.", "pass an existing JSON file (see static/demo_motion.json).") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"is not valid JSON ({e}).", "fix the JSON syntax.") from None
    for key in ("fps", "duration_s", "subject", "camera", "pelvis", "feet", "joints"):
        if key not in raw:
            raise InputError(path, f"missing key '{key}'.", "start from static/demo_motion.json.", key)
    pelvis = _track(raw["pelvis"], ("x", "y", "drop", "roll", "pitch", "yaw"), path, "pelvis")
    feet = {}
    for f in _FEET:
        if f not in raw["feet"]:
            raise InputError(path, f"no track for foot '{f}'.", f"add feet.{f} with t, x, y, lift, yaw.", f"feet.{f}")
        feet[f] = _track(raw["feet"][f], ("x", "y", "lift", "yaw"), path, f"feet.{f}")
        if np.any(feet[f]["lift"].values < 0):
            raise InputError(path, "foot lift must be >= 0 (the sole may not go below the ground).",
                             "use 0 for a planted foot.", f"feet.{f}.lift")
    joints = {}
    for j, tr in raw["joints"].items():
        if j not in _UPPER_JOINTS:
            raise InputError(path, f"unknown or IK-driven joint '{j}'.", f"use one of {list(_UPPER_JOINTS)}; legs follow the feet.", f"joints.{j}")
        joints[j] = _track(tr, ("rotvec",), path, f"joints.{j}")["rotvec"]
        if joints[j].values.shape[1] != 3:
            raise InputError(path, "rotation vectors need 3 components.", "write [x, y, z] per key.", f"joints.{j}.rotvec")
    waves = []
    for i, w in enumerate(raw.get("waves", [])):
        try:
            wave = Wave(str(w["joint"]), int(w["component"]), float(w["amplitude_rad"]), float(w["frequency_hz"]),
                        float(w["t_start"]), float(w["t_end"]))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"wave {i} is incomplete ({e}).",
                             "give joint, component, amplitude_rad, frequency_hz, t_start, t_end.", f"waves[{i}]") from None
        if wave.joint not in _UPPER_JOINTS or wave.component not in (0, 1, 2):
            raise InputError(path, f"wave {i} names joint {wave.joint!r} component {wave.component}.",
                             f"use an upper-body joint {list(_UPPER_JOINTS)} and component 0, 1 or 2.", f"waves[{i}]")
        waves.append(wave)
    fps, dur = float(raw["fps"]), float(raw["duration_s"])
    if not (1 <= fps <= 240 and 0.1 <= dur <= 600):
        raise InputError(path, f"fps {fps} / duration {dur} s out of range.", "use 1..240 fps and 0.1..600 s.", "fps")
    subj = raw["subject"]
    return MotionSpec(fps=fps, duration_s=dur, height_m=float(subj.get("height_m", skeleton.DEFAULT_HEIGHT_M)),
                      mass_kg=float(subj.get("mass_kg", skeleton.DEFAULT_MASS_KG)), camera=dict(raw["camera"]),
                      pelvis=pelvis, feet=feet, joints=joints, waves=waves, source=str(path))


# ---------------------------------------------------------------- leg IK
def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(np.shape(a) + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1], m[..., 2, 2] = c, -s, s, c, 1.0
    return m


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ankle_height_m(shape: body_mod.BodyShape) -> float:
    """Height of the ankle joint above the ground when the foot stands flat (sole touching z = 0)."""
    gi = np.flatnonzero(shape.capsule_body == skeleton.BODIES.index("l_ankle"))
    low = np.minimum(shape.capsule_fromto_m[gi, 2], shape.capsule_fromto_m[gi, 5]) - shape.capsule_radius_m[gi]
    return float(-low.min())


def two_bone_leg_ik(hip_m: np.ndarray, hip_R: np.ndarray, ankle_m: np.ndarray, foot_R: np.ndarray, thigh_m: float,
                    shin_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Analytic two-bone IK of one leg.

    hip_m (T, 3) hip-joint positions and hip_R (T, 3, 3) the pelvis rotation (the hip's parent);
    ankle_m (T, 3) target ankle positions and foot_R (T, 3, 3) the foot's world rotation (flat
    foot: a yaw). The knee bends in the plane through hip, ankle and the foot's forward direction,
    so it points where the toes point. Returns local rotation matrices (T, 3, 3) of hip, knee and
    ankle, and the reach ratio |ankle - hip| / (thigh + shin) (> 1: target out of reach).
    """
    v = ankle_m - hip_m
    d = np.linalg.norm(v, axis=-1)
    reach = d / (thigh_m + shin_m)
    u = v / d[:, None]
    dd = np.minimum(d, (thigh_m + shin_m) * (1 - 1e-9))
    cos_a = np.clip((thigh_m ** 2 + dd ** 2 - shin_m ** 2) / (2 * thigh_m * dd), -1.0, 1.0)
    sin_a = np.sqrt(1 - cos_a ** 2)
    fwd = foot_R[:, :, 0]
    n = _unit(fwd - np.sum(fwd * u, -1, keepdims=True) * u)
    thigh_dir = cos_a[:, None] * u + sin_a[:, None] * n
    knee = hip_m + thigh_m * thigh_dir
    shin_dir = _unit(ankle_m - knee)
    # thigh frame: -z along the thigh, x towards the knee's forward side, in the leg's plane
    zt = -thigh_dir
    xt = _unit(n - np.sum(n * zt, -1, keepdims=True) * zt)
    yt = np.cross(zt, xt)
    R_thigh = np.stack([xt, yt, zt], -1)
    zs = -shin_dir
    xs = np.cross(yt, zs)
    R_shin = np.stack([xs, yt, zs], -1)
    hip_local = np.swapaxes(hip_R, -1, -2) @ R_thigh
    knee_local = np.swapaxes(R_thigh, -1, -2) @ R_shin
    ankle_local = np.swapaxes(R_shin, -1, -2) @ foot_R
    return hip_local, knee_local, ankle_local, reach


def motion_qpos(spec: MotionSpec, shape: body_mod.BodyShape, seconds: float | None = None) -> np.ndarray:
    """Ground-truth poses (T, 71) in the world frame (result.py layout) at spec.fps.

    The pelvis and upper body follow their keyframes; each leg is solved analytically so the foot
    sits exactly at its keyframed place, flat, with its sole on z = 0 while its lift is 0.
    """
    dur = spec.duration_s if seconds is None else float(seconds)
    T = max(2, int(round(dur * spec.fps)))
    t = np.arange(T) / spec.fps
    P = {k: tr(t)[:, 0] for k, tr in spec.pelvis.items()}
    root_pos = np.stack([P["x"], P["y"], shape.standing_root_height_m - P["drop"]], -1)
    q_root = quat.mul(quat.exp(np.stack([0 * t, 0 * t, P["yaw"]], -1)),
                      quat.mul(quat.exp(np.stack([0 * t, P["pitch"], 0 * t], -1)),
                               quat.exp(np.stack([P["roll"], 0 * t, 0 * t], -1))))
    R_root = quat.to_matrix(q_root)
    rotvec = {j: np.zeros((T, 3)) for j in skeleton.JOINTS}
    for j, tr in spec.joints.items():
        rotvec[j] = tr(t)
    for w in spec.waves:
        rotvec[w.joint][:, w.component] += w(t)
    jq = np.stack([quat.exp(rotvec[j]) for j in skeleton.JOINTS], 1)
    h_ankle = ankle_height_m(shape)
    for side in ("l", "r"):
        F = {k: tr(t)[:, 0] for k, tr in spec.feet[f"{side}_ankle"].items()}
        ankle = np.stack([F["x"], F["y"], h_ankle + F["lift"]], -1)
        foot_R = _rot_z(F["yaw"])
        hi, ki, ai = (skeleton.BODIES.index(f"{side}_{b}") for b in ("hip", "knee", "ankle"))
        hip = root_pos + np.einsum("tij,j->ti", R_root, shape.offsets_m[hi])
        hl, kl, al, reach = two_bone_leg_ik(hip, R_root, ankle, foot_R, float(np.linalg.norm(shape.offsets_m[ki])),
                                            float(np.linalg.norm(shape.offsets_m[ai])))
        if np.any(reach > 1.0):
            i = int(np.argmax(reach))
            raise InputError(spec.source, f"the {side} foot is out of the leg's reach at t = {t[i]:.2f} s "
                             f"(hip-ankle distance {reach[i]:.3f} x leg length).",
                             "lower the pelvis (larger drop) or bring the foot closer to the hip.", "pelvis.drop")
        for name, m in (("hip", hl), ("knee", kl), ("ankle", al)):
            jq[:, skeleton.JOINTS.index(f"{side}_{name}")] = quat.from_matrix(m)
    q = np.concatenate([root_pos, quat.continuous(q_root), quat.continuous(jq).reshape(T, -1)], -1)
    return q


def demo_body(spec: MotionSpec) -> body_mod.BodyShape:
    return body_mod.make_body(spec.height_m, spec.mass_kg)


# ---------------------------------------------------------------- virtual camera
def look_at(position_m: Sequence[float] | np.ndarray, target_m: Sequence[float] | np.ndarray) -> np.ndarray:
    """world_from_camera (4, 4) of a camera at `position_m` looking at `target_m`, image upright
    (camera x right, y down, z forward; world z up)."""
    eye = np.asarray(position_m, np.float64)
    f = _unit(np.asarray(target_m, np.float64) - eye)
    right = _unit(np.cross(f, [0.0, 0.0, 1.0]))
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], -1)
    T[:3, 3] = eye
    return T


def demo_camera(spec: MotionSpec) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(world_from_camera (4, 4), intrinsics (4,) fx fy cx cy px, image_size (w, h) px)."""
    c = spec.camera
    w, h = (int(v) for v in c["image_size_px"])
    f = float(c["focal_px"])
    return look_at(c["position_m"], c["look_at_m"]), np.array([f, f, w / 2.0, h / 2.0]), (w, h)


# ---------------------------------------------------------------- keypoints of a convention
#: keypoints that are not one of our landmarks: (body, offset at default size in the body frame,
#: segment whose scale applies). Head points sit on the head capsule (centre 0.15 above the neck,
#: radius 0.10); ears average to the 'head' landmark, as the coco17/blazepose33 maps assume. Hand
#: points: arms hang with palms facing the thighs, thumb forwards.
_EXTRA_POINTS: dict[str, tuple[str, tuple[float, float, float], str]] = {
    "left_eye_inner": ("neck", (0.090, 0.015, 0.175), "head"), "left_eye": ("neck", (0.088, 0.032, 0.175), "head"),
    "left_eye_outer": ("neck", (0.082, 0.048, 0.175), "head"), "right_eye_inner": ("neck", (0.090, -0.015, 0.175), "head"),
    "right_eye": ("neck", (0.088, -0.032, 0.175), "head"), "right_eye_outer": ("neck", (0.082, -0.048, 0.175), "head"),
    "left_ear": ("neck", (0.01, 0.075, 0.15), "head"), "right_ear": ("neck", (0.01, -0.075, 0.15), "head"),
    "mouth_left": ("neck", (0.088, 0.022, 0.115), "head"), "mouth_right": ("neck", (0.088, -0.022, 0.115), "head"),
    "left_pinky": ("l_wrist", (-0.025, 0.0, -0.085), "hand"), "right_pinky": ("r_wrist", (-0.025, 0.0, -0.085), "hand"),
    "left_index": ("l_wrist", (0.03, 0.0, -0.095), "hand"), "right_index": ("r_wrist", (0.03, 0.0, -0.095), "hand"),
    "left_thumb": ("l_wrist", (0.04, 0.0, -0.05), "hand"), "right_thumb": ("r_wrist", (0.04, 0.0, -0.05), "hand"),
}
#: conventions whose keypoints make_demo can generate exactly from a pose
SYNTH_CONVENTIONS = ("blazepose33", "coco17", "diffphy22")


def keypoint_table(shape: body_mod.BodyShape, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """(body index (K,), offset in that body's frame (K, 3) m) of each keypoint of `convention`.

    A keypoint that maps alone onto one of our landmarks takes that landmark's place; the others
    (eyes, ears, mouth, fingers) come from _EXTRA_POINTS on the head and hands.
    """
    if convention not in SYNTH_CONVENTIONS:
        raise ValueError(f"synthetic keypoints exist for {SYNTH_CONVENTIONS}, not {convention!r}")
    single = {src[0]: lm for lm, src in skeleton.CONVENTION_MAPS[convention].items() if len(src) == 1}
    bodies, offsets = [], []
    for name in skeleton.CONVENTION_NAMES[convention]:
        if name in single:
            li = skeleton.LANDMARKS.index(single[name])
            bodies.append(int(skeleton.LANDMARK_BODY_INDEX[li]))
            offsets.append(shape.landmark_offsets_m[li])
        elif name in _EXTRA_POINTS:
            b, off, seg = _EXTRA_POINTS[name]
            bodies.append(skeleton.BODIES.index(b))
            offsets.append(np.asarray(off) * shape.segment_scale.get(seg, shape.height_m / skeleton.DEFAULT_HEIGHT_M))
        elif name in ("left_hip", "right_hip"):
            li = skeleton.LANDMARKS.index("l_hip" if name == "left_hip" else "r_hip")
            bodies.append(int(skeleton.LANDMARK_BODY_INDEX[li]))
            offsets.append(shape.landmark_offsets_m[li])
        else:
            raise ValueError(f"no synthetic definition for keypoint {name!r} of {convention}")
    return np.array(bodies), np.array(offsets)


def keypoints_world(shape: body_mod.BodyShape, qpos: np.ndarray, convention: str) -> np.ndarray:
    """(T, K, 3) world positions (m) of a convention's keypoints for poses qpos (T, 71)."""
    bi, off = keypoint_table(shape, convention)
    bp, bq, _ = body_mod.forward_kinematics(shape, *split_qpos(qpos))
    return bp[:, bi] + quat.rotate(bq[:, bi], off)


def clean_estimates(shape: body_mod.BodyShape, qpos: np.ndarray, world_from_camera: np.ndarray,
                    intrinsics: np.ndarray, image_size: tuple[int, int], fps: float,
                    convention: str = "blazepose33", with_rotations: bool = False) -> KinematicEstimates:
    """Perfect estimates of poses qpos (T, 71) (world) as the camera sees them: 3D keypoints in the
    camera frame (m), their exact projections (px), confidence 1."""
    kw = keypoints_world(shape, qpos, convention)
    kc = camera.transform_points(camera.invert_transform(world_from_camera), kw)
    kp2 = camera.project(kc, intrinsics)
    T, K = kc.shape[:2]
    return KinematicEstimates(
        fps=float(fps), image_size=(int(image_size[0]), int(image_size[1])), intrinsics=np.asarray(intrinsics, np.float64),
        convention=convention, keypoints_2d=kp2, confidence_2d=np.ones((T, K)), joints_3d=kc,
        joint_rotations=split_qpos(qpos)[2].copy() if with_rotations else None,
        subject_height_m=float(shape.height_m), subject_mass_kg=float(shape.mass_kg))
