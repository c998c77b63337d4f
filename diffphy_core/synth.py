"""Synthetic data: a procedural ground-truth motion, the virtual camera that films it, the
estimator error model that turns clean keypoints into realistic kinematic estimates, and the
`diffphy demo` maker that writes video + estimates + ground truth.

Units: metres, seconds, radians, pixels. World: z up, ground at z = 0, the demo person faces +x.
Camera frame: OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import gaussian_filter1d

from . import body as body_mod
from . import camera, estimates, quat, skeleton
from .errors import InputError
from .estimates import KinematicEstimates
from .skeleton import split_qpos

#: bumped whenever the generator's output changes, so cached demos are regenerated
GENERATOR_VERSION = 1
DEFAULT_MOTION_PATH = Path(__file__).resolve().parents[1] / "static" / "demo_motion.json"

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


def load_motion(path=None) -> MotionSpec:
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


def two_bone_leg_ik(hip_m, hip_R, ankle_m, foot_R, thigh_m: float, shin_m: float):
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
def look_at(position_m, target_m) -> np.ndarray:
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


def demo_camera(spec: MotionSpec):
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


def keypoint_table(shape: body_mod.BodyShape, convention: str):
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


# ---------------------------------------------------------------- estimator error model
@dataclasses.dataclass(frozen=True)
class ErrorParams:
    """How far a monocular kinematic estimator strays from the truth. Defaults are set so the
    demo's errors resemble the paper's kinematic inputs (tens of mm per frame, a few cm of float,
    visible jitter and foot skate). Set a field to 0 to switch that source off; `off()` gives all 0.
    """

    jitter_3d_m: float = 0.012  # iid Gaussian σ per axis of each 3D keypoint, per frame (camera frame)
    jitter_2d_px: float = 2.5  # iid Gaussian σ per axis of each visible 2D keypoint, per frame
    depth_bias_frac: float = 0.02  # σ of the per-clip error of the body's distance, as a fraction of it
    #                                (Gaussian truncated at ±2σ: a person 4 m away is off by <= 16 cm)
    depth_walk_frac_per_sqrt_s: float = 0.02  # random-walk σ of that fraction after 1 s (grows as √t)
    drift_m_per_s: float = 0.03  # constant horizontal drift speed of the whole body, random direction
    float_m: float = 0.03  # σ of a smooth vertical world offset (> 0 floats, < 0 penetrates)
    float_timescale_s: float = 0.6  # correlation time of that offset
    lean_rad: float = 0.04  # σ of a smooth lean about each horizontal axis, pivoting at the feet
    lean_timescale_s: float = 1.0
    skate_m_per_frame: float = 0.004  # σ per frame and axis of the feet's horizontal random walk
    skate_return_per_s: float = 1.5  # rate pulling that walk back to the true feet (Ornstein-Uhlenbeck)
    drop_fraction: float = 0.03  # fraction of frames with no detection (NaN, confidence 0)
    drop_burst_frames: int = 3  # dropped frames come in runs of this length
    swap_fraction: float = 0.02  # fraction of frames with left and right exchanged (2D and 3D)
    occlusion_depth_m: float = 0.08  # keypoints this far behind the body's median depth count as occluded
    occluded_noise_factor: float = 2.5  # 2D jitter of occluded keypoints = factor x jitter_2d_px
    outlier_fraction: float = 0.01  # fraction of 2D keypoints thrown far off ...
    outlier_px: float = 25.0  # ... with this σ per axis
    conf_visible: float = 0.95  # confidence of a visible, accurately placed keypoint
    conf_occluded: float = 0.55  # ... of an occluded one
    conf_noise_scale: float = 3.0  # confidence x exp(-½ (|2D error| / (scale σ))²), σ = the point's jitter

    @staticmethod
    def off() -> "ErrorParams":
        """No error at all (confidences still follow the visible/occluded model)."""
        return ErrorParams(**{name: 0 for name in ERROR_MAGNITUDES})


#: the fields of ErrorParams that scale an error source (0 switches it off)
ERROR_MAGNITUDES = ("jitter_3d_m", "jitter_2d_px", "depth_bias_frac", "depth_walk_frac_per_sqrt_s", "drift_m_per_s",
                    "float_m", "lean_rad", "skate_m_per_frame", "drop_fraction", "swap_fraction", "outlier_fraction")

#: rotation taking a level camera's frame (x right, y down, z forward) to a world with z up
_LEVEL_WORLD_FROM_CAMERA = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                                     [0.0, 0.0, 0.0, 1.0]])


def _smooth_noise(rng: np.random.Generator, T: int, dim: int, fps: float, sigma: float, timescale_s: float) -> np.ndarray:
    """(T, dim) stationary Gaussian noise with std `sigma` and a Gaussian autocorrelation of
    width timescale_s (white noise through a Gaussian filter, rescaled to unit variance)."""
    sf = max(timescale_s * fps, 1e-3)
    pad = int(np.ceil(4 * sf)) + 1
    w = rng.standard_normal((T + 2 * pad, dim))
    impulse = np.zeros(2 * pad + 1)
    impulse[pad] = 1.0
    gain = np.sqrt(np.sum(gaussian_filter1d(impulse, sf, mode="constant") ** 2))
    return sigma / gain * gaussian_filter1d(w, sf, axis=0, mode="constant")[pad:pad + T]


def mirror_permutation(convention: str) -> np.ndarray:
    """(K,) index of each keypoint's left/right mirror image in `convention` (itself if central)."""
    names = skeleton.CONVENTION_NAMES[convention]

    def mirror(n: str) -> str:
        for a, b in (("left", "right"), ("right", "left"), ("l_", "r_"), ("r_", "l_")):
            if n.startswith(a):
                return b + n[len(a):]
        for a, b in (("_left", "_right"), ("_right", "_left")):
            if n.endswith(a):
                return n[: -len(a)] + b
        return n

    return np.array([names.index(mirror(n)) if mirror(n) in names else i for i, n in enumerate(names)])


