"""Left/right label swaps in estimates: found by how smoothly the labelled points move, and undone.

Estimators that see a person from the side or the back can give the left limbs' keypoints the
right limbs' labels for a run of frames. MediaPipe does so on the Pose2Sim clip's cam02 for frames
41-73 of 100, in 2D and 3D together: its own 2D is then 260 px off the person and 15 px off once
the sides are exchanged. A single swapped frame is an outlier that the filter and
`pipeline.clean_kinematics` treat, but a run of them is a second, smooth track that retargeting
follows: the pose turns about and the body cannot.

A swap shows where the labels change: at the frame it begins, every left point jumps to where the
right one was and back. So each frame gets one of two labellings, as given or exchanged, and the
sequence chosen is the one whose points move least from frame to frame (a two-state Viterbi path):

    cost(t-1 -> t) = mean over lateral points of |x_t - x_{t-1}|^2 / size^2, 2D and 3D summed,
                     + SWITCH_COST where the labelling changes

2D keypoints in pixels and 3D joints relative to their centroid in metres are each divided by the
clip's median spread of the points about their centroid (the size), so the two terms weigh alike
and the cost has no unit. Points are weighted by the lower confidence of the two frames; frames
without a detection are skipped (their neighbours are compared across the gap). The path is
defined up to exchanging every frame at once; the estimator is taken to be right in most frames,
so the labelling as given holds in the majority. A frame's 2D and 3D are exchanged together: the
estimators we read give both from one detection.

SWITCH_COST 0.05 is a change in the mean squared displacement of a fifth of the body's spread, which
a swap of limbs that are apart exceeds many times and a frame of noise does not reach (checked on
clean mocap, where no frame is exchanged, and on the error model's single swapped frames,
tests/test_side_swaps.py).

    est, swapped = unswapped(est)     # swapped: (T,) bool, the frames whose sides were exchanged
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from . import skeleton

if TYPE_CHECKING:
    from .estimates import KinematicEstimates

#: the cost of changing the labelling between two frames (module docstring)
SWITCH_COST = 0.05


def _relative(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, float]:
    """Points (T, K, D) about their weighted centroid per frame, and the clip's median spread (RMS
    distance to the centroid, in the points' unit; NaN where no frame has two weighted points)."""
    w = np.where(np.isfinite(points).all(-1), weights, 0.0)
    x = np.nan_to_num(points)
    ws = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (w[..., None] * x).sum(1) / ws[:, None]
        spread = np.sqrt((w * ((x - c[:, None]) ** 2).sum(-1)).sum(1) / ws)
    ok = (w > 0).sum(1) >= 2
    return x - np.nan_to_num(c)[:, None], float(np.median(spread[ok])) if ok.any() else float("nan")


def transition_costs(est: KinematicEstimates) -> tuple[np.ndarray, np.ndarray]:
    """Costs of the labellings of consecutive detected frames (module docstring, without the
    switch cost): (frames (N,) indices of the detected frames, cost (N-1, 2, 2)), where cost[i, a, b]
    is the move from frame frames[i] labelled a to frames[i + 1] labelled b (0 as given, 1 exchanged)."""
    perm = skeleton.mirror_permutation(est.convention)
    lateral = perm != np.arange(perm.size)
    conf = np.clip(np.nan_to_num(np.asarray(est.confidence_2d, np.float64)), 0.0, 1.0)
    uv = np.asarray(est.keypoints_2d, np.float64)
    j3 = np.asarray(est.joints_3d, np.float64)
    w2 = np.where(np.isfinite(uv).all(-1), conf, 0.0)
    w3 = np.where(np.isfinite(j3).all(-1) & (conf > 0), 1.0, 0.0)  # 3D carries no confidence of its own
    w2[est.bad_mask()] = 0.0
    w3[est.bad_mask()] = 0.0
    frames = np.flatnonzero(((w2 > 0) | (w3 > 0))[:, lateral].sum(1) >= 2)
    cost = np.zeros((max(frames.size - 1, 0), 2, 2))
    for points, weights in ((uv, w2), (j3, w3)):
        pts, size = _relative(points, weights)
        if not np.isfinite(size) or size <= 0:
            continue
        p = pts[frames] / size
        ww = weights[frames]
        for a in (0, 1):
            for b in (0, 1):
                pa = p[:-1][:, perm] if a else p[:-1]
                pb = p[1:][:, perm] if b else p[1:]
                wa = ww[:-1][:, perm] if a else ww[:-1]
                wb = ww[1:][:, perm] if b else ww[1:]
                wm = np.minimum(wa, wb) * lateral
                d = (wm * ((pb - pa) ** 2).sum(-1)).sum(1)
                with np.errstate(invalid="ignore", divide="ignore"):
                    cost[:, a, b] += np.where(wm.sum(1) > 0, d / wm.sum(1), 0.0)
    return frames, cost


def swapped_frames(est: KinematicEstimates, switch_cost: float = SWITCH_COST) -> np.ndarray:
    """(T,) bool: the frames whose left and right labels the estimator exchanged (module docstring)."""
    T = est.n_frames
    out = np.zeros(T, bool)
    if est.convention not in skeleton.CONVENTION_NAMES:
        return out
    frames, cost = transition_costs(est)
    if frames.size < 2:
        return out
    switch = np.array([[0.0, switch_cost], [switch_cost, 0.0]])
    total = np.zeros(2)
    back = np.zeros((frames.size, 2), np.int64)
    for i in range(cost.shape[0]):
        cand = total[:, None] + cost[i] + switch  # [from, to]
        back[i + 1] = np.argmin(cand, 0)
        total = cand[back[i + 1], (0, 1)]
    state = np.zeros(frames.size, np.int64)
    state[-1] = int(np.argmin(total))
    for i in range(frames.size - 1, 0, -1):
        state[i - 1] = back[i, state[i]]
    if state.sum() * 2 > state.size:  # the estimator is right in most frames
        state = 1 - state
    out[frames] = state.astype(bool)
    return out


def exchanged(est: KinematicEstimates, frames: np.ndarray) -> KinematicEstimates:
    """A copy of est with left and right exchanged in the 2D keypoints, their confidences and the
    3D joints of the frames (T,) bool."""
    perm = skeleton.mirror_permutation(est.convention)
    frames = np.asarray(frames, bool)

    def swap(a):
        a = np.array(a, copy=True)
        a[frames] = a[frames][:, perm]
        return a

    return dataclasses.replace(est, keypoints_2d=swap(est.keypoints_2d), confidence_2d=swap(est.confidence_2d),
                               joints_3d=swap(est.joints_3d))


def as_read(est: KinematicEstimates | None, frames: np.ndarray | list[int] | None) -> KinematicEstimates | None:
    """est as the reconstruction read it: exchanged in `frames` (frame indices, or (T,) bool; indices
    past est's end are ignored), the frames `unswapped` found. est itself when none (or est is None),
    so the 2D error of both rows is against the keypoints the body was fitted to."""
    if est is None:
        return None
    frames = np.asarray(frames if frames is not None else [])
    if frames.dtype != bool:
        idx = frames.astype(np.int64)
        frames = np.zeros(est.n_frames, bool)
        frames[idx[(idx >= 0) & (idx < est.n_frames)]] = True
    return exchanged(est, frames[: est.n_frames]) if frames.any() else est


def unswapped(est: KinematicEstimates) -> tuple[KinematicEstimates, np.ndarray]:
    """(est with its swapped frames exchanged back, those frames (T,) bool); est itself, unchanged,
    when no frame is swapped."""
    frames = swapped_frames(est)
    return (exchanged(est, frames) if frames.any() else est), frames
