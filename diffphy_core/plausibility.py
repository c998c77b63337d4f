"""Plausibility checks on estimates, run before any compute, and on the fitted ground.

A file can pass `estimates.validate` (right shapes, finite numbers, metres-sized 3D) and still be
wrong in ways that waste a long reconstruction or make it meaningless. These checks name the file,
the frames and the fix:

(a) 2D outside the image: a frame whose detected 2D keypoints lie mostly (> 50 %) more than 10 %
    of the image size beyond its borders is off-image; if that is half of the frames or more, the
    2D are in the wrong units or the image size is wrong: InputError. Fewer: a warning. 2D that span
    under 2 px in every frame of a larger image are normalised coordinates: InputError.
(b) 3D body size: the body height the pipeline would build from the 3D bone lengths (thigh, shin,
    upper arm, forearm against our 1.75 m body, `body.make_body`) outside 0.8-2.5 m means wrong
    units: InputError naming the unit or the factor that makes it 1.7 m.
(c) jumps: between consecutive frames with a detection, the 3D pelvis moving sideways more than
    0.35 body heights (in depth, the least certain axis, twice that), the 2D torso centre (mid
    shoulders and hips) moving more than 0.35 / 0.3 = 1.17 torso lengths, the 2D torso length
    changing by a factor over 1.6, or the 3D body height (long bones) by a factor over 1.3, means
    another person or a tracking loss: 0.35 body heights per frame is 18 m/s at 30 fps, which no
    person moves, while a switch to someone else or a lost track does. Below 17 fps the limit is
    a 10 m/s sprint per frame instead; across frames without a detection it grows by a 5 m/s run
    per frame in between, and the size factors compound per second in between. Sizes are medians
    of 5 frames either side and the 2D checks skip torso keypoints with confidence under 0.3, so
    detector noise is no jump (clean up to 4x the demo's error model, and on the Pose2Sim MediaPipe
    clips). The clip is cut at each jump; the longest piece is kept, and so is every piece that
    passes the same test against the last kept one (a glitch and back); the others are marked bad
    with a warning, or, if that is more than half the clip, InputError.
(d) ground: after the ground fit, the median over frames of the lowest foot point's height more
    than 10 cm from the plane (above or below) is a warning naming the fix (set the ground in the
    studio); frames with a foot over a box are left out.
(e) left/right: frames whose left and right labels the estimator exchanged, which pipeline.prepare
    exchanged back (side_swaps), are named with a warning.

    warnings = check_estimates(est)          # (a)-(c): raises InputError, or returns warnings
    est = screened(est)                      # the same, with (c)'s frames added to est.bad_frames
    warnings += check_ground(setup, est)     # (d), after pipeline.prepare
    warnings += check_side_swaps(setup, est) # (e) frames whose left and right prepare exchanged back
    all_warnings = setup_warnings(est, setup)   # (a)-(e) for the studio
"""
from __future__ import annotations

import dataclasses
import warnings as _warnings
from typing import TYPE_CHECKING

import numpy as np

from . import skeleton
from .errors import InputError

if TYPE_CHECKING:
    from pathlib import Path

    from .clip_setup import Setup
    from .estimates import KinematicEstimates

