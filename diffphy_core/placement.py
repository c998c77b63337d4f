"""Where the body is in the camera frame: its translation from the 2D keypoints.

A monocular 3D estimator gets the body's pose right to a few centimetres but its distance from the
camera only to a few per cent: a person 4.5 m away is placed 10-20 cm too near or too far, and that
error wanders slowly over a clip. The 2D keypoints pin the distance down: the estimated pose, of a
known size, projects onto them at one translation only (`solve_translation`, the linear least
squares VIBE and SPIN use for their camera). `place_by_keypoints` moves each frame's 3D joints to
that translation and keeps their pose.

Per frame the 2D solve is exact sideways (a pixel is 4-5 mm at 4.5 m) but jitters in depth by
about 4 cm (2.5 px of keypoint noise on a body 400 px tall). So the depth correction (solved minus
estimated depth) is smoothed over time (Savitzky-Golay, order 2 over 0.6 s): the error it corrects
drifts over seconds, not from frame to frame. An estimator whose translation already fits its 2D
(the importers that place root-relative poses this way, mocap seen by a virtual camera) gets a
correction of zero and is left as it was. Measured with `diffphy bench accuracy --kinematics-only
--protocol noisy` (docs/method.md, Placement): the kinematic MPJPE-G fell from 75-353 mm to
25-51 mm on CMU 02_01 (seeds 0-2), Bandai walk (0, 1) and CMU 131 (3), its TV at most 0.03 m
higher (0.32 m lower on one); without the smoothing the TV rose by 0.4-1.3 m. The physics rows
of CMU 02_01 seeds 0-2 went from 182.7 / 68.6 / 96.3 to 40.6 / 49.3 / 47.8 mm (README, Accuracy).

Units: metres in the camera frame (OpenCV axes: x right, y down, z forward), pixels, seconds.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from . import filtering

if TYPE_CHECKING:
    from .estimates import KinematicEstimates

#: how a clip's 3D joints are placed (Settings.placement): "keypoints" moves them to the
#: translation their 2D keypoints imply (`place_by_keypoints`); "estimator" keeps the estimator's
PLACEMENTS = ("keypoints", "estimator")
#: the depth correction is smoothed by Savitzky-Golay of this order over this window (module docstring)
DEPTH_WINDOW_S = 0.6
DEPTH_ORDER = 2
#: a frame is solved from its 2D keypoints when at least this many carry weight; others take the
#: correction interpolated from their neighbours
MIN_POINTS = 4
#: corrections below this (m) everywhere are the solve's rounding (joints that already fit their
#: keypoints come out 1e-15 m off) and leave the estimates as they are, bit for bit
NO_CORRECTION_M = 1e-9


def solve_translation(points_m: np.ndarray, uv_px: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Translation t (3,) in metres so that points + t project onto uv, by linear least squares.

    points_m (K, 3) body points in camera-aligned axes relative to any origin (e.g. hip-centred);
    uv_px (K, 2); weights (K,) >= 0 (confidences). Multiplying the pinhole equation
    u = fx (X + tx) / (Z + tz) + cx by the depth makes it linear in t:
        fx tx - (u - cx) tz = (u - cx) Z - fx X     (and the same for v with fy, cy, Y)
    which is the algebraic reprojection error VIBE/SPIN minimise for their camera translation.
    Returns NaN (3,) when fewer than 2 points carry weight or the system is degenerate.
    """
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    X = np.asarray(points_m, np.float64)
    uv = np.asarray(uv_px, np.float64)
    w = np.asarray(weights, np.float64)
    ok = np.isfinite(X).all(-1) & np.isfinite(uv).all(-1) & np.isfinite(w) & (w > 0)
    if ok.sum() < 2:
        return np.full(3, np.nan)
    X, uv, s = X[ok], uv[ok], np.sqrt(w[ok])
    du, dv = uv[:, 0] - cx, uv[:, 1] - cy
    zeros, ones = np.zeros_like(du), np.ones_like(du)
    A = np.concatenate([np.stack([fx * ones, zeros, -du], 1), np.stack([zeros, fy * ones, -dv], 1)]) * np.concatenate([s, s])[:, None]
    b = np.concatenate([du * X[:, 2] - fx * X[:, 0], dv * X[:, 2] - fy * X[:, 1]]) * np.concatenate([s, s])
    t, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    return t if rank == 3 else np.full(3, np.nan)


