"""The paper's losses (eqs. 5-9), pure and jit-able. Shapes: F frames, J joints, L landmarks.

L = w_r L_r + w_j L_j + w_i L_i + w_l L_l (paper weights 10, 0.1, 0.01, 0.01), plus two terms of
ours that are off at weight 0 (docs/method.md): w_s L_s (foot slide on the ground), w_a L_a
(smoothness of the PD targets), w_v L_v (jerk of the simulated landmarks), w_rv L_rv (root
velocity) and w_p L_p (world landmark positions).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from . import camera, quat


@dataclasses.dataclass(frozen=True)
class LossWeights:
    root: float = 10.0
    joint: float = 0.1
    image: float = 0.01
    limit: float = 0.01
    slide: float = 0.0  # L_s, foot slide on the ground (ours, not the paper's; 0 = off)
    smooth: float = 0.0  # L_a, second differences of the PD-target offsets over frames (ours; 0 = off)
    jerk: float = 0.0  # L_v, third differences of the simulated landmarks over frames (ours; 0 = off)
    root_vel: float = 0.0  # L_rv, root velocity against the kinematic root's (ours; 0 = off)
    landmark: float = 0.0  # L_p, world positions of the landmarks against the kinematic ones (ours; 0 = off)


def root_loss(root_sim_m: ArrayLike, root_kin_m: ArrayLike) -> jax.Array:
    """L_r: mean over frames of the squared distance (m^2) of simulated to kinematic pelvis, (F, 3)."""
    return jnp.mean(jnp.sum((root_sim_m - root_kin_m) ** 2, -1))


def joint_loss(quat_sim: ArrayLike, quat_kin: ArrayLike, frame_mask: ArrayLike) -> jax.Array:
    """L_j: mean over good frames and joints of arccos(|q·q̄|) (radians; half the rotation angle).

    Written as atan2(|v|, |w|) of q_sim^-1 ⊗ q̄, which equals arccos(|q·q̄|) for unit quaternions and
    keeps a finite gradient at zero error. quat_* (F, J, 4); frame_mask (F,) 1 = use the frame.
    """
    r = quat.mul(quat.conj(quat_sim), quat_kin)
    ang = jnp.arctan2(quat.safe_norm(r[..., 1:]), jnp.abs(r[..., 0]))
    w = frame_mask[:, None] * jnp.ones_like(ang)
    return jnp.sum(ang * w) / jnp.maximum(jnp.sum(w), 1.0)


def image_loss(landmarks_world_m: ArrayLike, keypoints_px: ArrayLike, confidence: ArrayLike, frame_mask: ArrayLike,
               camera_from_world: ArrayLike, intrinsics: ArrayLike) -> jax.Array:
    """L_i: confidence-weighted mean squared pixel distance of the projected simulated landmarks
    (F, L, 3) to the 2D keypoints (F, L, 2); confidence (F, L) in [0, 1] (0 where undetected)."""
    pc = landmarks_world_m @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    px = camera.project(pc, intrinsics)
    c = confidence * frame_mask[:, None]
    d2 = jnp.sum((px - jnp.nan_to_num(keypoints_px)) ** 2, -1)
    return jnp.sum(c * d2) / jnp.maximum(jnp.sum(c), 1e-9)


def limit_loss(joint_quats: ArrayLike, limits_rad: ArrayLike) -> jax.Array:
    """L_l: mean squared violation (rad^2) of per-joint limits on the rotation-vector components.

    joint_quats (F, 16, 4); limits_rad (16, 3, 2) lower/upper."""
    rv = quat.log(joint_quats)
    lo, hi = limits_rad[..., 0], limits_rad[..., 1]
    v = jnp.maximum(lo - rv, 0.0) + jnp.maximum(rv - hi, 0.0)
    return jnp.mean(v ** 2)


#: L_s's contact band (m): the paper's foot-contact height, the band foot skate is measured in
SLIDE_BAND_M = 0.005
#: width (m) of the logistic step from "in contact" to "in the air" around SLIDE_BAND_M
SLIDE_SOFTNESS_M = 0.002


#: frame time (s) at which the difference terms (L_s, L_a, L_v) are stated: their weights were
#: measured on 30 fps clips. At another rate each term is rescaled to the differences the same
#: motion would have at this one, so a weight means the same at 60 fps (see rate_scale)
REFERENCE_FRAME_DT_S = 1.0 / 30.0


def rate_scale(frame_dt_s: float, order: int) -> float:
    """(REFERENCE_FRAME_DT_S / frame_dt_s)^(2 order): what turns a mean of squared order-th
    differences per frame at frame_dt_s (s) into those of the same smooth motion at the reference
    rate (a k-th difference scales as dt^k). 1.0 exactly at the reference rate: the ratio is
    rounded to 9 digits, so a frame of whole simulation steps (7 x 1/210 s) changes nothing there.
    Before session 19 the terms were per frame at any rate, so at 60 fps L_s weighed 4 times, L_a
    16 times and L_v 64 times less than at 30 fps for the same motion."""
    ratio = round(REFERENCE_FRAME_DT_S / float(frame_dt_s), 9)
    return ratio ** (2 * order)


def _at_reference_rate(value: jax.Array, frame_dt_s: float | None, order: int) -> jax.Array:
    scale = 1.0 if frame_dt_s is None else rate_scale(frame_dt_s, order)
    return value if scale == 1.0 else value * scale


def slide_loss(foot_points_m: ArrayLike, frame_dt_s: float | None = None) -> jax.Array:
    """L_s: mean over frame pairs of sum_p c_t c_{t+1} |Δxy_p|^2 (m^2) for foot points (F, P, 3)
    (world, z up, ground z = 0), c = logistic((SLIDE_BAND_M - z) / SLIDE_SOFTNESS_M) a soft
    "touching the ground" weight. The paper's foot skate counts feet in contact in both frames that
    move >= 2 cm; this is its smooth counterpart: its gradient slows a foot on the floor and lifts
    one skimming it. frame_dt_s (s): the frames' spacing, the steps restated at the reference rate
    (rate_scale; None = as given)."""
    c = jax.nn.sigmoid((SLIDE_BAND_M - foot_points_m[..., 2]) / SLIDE_SOFTNESS_M)
    d = foot_points_m[1:, :, :2] - foot_points_m[:-1, :, :2]
    return _at_reference_rate(jnp.mean(jnp.sum(c[1:] * c[:-1] * jnp.sum(d * d, -1), -1)), frame_dt_s, 1)


def smooth_loss(knot_offsets_rad: ArrayLike, frame_dt_s: float | None = None) -> jax.Array:
    """L_a: mean over inner frames of |x_{t+1} - 2 x_t + x_{t-1}|^2 (rad^2) of the PD-target offsets
    (F+1, 16, 3): targets that jump from frame to frame make the stiff PD jerk. frame_dt_s (s):
    as in slide_loss."""
    a = knot_offsets_rad[2:] - 2 * knot_offsets_rad[1:-1] + knot_offsets_rad[:-2]
    return _at_reference_rate(jnp.mean(jnp.sum(a * a, axis=(-1, -2))), frame_dt_s, 2)


#: half the span (s) of the central differences that give a root velocity (L_rv): 2 frames at
#: 30 fps, 4 at 60
ROOT_VEL_HALF_SPAN_S = 2.0 / 30.0


def frame_root_velocity(root_m: ArrayLike, frame_dt_s: float, half_span: int | None = None) -> jax.Array:
    """(F, 3) m/s: central differences of a root track (F, 3) (m, one row per frame) over
    +-half_span frames (default ROOT_VEL_HALF_SPAN_S; shorter at the window's ends). A longer span
    than one frame keeps estimator jitter (a 12 mm error is 0.36 m/s at 30 fps over one frame) out
    of the kinematic velocity; L_rv takes the simulated root's velocity the same way."""
    if half_span is None:
        half_span = max(1, int(round(ROOT_VEL_HALF_SPAN_S / frame_dt_s)))
    F = root_m.shape[0]
    t = jnp.arange(F)
    hi = jnp.minimum(t + half_span, F - 1)
    lo = jnp.maximum(t - half_span, 0)
    return (root_m[hi] - root_m[lo]) / ((hi - lo)[:, None] * frame_dt_s)


def root_velocity_loss(root_sim_m: ArrayLike, root_kin_m: ArrayLike, frame_dt_s: float) -> jax.Array:
    """L_rv: mean over frames of |v - v̄|^2 ((m/s)^2), v and v̄ the frame_root_velocity of the
    simulated and the kinematic root (F, 3) (m). Matching the position alone lets a window hand the
    next one a body that is on track but moving too fast; the next window inherits the momentum.

    Both velocities are differences of frame positions: the simulated root's velocity at an
    instant carries the stance leg's impacts, which a frame-rate track cannot show. Compared at
    the instant, that mismatch was 0.54 of the 0.83 left after 28 BFGS steps in the first window of
    Bandai walk, and the search spent itself on it (docs/method.md, L_rv)."""
    return jnp.mean(jnp.sum((frame_root_velocity(root_sim_m, frame_dt_s) - frame_root_velocity(root_kin_m, frame_dt_s)) ** 2,
                            -1))


def landmark_loss(landmarks_sim_m: ArrayLike, landmarks_kin_m: ArrayLike, frame_mask: ArrayLike) -> jax.Array:
    """L_p: mean over good frames and landmarks of the squared world distance (m^2) of the simulated
    landmarks (F, L, 3) to the kinematic ones (F, L, 3); frame_mask (F,) 1 = use the frame. L_r
    and L_j hold the pelvis and the joint rotations, but a rotation error near the root swings every
    landmark below it: this holds the pose where MPJPE-G measures it, in world coordinates."""
    d2 = jnp.sum((landmarks_sim_m - landmarks_kin_m) ** 2, -1)
    w = frame_mask[:, None] * jnp.ones_like(d2)
    return jnp.sum(d2 * w) / jnp.maximum(jnp.sum(w), 1.0)


def reference_lag(frame_dt_s: float | None) -> int:
    """Frames between the samples that L_v differences: the whole number of frames nearest to
    REFERENCE_FRAME_DT_S (1 at 30 fps and below 45 fps, 2 at 60 fps; at least 1)."""
    if frame_dt_s is None:
        return 1
    return max(1, int(round(REFERENCE_FRAME_DT_S / float(frame_dt_s))))


def jerk_loss(landmarks_m: ArrayLike, prev_landmarks_m: ArrayLike | None = None, prev_weight: ArrayLike = 0.0,
              frame_dt_s: float | None = None) -> jax.Array:
    """L_v: mean over frames of sum_k |a_{t+h} - a_t|^2 (m^2), a_t = x_{t+2h} - 2 x_{t+h} + x_t the
    second difference of the landmarks (F, L, 3) over h frames, h = reference_lag(frame_dt_s) (1
    at 30 fps, 2 at 60): the squared counterpart of the TV metric, so a window can trade a little
    tracking for a motion that does not shake.

    Differences over the reference spacing make an impact cost the same at any frame rate. Taken
    over single frames and rescaled (rate_scale), they only did for smooth motion: a step in
    acceleration has a third difference of Δa dt^2 in one term, so at 60 fps each foot strike cost
    twice its 30 fps price (four times at 120), and with session 22's weight the 60 fps walk lost
    its track. What is left of the spacing's ratio to the reference (25 fps: h = 1, ratio 0.83) is
    rescaled.

    prev_landmarks_m (P, L, 3): frames before the first, already simulated; with prev_weight 1 the
    jerk terms that reach back into them count too (a window's jerk across its join with its
    predecessor), with 0 the loss is that of the window's frames alone. frame_dt_s (s): as in
    slide_loss."""
    h = reference_lag(frame_dt_s)
    if prev_landmarks_m is None:
        x, n_prev = landmarks_m, 0
    else:
        x, n_prev = jnp.concatenate([prev_landmarks_m, landmarks_m], 0), prev_landmarks_m.shape[0]
    n_terms = x.shape[0] - 3 * h
    n_back = min(n_prev, n_terms)  # terms that start in the frames before the window
    w = jnp.concatenate([jnp.full(n_back, prev_weight), jnp.ones(n_terms - n_back)])
    a = x[2 * h:] - 2 * x[h:-h] + x[:-2 * h]
    d = a[h:] - a[:-h]
    spacing_s = None if frame_dt_s is None else h * frame_dt_s
    return _at_reference_rate(jnp.sum(w * jnp.sum(d * d, axis=(-1, -2))) / jnp.sum(w), spacing_s, 3)


def total_loss(terms: dict[str, jax.Array], w: LossWeights) -> jax.Array:
    total = w.root * terms["root"] + w.joint * terms["joint"] + w.image * terms["image"] + w.limit * terms["limit"]
    if w.slide:
        total = total + w.slide * terms["slide"]
    if w.smooth:
        total = total + w.smooth * terms["smooth"]
    if w.jerk:
        total = total + w.jerk * terms["jerk"]
    if w.root_vel:
        total = total + w.root_vel * terms["root_vel"]
    if w.landmark:
        total = total + w.landmark * terms["landmark"]
    return total