#: (a) a keypoint is off-image beyond this fraction of the image size past a border
OFFSCREEN_MARGIN = 0.10
#: (a) a frame is off-image when more than this fraction of its detected keypoints are
OFFSCREEN_FRAME_FRACTION = 0.5
#: (a) the clip is refused when at least this fraction of its detected frames is off-image
OFFSCREEN_CLIP_FRACTION = 0.5
#: (a) 2D spanning fewer pixels than this in every frame (of an image larger than 50 px) are normalised
NORMALISED_SPAN_PX = 2.0
#: (b) plausible body height from the 3D, metres
HEIGHT_RANGE_M = (0.8, 2.5)
#: (c) the 3D pelvis may move this many body heights in one frame (twice that in depth) ...
JUMP_BODY_HEIGHTS = 0.35
#: ... or, at low frame rates, this speed in body heights per second (6 ~ 10 m/s for 1.7 m)
JUMP_BODY_HEIGHTS_PER_S = 6.0
#: ... plus, across frames without a detection, this speed (3 ~ 5 m/s, a run) per frame in between
GAP_BODY_HEIGHTS_PER_S = 3.0
#: (c) the 2D torso (shoulder centre to hip centre) is about this many body heights: 2D limits in torso lengths
TORSO_BODY_HEIGHTS = 0.3
#: (c) 2D checks use frames whose four torso keypoints (shoulders, hips) have at least this confidence
TORSO_MIN_CONFIDENCE = 0.3
#: (c) one frame may change the 2D torso length by at most this factor (compounding per second in between) ...
SIZE_JUMP_2D = 1.6
#: ... and the 3D body height by at most this factor
SIZE_JUMP_3D = 1.3
#: (c) sizes are compared as medians of up to this many frames either side of a frame change
SIZE_WINDOW = 5
#: (c) the clip is refused when more than this fraction of its frames is cut away
JUMP_CLIP_FRACTION = 0.5
#: (d) the feet's median lowest point may be this far from the ground plane, metres
GROUND_FEET_M = 0.10


@dataclasses.dataclass(frozen=True)
class PlausibilityWarning:
    """One finding for the user: which check, file and field, which frames (inclusive ranges),
    what is wrong and what to do. str() gives the one-line message."""

    check: str  # "offscreen_2d" | "jump" | "ground" | "side_swap"
    path: str
    field: str | None
    frames: tuple[tuple[int, int], ...]
    problem: str
    fix: str

    def __str__(self) -> str:
        where = self.path + (f", field '{self.field}'" if self.field else "")
        return f"{where}: {self.problem} Fix: {self.fix}"


def frame_ranges(mask: np.ndarray) -> tuple[tuple[int, int], ...]:
    """Inclusive (first, last) runs of True in a (T,) mask."""
    m = np.asarray(mask, bool)
    if not m.any():
        return ()
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m.astype(np.int8), [0]])))
    return tuple((int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2]))


def format_ranges(ranges: tuple[tuple[int, int], ...], limit: int = 6) -> str:
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in ranges[:limit]]
    more = f" and {len(ranges) - limit} more" if len(ranges) > limit else ""
    return ("frame " if len(ranges) == 1 and ranges[0][0] == ranges[0][1] else "frames ") + ", ".join(parts) + more


def _path(est, path) -> str:
    if path is not None:
        return str(path)
    return str(getattr(est, "source", None) or "<estimates>")