def _foot_weights(convention: str) -> np.ndarray:
    """(K,) how much each keypoint follows its foot's skate: 1 for ankle/heel/toe points, 0.5 for
    knees (so the shin keeps roughly its length), 0 elsewhere; negative for the right side."""
    w = np.zeros(len(skeleton.CONVENTION_NAMES[convention]))
    for i, n in enumerate(skeleton.CONVENTION_NAMES[convention]):
        side = 1.0 if n.startswith(("left", "l_")) else -1.0 if n.startswith(("right", "r_")) else 0.0
        if any(k in n for k in ("ankle", "heel", "toe", "foot")):
            w[i] = side
        elif "knee" in n:
            w[i] = 0.5 * side
    return w


def _pick_frames(rng: np.random.Generator, T: int, n: int, burst: int, taken: np.ndarray) -> np.ndarray:
    """Mark n frames (runs of `burst`) that are not yet taken; deterministic for the rng state."""
    out = np.zeros(T, bool)
    burst = max(int(burst), 1)
    for start in rng.permutation(T):
        if out.sum() >= n:
            break
        run = np.arange(start, min(start + burst, T))
        run = run[~taken[run] & ~out[run]][: n - int(out.sum())]
        out[run] = True
    return out


def corrupt(clean: KinematicEstimates, rng: np.random.Generator, params: ErrorParams = ErrorParams(),
            world_from_camera: np.ndarray | None = None) -> KinematicEstimates:
    """Turn perfect estimates into realistic ones; deterministic for a given rng state.

    World-frame errors (lean about the feet, foot skate, float/penetration, drift) act in the world
    given by world_from_camera (4, 4); without it, in a level camera's world (up = -y of the camera).
    Depth error moves the whole body along the camera ray through its centre (its 2D outline stays
    put), then iid 3D jitter is added. 2D keypoints get their own detector noise (larger when
    occluded, occasional outliers), and confidences fall with occlusion and with the 2D error. Last,
    swapped frames exchange left and right, and dropped frames become NaN with confidence 0.
    Joint rotations are not carried over (they would contradict the corrupted joints).
    """
    p = params
    T, K = clean.keypoints_2d.shape[:2]
    dt = 1.0 / clean.fps
    t = np.arange(T) * dt
    seeds = rng.integers(0, 2**63 - 1, size=10)
    r_lean, r_skate, r_float, r_drift, r_depth, r_j3, r_j2, r_out, r_drop, r_swap = (
        np.random.default_rng(int(s)) for s in seeds)
    Twc = _LEVEL_WORLD_FROM_CAMERA if world_from_camera is None else np.asarray(world_from_camera, np.float64)
    Tcw = camera.invert_transform(Twc)
    X = camera.transform_points(Twc, np.asarray(clean.joints_3d, np.float64))  # (T, K, 3) world

    # lean: rotate the body about a point on the ground under its feet
    fw = np.abs(_foot_weights(clean.convention)) == 1.0
    feet = X[:, fw] if fw.any() else X
    pivot = np.nanmean(feet, 1)
    pivot[:, 2] = np.nanmin(feet[..., 2], 1)
    ang = _smooth_noise(r_lean, T, 2, clean.fps, p.lean_rad, p.lean_timescale_s)
    R = quat.to_matrix(quat.exp(np.concatenate([ang, np.zeros((T, 1))], -1)))
    X = np.einsum("tij,tkj->tki", R, X - pivot[:, None]) + pivot[:, None]

    # foot skate: each foot's points wander horizontally (Ornstein-Uhlenbeck walk, starts at 0)
    a = np.exp(-p.skate_return_per_s * dt)
    steps = r_skate.standard_normal((T, 2, 2)) * p.skate_m_per_frame
    walk = np.zeros((T, 2, 2))
    for i in range(1, T):
        walk[i] = a * walk[i - 1] + steps[i]
    w = _foot_weights(clean.convention)
    X[..., :2] += np.where(w[None, :, None] > 0, w[None, :, None] * walk[:, None, 0], -w[None, :, None] * walk[:, None, 1])

    # float / penetration and drift: the whole body moves in the world
    X[..., 2] += _smooth_noise(r_float, T, 1, clean.fps, p.float_m, p.float_timescale_s)
    phi = r_drift.uniform(0, 2 * np.pi)
    X[..., :2] += (p.drift_m_per_s * t)[:, None, None] * np.array([np.cos(phi), np.sin(phi)])

    # depth: scale the body centre's distance by 1 + bias + random walk, moving every point along it
    Xc = camera.transform_points(Tcw, X)
    bias = float(np.clip(r_depth.standard_normal(), -2.0, 2.0)) * p.depth_bias_frac
    rw = np.concatenate([[0.0], np.cumsum(r_depth.standard_normal(T - 1) * p.depth_walk_frac_per_sqrt_s * np.sqrt(dt))])
    centre = np.nanmean(Xc, 1)
    Xc = Xc + ((bias + rw)[:, None] * centre)[:, None, :]
    Xc = Xc + r_j3.standard_normal(Xc.shape) * p.jitter_3d_m

    # 2D detector noise and confidences
    clean3 = np.asarray(clean.joints_3d, np.float64)
    occluded = clean3[..., 2] > np.nanmedian(clean3[..., 2], 1, keepdims=True) + p.occlusion_depth_m
    sig = p.jitter_2d_px * np.where(occluded, p.occluded_noise_factor, 1.0)
    outlier = r_out.random((T, K)) < p.outlier_fraction
    sig = np.where(outlier, np.maximum(p.outlier_px, sig), sig)
    e = r_j2.standard_normal((T, K, 2)) * sig[..., None]
    kp2 = np.asarray(clean.keypoints_2d, np.float64) + e
    err = np.linalg.norm(e, axis=-1)
    # the detector knows its accuracy only roughly: the expected-error scale, not the outlier's
    ref = np.maximum(p.conf_noise_scale * p.jitter_2d_px * np.where(occluded, p.occluded_noise_factor, 1.0), 1e-9)
    conf = np.where(occluded, p.conf_occluded, p.conf_visible) * np.exp(-0.5 * (err / ref) ** 2)
    conf = np.clip(conf, 0.01, 1.0) * np.where(np.asarray(clean.confidence_2d) > 0, 1.0, 0.0)

    # left/right swaps, then dropped frames
    dropped = _pick_frames(r_drop, T, int(round(p.drop_fraction * T)), p.drop_burst_frames, np.zeros(T, bool))
    swapped = _pick_frames(r_swap, T, int(round(p.swap_fraction * T)), 1, dropped)
    perm = mirror_permutation(clean.convention)
    kp2[swapped] = kp2[swapped][:, perm]
    Xc[swapped] = Xc[swapped][:, perm]
    conf[swapped] = conf[swapped][:, perm]
    kp2[dropped] = np.nan
    Xc[dropped] = np.nan
    conf[dropped] = 0.0
    return dataclasses.replace(clean, keypoints_2d=kp2, confidence_2d=conf, joints_3d=Xc, joint_rotations=None,
                               bad_frames=None)


