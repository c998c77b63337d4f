"""The estimator error model: `corrupt` turns perfect estimates into realistic kinematic ones
(jitter, depth error, drift, float, lean, foot skate, occlusion, outliers, left/right swaps, dropped
frames), as `ErrorParams` says. Used by the demo and by `bench accuracy --protocol noisy`.

Units: metres, seconds, radians, pixels. Camera frame: OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .. import camera, quat, skeleton
from ..estimates import KinematicEstimates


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
    perm = skeleton.mirror_permutation(clean.convention)
    kp2[swapped] = kp2[swapped][:, perm]
    Xc[swapped] = Xc[swapped][:, perm]
    conf[swapped] = conf[swapped][:, perm]
    kp2[dropped] = np.nan
    Xc[dropped] = np.nan
    conf[dropped] = 0.0
    return dataclasses.replace(clean, keypoints_2d=kp2, confidence_2d=conf, joints_3d=Xc, joint_rotations=None,
                               bad_frames=None)