# ---------------------------------------------------------------- (a) 2D inside the image
def _check_2d(est, path: str) -> list[PlausibilityWarning]:
    kp = np.asarray(est.keypoints_2d, np.float64)
    det = np.isfinite(kp).all(-1) & (np.nan_to_num(est.confidence_2d) > 0)
    if est.bad_frames is not None:
        det &= ~np.asarray(est.bad_frames, bool)[:, None]
    frames = det.any(1)
    if not frames.any():
        return []
    W, H = (float(v) for v in est.image_size)
    x, y = kp[..., 0], kp[..., 1]
    span = np.zeros(len(kp))
    for t in np.flatnonzero(frames):
        q = kp[t][det[t]]
        span[t] = float(np.max(q.max(0) - q.min(0))) if len(q) >= 2 else np.inf
    if max(W, H) > 50 and np.all(span[frames] < NORMALISED_SPAN_PX):
        hi = np.nanmax(np.where(det[..., None], kp, np.nan), axis=(0, 1))
        raise InputError(path, f"the 2D keypoints span less than {NORMALISED_SPAN_PX:g} px in every frame "
                         f"({format_ranges(frame_ranges(frames))}; largest coordinate x {hi[0]:.3g}, y {hi[1]:.3g}) "
                         f"of a {W:.0f}x{H:.0f} image: normalised coordinates, not pixels.",
                         f"multiply x by the image width ({W:.0f}) and y by the height ({H:.0f}), or import "
                         "with `diffphy import FORMAT ...`, which converts them.", "keypoints_2d")
    mx, my = OFFSCREEN_MARGIN * W, OFFSCREEN_MARGIN * H
    out = (x < -mx) | (x > W + mx) | (y < -my) | (y > H + my)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(frames, (out & det).sum(1) / np.maximum(det.sum(1), 1), 0.0)
    off = frames & (frac > OFFSCREEN_FRAME_FRACTION)
    if not off.any():
        return []
    ranges = frame_ranges(off)
    pts = kp[off][det[off]]
    lo, hi = pts.min(0), pts.max(0)
    reach = max(np.max(np.abs(pts[:, 0])) / W, np.max(np.abs(pts[:, 1])) / H)
    share = 100.0 * off.sum() / frames.sum()
    where = (f"{format_ranges(ranges)} ({share:.0f}% of the frames with a detection): most 2D keypoints lie outside "
             f"the {W:.0f}x{H:.0f} image (x {lo[0]:.4g}..{hi[0]:.4g}, y {lo[1]:.4g}..{hi[1]:.4g} px)")
    if reach > 10:
        why = (f"the keypoints reach {reach:.0f}x the image size: scaled (x1000?) or not in pixels; store keypoints_2d "
               "in pixels of the video frame (origin top-left, x right, y down).")
    elif lo[0] >= -mx and lo[1] >= -my:
        why = (f"the keypoints fit a {np.ceil(hi[0]):.0f}x{np.ceil(hi[1]):.0f} image or larger: if that is the video's "
               "size, pass --width W --height H to `diffphy import` (or store image_size = [W, H]); else check "
               "the 2D units (pixels, not scaled).")
    else:
        why = ("check the 2D units (pixels from the top-left corner, x right, y down; normalised coordinates times "
               "width and height) and the image size (--width/--height at `diffphy import`).")
    if off.sum() >= OFFSCREEN_CLIP_FRACTION * frames.sum():
        raise InputError(path, f"in {where}.", why, "keypoints_2d")
    return [PlausibilityWarning(
        "offscreen_2d", path, "keypoints_2d", ranges,
        f"in {where}: the subject is out of view there, and the image loss follows keypoints the camera cannot see.",
        "if the subject really leaves the view, mark those frames bad in the studio (Edit tab, Bad frames) or trim "
        "the clip; if the subject is in view, " + why)]


# ---------------------------------------------------------------- (b) 3D size
_HEIGHT_BONES = {"thigh": [("l_hip", "l_knee"), ("r_hip", "r_knee")],
                 "shin": [("l_knee", "l_ankle"), ("r_knee", "r_ankle")],
                 "upper_arm": [("l_shoulder", "l_elbow"), ("r_shoulder", "r_elbow")],
                 "forearm": [("l_elbow", "l_wrist"), ("r_elbow", "r_wrist")]}


def _bone_ratios(lm3: np.ndarray) -> np.ndarray:
    """(T, S) each long bone's length (mean of its sides) over our 1.75 m body's; NaN if unseen."""
    rest = skeleton.rest_landmarks_default()
    L = skeleton.LANDMARKS.index
    cols = []
    for pairs in _HEIGHT_BONES.values():
        d = np.stack([np.linalg.norm(lm3[:, L(a)] - lm3[:, L(b)], axis=-1) for a, b in pairs], 1)
        ref = np.mean([np.linalg.norm(rest[L(a)] - rest[L(b)]) for a, b in pairs])
        cols.append(np.nanmean(d, 1) / ref)
    return np.stack(cols, 1)


def body_heights_m(est: KinematicEstimates) -> tuple[np.ndarray, float]:
    """((T,) per-frame body height from the long bones' 3D lengths (NaN where unseen), the clip's
    height, which is the one `body.body_from_estimates` builds without a given height; NaN if
    no long bone is seen)."""
    from . import body

    lm3, _, _ = est.landmarks()
    with np.errstate(all="ignore"), _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames and segments are expected
        per_frame = skeleton.DEFAULT_HEIGHT_M * np.nanmedian(_bone_ratios(lm3), 1)
        seg = body.measure_segments(lm3)
    if not any(s in seg for s in _HEIGHT_BONES):
        return per_frame, float("nan")
    return per_frame, float(body.make_body(None, None, seg).height_m)