def solve_translations(points_m: np.ndarray, uv_px: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Per-frame solve_translation: (T, K, 3), (T, K, 2), (T, K) -> (T, 3) metres (NaN rows if unsolvable)."""
    rows = [solve_translation(points_m[t], uv_px[t], weights[t], intrinsics) for t in range(points_m.shape[0])]
    return np.stack(rows) if rows else np.zeros((0, 3))  # T = 0: every frame marked bad


def smoothed_translations(points_m: np.ndarray, uv_px: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray,
                          fps: float) -> np.ndarray:
    """(T, 3) m: per-frame `solve_translations`, the depth smoothed over time as the correction of
    `keypoint_corrections_m` is (Savitzky-Golay, DEPTH_ORDER over DEPTH_WINDOW_S) and the sideways
    part solved again at that depth. For importers that place root-relative poses by their 2D: per
    frame the depth jitters by centimetres and follows every change of the estimator's pose scale
    (module docstring), and their joints then fit their keypoints, so `place_by_keypoints` has
    nothing left to smooth. Unsolvable frames stay NaN; a clip too short for the window keeps the
    per-frame solve."""
    t = solve_translations(points_m, uv_px, weights, intrinsics)
    ok = np.isfinite(t).all(-1) & (t[:, 2] > 0) if t.size else np.zeros(0, bool)
    m = int(np.floor(0.5 * DEPTH_WINDOW_S * float(fps) + 1e-9)) if np.isfinite(fps) else 0
    if ok.sum() <= DEPTH_ORDER + 1 or 2 * m + 1 < DEPTH_ORDER + 2:
        return t
    tz = filtering.savgol(np.where(ok, t[:, 2], np.nan), float(fps), window_s=DEPTH_WINDOW_S, order=DEPTH_ORDER)
    xy = sideways_given_depth(points_m, uv_px, weights, intrinsics, np.nan_to_num(tz, nan=1.0))
    return np.where(ok[:, None], np.concatenate([xy, tz[:, None]], -1), np.nan)


def sideways_given_depth(points_m: np.ndarray, uv_px: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray,
                         tz_m: np.ndarray) -> np.ndarray:
    """(T, 2) tx, ty (m) that best project points + (tx, ty, tz) onto uv when the depth tz (T,) is
    given: the pinhole equation of `solve_translation` with tz fixed is a weighted mean per axis.
    points (T, K, 3), uv (T, K, 2), weights (T, K); NaN rows where no point carries weight."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    X = np.asarray(points_m, np.float64)
    uv = np.asarray(uv_px, np.float64)
    w = np.asarray(weights, np.float64)
    w = np.where(np.isfinite(X).all(-1) & np.isfinite(uv).all(-1) & np.isfinite(w) & (w > 0), w, 0.0)
    Xn, uvn = np.nan_to_num(X), np.nan_to_num(uv)
    depth = Xn[..., 2] + np.asarray(tz_m, np.float64)[:, None]
    tx = (w * ((uvn[..., 0] - cx) * depth / fx - Xn[..., 0])).sum(1)
    ty = (w * ((uvn[..., 1] - cy) * depth / fy - Xn[..., 1])).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.stack([tx, ty], -1) / w.sum(1)[:, None]


def corrections_m(points_m: np.ndarray, uv_px: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray,
                  fps: float) -> np.ndarray:
    """(T, 3) m: how far each frame's points (T, K, 3) (camera frame) move so that they project onto
    uv_px (T, K, 2) with weights (T, K) (the depth part smoothed over time; module docstring).
    Frames that cannot be solved (fewer than MIN_POINTS points with weight) take the correction of
    their neighbours, interpolated (held at the ends); a frame without finite points gets NaN. All
    zeros when no frame can be solved."""
    j = np.asarray(points_m, np.float64)
    T = j.shape[0]
    finite3 = np.isfinite(j).all(-1)
    with np.errstate(invalid="ignore"):
        centre = np.where(finite3[..., None], j, 0.0).sum(1) / finite3.sum(1)[:, None]  # (T, 3), NaN if none
    rel = j - centre[:, None]
    uv = np.asarray(uv_px, np.float64)
    w = np.where(finite3 & np.isfinite(uv).all(-1), np.nan_to_num(np.asarray(weights, np.float64)), 0.0)
    solvable = ((w > 0).sum(1) >= MIN_POINTS) & np.isfinite(centre).all(-1)
    t = np.full((T, 3), np.nan)
    t[solvable] = solve_translations(rel[solvable], uv[solvable], w[solvable], intrinsics)
    solvable &= np.isfinite(t).all(-1) & (t[:, 2] > 0)
    if not solvable.any():
        return np.where(np.isfinite(centre), 0.0, np.nan)
    frames = np.arange(T)
    dz = np.where(solvable, t[:, 2] - centre[:, 2], np.nan)
    if solvable.sum() > DEPTH_ORDER + 1:
        m = int(np.floor(0.5 * DEPTH_WINDOW_S * float(fps) + 1e-9)) if np.isfinite(fps) else 0
        if 2 * m + 1 >= DEPTH_ORDER + 2:
            dz = filtering.savgol(dz, float(fps), window_s=DEPTH_WINDOW_S, order=DEPTH_ORDER)
    dz = np.interp(frames, frames[solvable], dz[solvable])
    tz = centre[:, 2] + dz
    sideways = sideways_given_depth(rel, uv, w, intrinsics, tz)
    dxy = sideways - centre[:, :2]
    ok_xy = solvable & np.isfinite(dxy).all(-1)
    dxy = np.stack([np.interp(frames, frames[ok_xy], dxy[ok_xy, i]) for i in range(2)], -1) if ok_xy.any() else np.zeros((T, 2))
    corr = np.concatenate([dxy, dz[:, None]], -1)
    corr[~np.isfinite(centre).all(-1)] = np.nan
    return corr


def keypoint_corrections_m(est: KinematicEstimates) -> np.ndarray:
    """(T, 3) m: how far each frame's 3D joints move so that they project onto their 2D keypoints
    (`corrections_m`, confidences as weights, bad frames left out)."""
    w = np.nan_to_num(np.asarray(est.confidence_2d, np.float64)).copy()
    w[est.bad_mask()] = 0.0
    return corrections_m(est.joints_3d, est.keypoints_2d, w, est.intrinsics, float(est.fps))


def place_by_keypoints(est: KinematicEstimates) -> KinematicEstimates:
    """A copy of est whose 3D joints are moved, frame by frame, to where their 2D keypoints put
    them (`keypoint_corrections_m`); their pose, the 2D keypoints and everything else are kept."""
    corr = np.nan_to_num(keypoint_corrections_m(est))
    if np.abs(corr).max(initial=0.0) < NO_CORRECTION_M:
        return est
    j = np.asarray(est.joints_3d, np.float64) + corr[:, None, :]
    return dataclasses.replace(est, joints_3d=j)


#: corrections below this (m, median over frames) are not worth telling the user about
REPORT_M = 0.01


def correction_summary(est: KinematicEstimates) -> str | None:
    """One line for the user on how far `place_by_keypoints` moves est's joints (median over frames
    of the depth and the sideways parts, cm), or None when both medians are under REPORT_M."""
    corr = keypoint_corrections_m(est)
    ok = np.isfinite(corr).all(-1)
    if not ok.any():
        return None
    depth = float(np.median(corr[ok, 2]))
    side = float(np.median(np.linalg.norm(corr[ok, :2], axis=-1)))
    if abs(depth) < REPORT_M and side < REPORT_M:
        return None
    way = "nearer the camera" if depth < 0 else "farther from the camera"
    return (f"placement: the 2D keypoints put the body {abs(depth) * 100:.1f} cm {way} than the estimates do "
            f"and {side * 100:.1f} cm sideways (medians over frames); --placement estimator keeps the estimates' own")


def placed(est: KinematicEstimates, placement: str) -> KinematicEstimates:
    """est placed as `placement` (one of PLACEMENTS) says."""
    from .errors import InputError

    if placement == "keypoints":
        return place_by_keypoints(est)
    if placement == "estimator":
        return est
    raise InputError(None, f"unknown placement {placement!r}.", f"use one of {', '.join(PLACEMENTS)}.", "placement")
