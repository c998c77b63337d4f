"""Temporal filters for raw estimator output, applied before retargeting (`filter_estimates`).

Two filters over arrays (T, ...) sampled at fps, both NaN-aware: a sample that is NaN or whose
weight is 0 (an undetected keypoint, confidence 0) stays as it was and is used by no other sample,
so a gap neither fills in nor drags its neighbours towards a stale value.

* `one_euro`: the One-Euro filter (Casiez, Roussel, Vogel, CHI 2012): a first-order low-pass whose
  cutoff rises with the signal's speed, min_cutoff_hz + beta * speed, so slow motion is smoothed
  hard and fast motion keeps its timing. The original is causal and lags; offline we run it
  forwards and backwards and average the two passes (zero_lag, the default), which cancels the lag
  on a ramp exactly (the two passes lag by the same amount in opposite directions).
* `savgol`: Savitzky-Golay (Savitzky & Golay 1964), a centred local polynomial least-squares fit,
  weighted by confidence; no lag for polynomials up to its order.

Before either, `outliers` (Hampel's identifier) takes samples that jump far from their neighbours'
median out of the smoothing: they stay as they are and pull nobody (a left/right swap for one
frame would otherwise smear over the window; the pipeline's `clean_kinematics` repairs the frame).

Defaults of `filter_estimates` (the pipeline's): Savitzky-Golay of order 4 over 0.3 s (9 frames at
30 fps: white-noise variance x 0.42), outliers beyond 3 robust spreads. Chosen by measurement with
`diffphy bench accuracy --kinematics-only` (kinematic MPJPE / PA-MPJPE, mm): on clean mocap (CMU 131
and 02, Bandai walk and run) a setting may cost about 1 mm at most, and of those this one lowers
the noisy protocol's PA-MPJPE most (by 2-3 mm of 13-17 on CMU 131, 02 and the Bandai clips); clean
CMU moves by 0.1 mm, the clean Bandai run (fast motion at 30 fps) by 0.9-1.2 mm. Order 2 over 0.2 s smooths the same noise as much but costs the clean Bandai
run 2 mm; One-Euro costs clean mocap up to 1 mm at min_cutoff 1 Hz, beta 30 Hz/(m/s) and gains
only 1 mm (its low cutoff at rest also flattens slow sway, which mocap has); without outlier
rejection any smoothing made the noisy protocol worse (its 2 % swapped frames). On the Pose2Sim
MediaPipe track (errors of 100-200 mm, mostly not jitter) no filter changes MPJPE by 1 mm.
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError

if TYPE_CHECKING:
    from .estimates import KinematicEstimates

#: defaults; see the module docstring for why
SAVGOL_WINDOW_S = 0.3
SAVGOL_ORDER = 4
OUTLIER_THRESHOLD = 3.0
OUTLIER_WINDOW_S = 0.2
#: One-Euro: the least harmful setting on clean mocap that still smooths (see the docstring)
MIN_CUTOFF_HZ = 1.0
BETA_HZ_PER_M_S = 30.0
D_CUTOFF_HZ = 1.0


def _alpha(cutoff_hz, dt_s):
    """Smoothing factor of a first-order low-pass of that cutoff sampled every dt_s."""
    tau = 1.0 / (2.0 * np.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_s)


def _valid(x, weights):
    """(T, S) which samples take part: finite in every component and, with weights, weight > 0."""
    ok = np.isfinite(x).all(-1)
    if weights is not None:
        ok &= np.nan_to_num(np.asarray(weights, np.float64)) > 0
    return ok


def _one_euro_pass(x, ok, dt_s, min_cutoff_hz, beta, d_cutoff_hz):
    """Causal One-Euro over x (T, S, D); the speed is the norm over D (a point's speed, not one
    axis's). A sample that is not ok restarts the filter at the next ok sample."""
    out = x.copy()
    a_d = _alpha(d_cutoff_hz, dt_s)
    prev = np.full(x.shape[1:], np.nan)  # filtered
    raw_prev = np.full(x.shape[1:], np.nan)
    dprev = np.zeros(x.shape[1:-1])
    for t in range(x.shape[0]):
        live = ok[t] & np.isfinite(prev).all(-1)
        xt = np.where(ok[t][:, None], x[t], np.nan)
        # the raw signal's speed (not the filtered one's, as some implementations take): then a
        # ramp's speed is exact and the lag follows the closed form in `one_euro`
        speed = np.linalg.norm(xt - raw_prev, axis=-1) / dt_s
        dhat = np.where(live, a_d * np.nan_to_num(speed) + (1 - a_d) * dprev, 0.0)
        a = _alpha(min_cutoff_hz + beta * dhat, dt_s)[:, None]
        new = np.where(live[:, None], a * xt + (1 - a) * np.nan_to_num(prev), xt)
        out[t] = np.where(ok[t][:, None], new, x[t])
        prev = np.where(ok[t][:, None], new, np.nan)
        raw_prev = xt
        dprev = dhat
    return out


def one_euro(x: np.ndarray, fps: float, min_cutoff_hz: float = MIN_CUTOFF_HZ, beta: float = BETA_HZ_PER_M_S,
             d_cutoff_hz: float = D_CUTOFF_HZ, weights: np.ndarray | None = None, zero_lag: bool = True) -> np.ndarray:
    """One-Euro filter of points x (T, ..., D) (D coordinates per point, e.g. 3 for metres, 2 for
    pixels) sampled at fps; beta is in Hz per (unit of x per second).

    Cutoff min_cutoff_hz + beta * (the point's speed, low-passed at d_cutoff_hz). weights (T, ...)
    optional: samples with weight 0 (or NaN in x) are left as they are and restart the filter.
    zero_lag averages a forward and a backward pass. Lag of one causal pass on a ramp of speed v at
    steady state: tau = 1 / (2 pi fc) with fc = min_cutoff_hz + beta |v| (the ramp's speed is
    tracked exactly), as an exponential smoother with alpha = 1 / (1 + tau fps) lags by
    (1 - alpha) / alpha frames; the zero-lag filter passes the ramp unchanged.
    Returns an array of x's shape.
    """
    x = np.asarray(x, np.float64)
    if x.ndim < 2 or x.shape[0] == 0:
        raise InputError(None, f"expected points (T, ..., D), found shape {x.shape}.", "pass (T, K, D) arrays.", "x")
    if not (fps > 0 and min_cutoff_hz > 0 and beta >= 0 and d_cutoff_hz > 0):
        raise InputError(None, f"fps, min_cutoff_hz and d_cutoff_hz must be > 0 and beta >= 0, found fps={fps}, "
                         f"min_cutoff_hz={min_cutoff_hz}, beta={beta}, d_cutoff_hz={d_cutoff_hz}.",
                         "use the defaults.", "min_cutoff_hz")
    shape = x.shape
    xs = x.reshape(shape[0], -1, shape[-1])
    ok = _valid(xs, None if weights is None else np.asarray(weights).reshape(shape[0], -1))
    args = (1.0 / fps, min_cutoff_hz, beta, d_cutoff_hz)
    fwd = _one_euro_pass(xs, ok, *args)
    if zero_lag:
        bwd = _one_euro_pass(xs[::-1], ok[::-1], *args)[::-1]
        fwd = 0.5 * (fwd + bwd)
    return fwd.reshape(shape)


def savgol(x: np.ndarray, fps: float, window_s: float = SAVGOL_WINDOW_S, order: int = SAVGOL_ORDER,
           weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted Savitzky-Golay smoothing of x (T, ...) sampled at fps.

    Each ok sample (finite, weight > 0) becomes the value at its own time of the polynomial of
    `order` fitted by weighted least squares to the ok samples among the 2 m + 1 around it,
    m = floor(window_s fps / 2) (at least order + 2 of them, else it stays raw). weights (T, ...)
    or (T, ...) without x's last axis, default 1. With uniform weights and no gaps the centre
    value's white-noise variance drops by [(A^T A)^-1]_00 (A the polynomial basis at the window's
    offsets): 1 / (2 m + 1) for order 0 or 1, 3 (3 m^2 + 3 m - 1) / ((2 m - 1)(2 m + 1)(2 m + 3))
    for order 2 or 3, 0.42 for order 4 over 9 samples. Returns an array of x's shape.
    """
    x = np.asarray(x, np.float64)
    if x.ndim < 1 or x.shape[0] == 0:
        raise InputError(None, f"expected a series (T, ...), found shape {x.shape}.", "pass (T, K, D) arrays.", "x")
    m = int(np.floor(0.5 * window_s * fps + 1e-9))
    if m < 1 or order < 0 or 2 * m + 1 < order + 2:
        raise InputError(None, f"window {window_s} s at {fps} fps is {2 * m + 1} samples, too few for order {order}.",
                         "use a longer window or a lower order.", "window_s")
    T = x.shape[0]
    xs = x.reshape(T, -1)
    if weights is None:
        w = np.ones_like(xs)
    else:
        w = np.asarray(weights, np.float64)
        w = np.broadcast_to(w[..., None] if w.ndim == x.ndim - 1 else w, x.shape).reshape(T, -1)
    w = np.where(np.isfinite(xs) & (np.nan_to_num(w) > 0), np.nan_to_num(w), 0.0)
    xz = np.where(w > 0, xs, 0.0)
    out = xs.copy()
    offs = np.arange(-m, m + 1)
    A = np.vander(offs / m, order + 1, increasing=True)  # (2m+1, p+1), scaled for conditioning
    for t in range(T):
        idx = t + offs
        inside = (idx >= 0) & (idx < T)
        wt = np.zeros((2 * m + 1, xs.shape[1]))
        vt = np.zeros_like(wt)
        wt[inside], vt[inside] = w[idx[inside]], xz[idx[inside]]
        enough = (w[t] > 0) & ((wt > 0).sum(0) >= order + 2)
        if not enough.any():
            continue
        M = np.einsum("ks,ki,kj->sij", wt[:, enough], A, A)
        b = np.einsum("ks,ki,ks->si", wt[:, enough], A, vt[:, enough])
        coef = np.linalg.solve(M + 1e-12 * np.eye(order + 1), b[..., None])[..., 0]
        out[t, enough] = coef[:, 0]  # the polynomial at offset 0
    return out.reshape(x.shape)


def outliers(x: np.ndarray, fps: float, window_s: float = OUTLIER_WINDOW_S, threshold: float = OUTLIER_THRESHOLD,
             weights: np.ndarray | None = None) -> np.ndarray:
    """(T, ...) bool: samples of points x (T, ..., D) far from their neighbours' median (Hampel's
    identifier on the point's distance to the per-axis median over +-window_s / 2, in units of
    that distance's robust spread over the whole clip, 1.4826 x its median). Estimators swap left
    and right for a frame, and a smoothing window would spread that jump over its neighbours."""
    x = np.asarray(x, np.float64)
    T = x.shape[0]
    xs = x.reshape(T, -1, x.shape[-1])
    ok = _valid(xs, None if weights is None else np.asarray(weights).reshape(T, -1))
    m = max(1, int(round(0.5 * window_s * fps)))
    pad = np.full((m,) + xs.shape[1:], np.nan)
    xp = np.concatenate([pad, np.where(ok[..., None], xs, np.nan), pad])
    win = np.stack([xp[i:i + T] for i in range(2 * m + 1)])  # (2m+1, T, S, D)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows inside long gaps
        dev = np.linalg.norm(xs - np.nanmedian(win, 0), axis=-1)
        scale = 1.4826 * np.nanmedian(np.where(ok, dev, np.nan), 0)
    return (ok & (dev > threshold * np.nan_to_num(scale))).reshape(x.shape[:-1])


def filter_estimates(est: KinematicEstimates, method: str = "savgol", outlier_threshold: float = OUTLIER_THRESHOLD,
                     **kw) -> KinematicEstimates:
    """A copy of KinematicEstimates est whose joints_3d and keypoints_2d are filtered over time.

    method "savgol" (kw: window_s, order) or "one_euro" (kw: min_cutoff_hz, beta, d_cutoff_hz);
    "none" returns est unchanged. Samples that `outliers` flags (per point, 3D and 2D separately)
    are neither smoothed nor used. Confidences, NaNs and everything else are kept. One-Euro's 2D
    keypoints get beta divided by fx / (the body's median depth), pixels per metre there, so one
    beta (Hz per m/s) fits both.
    """
    if method in (None, "none"):
        return est
    conf = np.asarray(est.confidence_2d, np.float64)
    c3 = np.where(outliers(est.joints_3d, est.fps, threshold=outlier_threshold, weights=conf), 0.0, conf)
    c2 = np.where(outliers(est.keypoints_2d, est.fps, threshold=outlier_threshold, weights=conf), 0.0, conf)
    if method == "one_euro":
        j3 = one_euro(est.joints_3d, est.fps, weights=c3, **kw)
        with np.errstate(all="ignore"):
            depth = float(np.nanmedian(est.joints_3d[..., 2]))
        px_per_m = float(est.intrinsics[0]) / depth if np.isfinite(depth) and depth > 0 else 1.0
        kw2 = dict(kw)
        kw2["beta"] = kw.get("beta", BETA_HZ_PER_M_S) / px_per_m
        k2 = one_euro(est.keypoints_2d, est.fps, weights=c2, **kw2)
    elif method == "savgol":
        j3 = savgol(est.joints_3d, est.fps, weights=c3, **kw)
        k2 = savgol(est.keypoints_2d, est.fps, weights=c2, **kw)
    else:
        raise InputError(None, f"unknown temporal filter {method!r}.", "use savgol, one_euro or none.", "temporal_filter")
    return dataclasses.replace(est, joints_3d=j3, keypoints_2d=k2)