def _check_size(est, path: str, per_frame: np.ndarray, clip: float) -> None:
    lo, hi = HEIGHT_RANGE_M
    if not np.isfinite(clip) or lo <= clip <= hi:
        return
    bad = np.isfinite(per_frame) & ((per_frame < lo) | (per_frame > hi))
    if not bad.any():
        bad = np.isfinite(per_frame)
    units = {"feet": 0.3048, "inches": 0.0254, "centimetres": 0.01, "millimetres": 0.001}
    unit = next((n for n, u in units.items() if lo <= clip * u <= hi), None)
    how = (f"they look like {unit}: multiply by {units[unit]:g}" if unit
           else f"multiply by about {1.7 / clip:.3g} for a 1.7 m body")
    raise InputError(path, f"the body is {clip:.3g} m tall from its 3D bone lengths ({format_ranges(frame_ranges(bad))}), "
                     f"outside {lo:g}-{hi:g} m: the 3D joints are in the wrong units or scale.",
                     f"store joints_3d in metres ({how}), or re-import with the right --unit.", "joints_3d")


# ---------------------------------------------------------------- (c) jumps
def _jump_cuts(est, heights: np.ndarray, clip_height: float):
    """(valid frame indices, cut frames {frame: reason} where a valid frame jumps from the previous
    valid one, test(before, after) -> reason or "" for two runs of valid frames, before < after).

    Movement is measured between the last frame before and the first after; sizes between the
    medians of up to SIZE_WINDOW frames either side, so that keypoint noise is no jump."""
    lm3, lm2, conf = est.landmarks()
    L = skeleton.LANDMARKS.index
    pelvis = lm3[:, L("pelvis")]
    # a torso keypoint the detector doubts (an outlier, mostly) would fake a jump of the 2D centre or size
    sure2 = conf[:, [L(n) for n in ("l_shoulder", "r_shoulder", "l_hip", "r_hip")]].min(1) >= TORSO_MIN_CONFIDENCE
    sh = 0.5 * (lm2[:, L("l_shoulder")] + lm2[:, L("r_shoulder")])
    hp = 0.5 * (lm2[:, L("l_hip")] + lm2[:, L("r_hip")])
    centre2, torso2 = 0.5 * (sh + hp), np.linalg.norm(sh - hp, axis=-1)
    has_det = np.asarray(est.confidence_2d).max(1) > 0
    ok3 = np.isfinite(pelvis).all(-1) & has_det
    ok2 = np.isfinite(centre2).all(-1) & (torso2 > 1.0) & has_det & sure2
    okh = np.isfinite(heights) & (heights > 0) & ok3
    h = clip_height if np.isfinite(clip_height) and clip_height > 0 else skeleton.DEFAULT_HEIGHT_M
    fps = float(est.fps)
    one = max(JUMP_BODY_HEIGHTS, JUMP_BODY_HEIGHTS_PER_S / fps)

    def allowed(g: int) -> float:
        """Body heights the body may move over g frames."""
        return one + GAP_BODY_HEIGHTS_PER_S * (g - 1) / fps

    def size(values, ok, frames):
        f = frames[ok[frames]]
        return float(np.median(values[f])) if len(f) else float("nan")

    def test(before: np.ndarray, after: np.ndarray) -> str:
        a, b = int(before[-1]), int(after[0])
        g = b - a
        grow = 1.0 + (g - 1) / fps
        if ok3[a] and ok3[b]:
            d = pelvis[b] - pelvis[a]
            if np.hypot(d[0], d[1]) > allowed(g) * h or abs(d[2]) > 2 * allowed(g) * h:
                return f"the 3D pelvis moves {np.linalg.norm(d):.2f} m"
        if ok2[a] and ok2[b]:
            ref = 0.5 * (torso2[a] + torso2[b])
            d2 = float(np.linalg.norm(centre2[b] - centre2[a]))
            if d2 > allowed(g) / TORSO_BODY_HEIGHTS * ref:
                return f"the 2D body centre moves {d2:.0f} px ({d2 / ref:.1f} torso lengths)"
        r = size(torso2, ok2, after[:SIZE_WINDOW]) / size(torso2, ok2, before[-SIZE_WINDOW:])
        if np.isfinite(r) and max(r, 1 / r) > SIZE_JUMP_2D ** grow:
            return f"the 2D torso length changes x{r:.2f}"
        r = size(heights, okh, after[:SIZE_WINDOW]) / size(heights, okh, before[-SIZE_WINDOW:])
        if np.isfinite(r) and max(r, 1 / r) > SIZE_JUMP_3D ** grow:
            return f"the 3D body size changes x{r:.2f}"
        return ""

    idx = np.flatnonzero(ok3 | ok2)
    cuts: dict[int, str] = {}
    for i in range(1, len(idx)):
        why = test(idx[max(0, i - SIZE_WINDOW):i], idx[i:i + SIZE_WINDOW])
        if why:
            cuts[int(idx[i])] = why
    return idx, cuts, test