# ---------------------------------------------------------------- the demo
def _save_with_extras(est: KinematicEstimates, path: Path, **extras) -> None:
    """estimates.save plus extra arrays (estimates.load ignores unknown keys), written atomically."""
    with _quiet_nan_means():
        estimates.validate(est, path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **est.to_npz_dict(), **{k: np.asarray(v) for k, v in extras.items()})
    os.replace(tmp, path)


@contextlib.contextmanager
def _quiet_nan_means():
    """Dropped frames are all-NaN on purpose; numpy's 'Mean of empty slice' warning about them
    during validation is noise."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Mean of empty slice", category=RuntimeWarning)
        yield


def _motion_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def make_demo(out_dir, seed: int = 0, seconds: float | None = None, motion_path=None,
              params: ErrorParams = ErrorParams(), convention: str = "blazepose33", video: bool = True,
              progress=None) -> dict[str, Path]:
    """Write a synthetic demo into out_dir and return its paths:

    video.mp4 (the rendered clip), estimates.npz (what an estimator would output: `convention`
    keypoints with the error model applied, camera frame), ground_truth.npz (convention diffphy22,
    clean 3D in the camera frame and clean 2D, GT joint rotations, plus extra keys
    `world_from_camera` (4, 4) and `qpos_world` (T, 71)), demo.json (seed, seconds, camera, body).
    The motion comes from motion_path (default static/demo_motion.json) and does not depend on the
    seed; the seed drives the error model only. `progress(done, total)` is called per video frame.
    """
    spec = load_motion(motion_path)
    if seconds is not None and not (np.isfinite(seconds) and seconds * spec.fps >= 2):
        raise InputError(None, f"a demo needs at least 2 frames; {seconds} s at {spec.fps} fps is too short.",
                         f"pass --seconds >= {2 / spec.fps:.2f}.", "--seconds")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shape = demo_body(spec)
    qpos = motion_qpos(spec, shape, seconds)
    Twc, K, size = demo_camera(spec)
    paths = {"estimates": out / "estimates.npz", "ground_truth": out / "ground_truth.npz", "demo_json": out / "demo.json"}

    gt = clean_estimates(shape, qpos, Twc, K, size, spec.fps, "diffphy22", with_rotations=True)
    _save_with_extras(gt, paths["ground_truth"], world_from_camera=Twc, qpos_world=qpos)
    clean = clean_estimates(shape, qpos, Twc, K, size, spec.fps, convention)
    noisy = corrupt(clean, np.random.default_rng(int(seed)), params, Twc)
    with _quiet_nan_means():
        estimates.save(noisy, paths["estimates"])

    if video:
        from . import render

        paths["video"] = out / "video.mp4"
        frames = render.render_frames(shape, qpos, Twc, K, size)

        def counted():
            for i, fr in enumerate(frames):
                if progress is not None:
                    progress(i + 1, len(qpos))
                yield fr

        render.write_video(paths["video"], counted(), spec.fps)
    info = {
        "generator_version": GENERATOR_VERSION, "seed": int(seed), "seconds": len(qpos) / spec.fps,
        "fps": spec.fps, "n_frames": int(len(qpos)), "convention": convention,
        "motion": {"source": spec.source, "sha256": _motion_digest(Path(spec.source))},
        "camera": {"world_from_camera": Twc.tolist(), "intrinsics_fx_fy_cx_cy_px": K.tolist(), "image_size_px": list(size),
                   "position_m": list(spec.camera["position_m"]), "look_at_m": list(spec.camera["look_at_m"])},
        "body": {"height_m": shape.height_m, "mass_kg": shape.mass_kg},
        "error_params": dataclasses.asdict(params),
        "files": {k: p.name for k, p in paths.items()},
    }
    tmp = paths["demo_json"].with_name("demo.json.tmp")
    tmp.write_text(json.dumps(info, indent=2))
    os.replace(tmp, paths["demo_json"])
    return paths


def default_cache_dir() -> Path:
    """Where the built-in demo lives: $DIFFPHY_CACHE/demo, else ~/.cache/diffphy/demo."""
    root = os.environ.get("DIFFPHY_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "diffphy") / "demo"


def _demo_is_current(d: Path) -> bool:
    try:
        info = json.loads((d / "demo.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return (info.get("generator_version") == GENERATOR_VERSION
            and info.get("motion", {}).get("sha256") == _motion_digest(DEFAULT_MOTION_PATH)
            and all((d / f).is_file() for f in ("video.mp4", "estimates.npz", "ground_truth.npz")))


def ensure_builtin_demo(cache_dir=None) -> Path:
    """The built-in demo's folder (seed 0, full length), generated on first use and reused while
    the generator and static/demo_motion.json are unchanged. Built in a temporary folder and
    moved into place, so a concurrent or interrupted run never leaves a half-written demo."""
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if _demo_is_current(d):
        return d
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".demo-", dir=d.parent))
    try:
        make_demo(tmp, seed=0)
        if d.exists() and not _demo_is_current(d):
            shutil.rmtree(d, ignore_errors=True)
        try:
            os.replace(tmp, d)
        except OSError:
            if not _demo_is_current(d):  # someone else's demo won the race only if it is whole
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return d