def jump_frames(est: KinematicEstimates, heights: np.ndarray | None = None, clip_height: float | None = None,
                ) -> tuple[np.ndarray, list[tuple[int, int, str]]]:
    """(T,) frames to mark bad for jumps (check (c)), and [(first, last, reason)] per cut-away piece."""
    if heights is None or clip_height is None:
        heights, clip_height = body_heights_m(est)
    T = est.n_frames
    idx, cuts, test = _jump_cuts(est, heights, clip_height)
    if not cuts:
        return np.zeros(T, bool), []
    # runs of valid frames between cuts
    bounds = [0] + [int(np.searchsorted(idx, t)) for t in sorted(cuts)] + [len(idx)]
    pieces = [idx[i:j] for i, j in zip(bounds[:-1], bounds[1:]) if j > i]
    ref = max(range(len(pieces)), key=lambda k: len(pieces[k]))
    keep = {ref}
    for order in (range(ref + 1, len(pieces)), range(ref - 1, -1, -1)):
        last = ref
        for k in order:
            pair = (pieces[last], pieces[k]) if k > last else (pieces[k], pieces[last])
            if not test(*pair):
                keep.add(k)
                last = k
    bad = np.zeros(T, bool)
    found = []
    for k, piece in enumerate(pieces):
        if k not in keep:
            a, b = int(piece[0]), int(piece[-1])
            bad[a:b + 1] = True
            # a piece before the kept one has no cut at its start: the cut after it tells why
            after = cuts.get(int(pieces[k + 1][0]), "") if k + 1 < len(pieces) else ""
            found.append((a, b, cuts.get(a) or after))
    return bad, found


def _check_jumps(est, path: str, heights, clip) -> tuple[list[PlausibilityWarning], np.ndarray]:
    bad, found = jump_frames(est, heights, clip)
    if not bad.any():
        return [], bad
    ranges = frame_ranges(bad)
    first = found[0]
    problem = (f"{format_ranges(ranges)} ({bad.sum()} of {est.n_frames}) jump away from the rest of the clip "
               f"({first[2]} in one frame at frame {first[0]}): another person or a tracking loss.")
    if bad.mean() > JUMP_CLIP_FRACTION:
        raise InputError(path, problem + " That is most of the clip.",
                         "re-run the estimator with single-person tracking, or trim the clip to the frames of one "
                         "person (e.g. --seconds).", "joints_3d")
    return [PlausibilityWarning("jump", path, "joints_3d", ranges, problem + " They are marked bad (left out of the "
                                "image and pose losses).", "check those frames in the studio; re-run the estimator "
                                "with single-person tracking if the wrong person was followed.")], bad


# ---------------------------------------------------------------- entry points
def check_estimates(est: KinematicEstimates, path: Path | str | None = None) -> list[PlausibilityWarning]:
    """Checks (a)-(c) (module docstring): raises InputError for estimates not worth a run, returns
    the warnings otherwise. Fast (NumPy over the frames, no IK)."""
    return _screen(est, path)[0]


def _screen(est, path=None):
    p = _path(est, path)
    out = _check_2d(est, p)
    heights, clip = body_heights_m(est)
    _check_size(est, p, heights, clip)
    w, bad = _check_jumps(est, p, heights, clip)
    return out + w, bad


def screened(est: KinematicEstimates, path: Path | str | None = None) -> KinematicEstimates:
    """`check_estimates`, then the estimates with check (c)'s frames added to bad_frames (the
    same object when there are none). pipeline.prepare runs its input through this."""
    _, bad = _screen(est, path)
    if not bad.any():
        return est
    prev = np.zeros(est.n_frames, bool) if est.bad_frames is None else np.asarray(est.bad_frames, bool)
    return dataclasses.replace(est, bad_frames=prev | bad)


def check_ground(setup: Setup, est: KinematicEstimates | None = None, path: Path | str | None = None) -> list[PlausibilityWarning]:
    """Check (d) on a prepared Setup: the feet's median lowest point vs the ground plane (z = 0)."""
    from . import metrics

    p = _path(est, path)
    q = np.asarray(setup.kin_qpos_frames, np.float64)
    feet = metrics.foot_points(setup.body, q)  # (T, 2, P, 3)
    flat = feet.reshape(feet.shape[0], -1, 3)
    k = np.argmin(flat[..., 2], 1)
    low = flat[np.arange(len(flat)), k]
    use = ~np.asarray(setup.bad_frames, bool) & np.isfinite(low).all(-1)
    for b in setup.scene.boxes:
        reach = float(np.linalg.norm(b.half_size_m[:2])) + 0.05
        use &= np.hypot(low[:, 0] - b.center_m[0], low[:, 1] - b.center_m[1]) > reach
    if use.sum() < max(3, 0.2 * len(low)):
        return []
    z = float(np.median(low[use, 2]))
    if abs(z) <= GROUND_FEET_M:
        return []
    where = "above" if z > 0 else "below"
    return [PlausibilityWarning(
        "ground", p, "ground", frame_ranges(use),
        f"the feet's lowest point is a median {100 * abs(z):.0f} cm {where} the estimated ground over "
        f"{format_ranges(frame_ranges(use))} (more than {100 * GROUND_FEET_M:.0f} cm): the ground estimate does "
        "not fit this clip, and physics would make the body " + ("fall to it." if z > 0 else "rise out of it."),
        "set the ground in the studio (Edit tab, Ground: move the camera gizmo or type the camera position and "
        "rotation until the feet stand on the grid), then reconstruct.")]


def check_side_swaps(setup: Setup, est: KinematicEstimates, path: Path | str | None = None) -> list[PlausibilityWarning]:
    """(e) the frames whose left and right labels pipeline.prepare exchanged back (side_swaps): the
    user should know that the estimator lost the sides there, and may mark them bad."""
    frames = setup.swapped_frames
    if frames is None or not np.any(frames):
        return []
    ranges = frame_ranges(frames)
    n = int(np.sum(frames))
    return [PlausibilityWarning(
        "side_swap", _path(est, path), "keypoints_2d", ranges,
        f"the estimates exchange the body's left and right in {n} frame{'s' * (n != 1)} ({format_ranges(ranges)}); "
        "they were exchanged back before retargeting.",
        "nothing, if the body turns as it should there; else mark those frames bad (the studio's Edit tab, "
        "or bad_frames in the estimates file).")]


def setup_warnings(est: KinematicEstimates, setup: Setup, path: Path | str | None = None) -> list[PlausibilityWarning]:
    """Every warning of checks (a)-(e) for a clip and its prepared Setup (the studio shows these).
    Raises InputError where check_estimates would."""
    return check_estimates(est, path) + check_ground(setup, est, path) + check_side_swaps(setup, est, path)
