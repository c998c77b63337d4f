"""The paper's metrics (DiffPhy supplement) as pure numpy functions, and `report` for a result.

Units: positions in metres in, joint errors out in millimetres, 2D errors in pixels, foot skate and
contact as percentages. A function that has nothing to measure (every entry masked out) returns
None, never NaN, so its value can go straight into JSON.

Conventions chosen here (the paper leaves them open):
- MPJPE (translation-aligned) subtracts the pelvis landmark per frame from both tracks; in a frame
  where the pelvis is masked out, it subtracts the mean of the joints valid in both tracks instead.
  The pelvis itself then counts with error 0, as in the Human3.6M protocol.
- MPJPE-PA aligns each frame separately (similarity transform: scale, rotation, translation,
  Umeyama 1991) over that frame's valid joints; frames with fewer than 3 valid joints are skipped.
- MPJPE-2d is the plain mean pixel distance over keypoints with confidence > 0 (a detected
  keypoint counts once, whatever its score); pass weighted=True for the confidence-weighted mean.
- TV uses second differences per frame (a_t = x_{t+1} - 2 x_t + x_{t-1}, metres per frame²), so TV
  is in metres and depends on the frame rate: compare tracks only at the same fps (the benchmarks
  run at 30 fps). |.| is the Euclidean norm of the 3D difference; 1/T averages over the T - 3
  differences that exist.
- Foot skate (the paper's supplement): the % of adjacent frame pairs in which a foot that is in
  contact with the ground in both frames moves >= 2 cm horizontally. Contact: some of the foot's
  lowest surface points (capsule end-sphere bottoms) lie within 5 mm of the plane z = 0
  (CONTACT_HEIGHT_M), the same band for the kinematic and the physics track, both on our capsule
  body. "The foot moves": each of its points in contact in both frames moved >= 2 cm (a foot
  rolling over its heel or toes keeps one contact point still and does not count; a sliding foot
  moves them all). The older 2 cm band is kept as `foot_skate_2cm_band_pct` / `contact_2cm_band_pct`
  so that earlier rows stay comparable.
- Continuity (`continuity_max_mm`): the largest |x_{k+1} - x_k - dt v_{k+1}| of the root over all
  simulation steps, x the root position before each step and v its velocity; a stored motion that
  is one simulation (semi-implicit Euler) scores ~0, a re-anchored window start scores its jump.
- Fell (`fell`): the simulated root stays more than FALL_DROP_M below the kinematic root for at
  least FALL_SECONDS in a row.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import body as body_mod
from . import camera, skeleton

if TYPE_CHECKING:
    from .estimates import KinematicEstimates
    from .result import ReconstructionResult
    from .scene import Scene

#: a foot point counts as touching the ground within this height (m): the paper's 5 mm
CONTACT_HEIGHT_M = 0.005
#: the band the benches used before the paper's (m); its figures are kept under *_2cm_band_pct
#: keys. Measured on clean CMU 02_01 walk: kinematics 21.8 % skate with this band, 14.5 % with 5 mm;
#: the extra counts are low-swinging feet.
CONTACT_HEIGHT_2CM_M = 0.02
#: a foot in contact that moves this far (m, horizontally) between two frames is skating (paper)
SKATE_MOVE_M = 0.02
#: `fell`: the root this far (m) below the kinematic root ...
FALL_DROP_M = 0.3
#: ... for at least this long (s)
FALL_SECONDS = 1.0
PELVIS = skeleton.LANDMARKS.index("pelvis")
FOOT_BODIES = ("l_ankle", "r_ankle")


def _as3(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _mask(pred: np.ndarray, ref: np.ndarray, mask) -> np.ndarray:
    """(T, J) entries that are finite in both tracks and not masked out."""
    m = np.isfinite(pred).all(-1) & np.isfinite(ref).all(-1)
    if mask is not None:
        m &= np.asarray(mask, bool)
    return m


def _mean_mm(err_m: np.ndarray, m: np.ndarray):
    return float(err_m[m].mean() * 1000.0) if m.any() else None


def mpjpe_g(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Global mean per-joint position error (mm), no alignment.

    pred, ref (T, J, 3) metres in the same frame; mask (T, J) bool, True = count this joint.
    """
    pred, ref = _as3(pred), _as3(ref)
    m = _mask(pred, ref, mask)
    return _mean_mm(np.linalg.norm(np.nan_to_num(pred - ref), axis=-1), m)


def mpjpe(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
          root_index: int | None = PELVIS) -> float | None:
    """Per-frame translation-aligned MPJPE (mm): each track minus its root joint per frame.

    root_index: joint subtracted (default our pelvis landmark); in frames where it is masked out,
    or with root_index=None, the mean of the joints valid in both tracks is subtracted instead.
    """
    pred, ref = _as3(pred), _as3(ref)
    m = _mask(pred, ref, mask)
    p0, r0 = np.nan_to_num(pred), np.nan_to_num(ref)
    cnt = np.maximum(m.sum(1, keepdims=True), 1)[..., None]
    p_c = (p0 * m[..., None]).sum(1, keepdims=True) / cnt
    r_c = (r0 * m[..., None]).sum(1, keepdims=True) / cnt
    if root_index is not None:
        has_root = m[:, root_index][:, None, None]
        p_c = np.where(has_root, p0[:, root_index:root_index + 1], p_c)
        r_c = np.where(has_root, r0[:, root_index:root_index + 1], r_c)
    err = np.linalg.norm((p0 - p_c) - (r0 - r_c), axis=-1)
    return _mean_mm(err, m)


def similarity_align(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Best similarity transform of points X (N, 3) onto Y (N, 3) (Umeyama 1991); returns s R X + t."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var = float((Xc ** 2).sum())
    if var <= 0:
        return np.broadcast_to(my, X.shape).copy()
    U, S, Vt = np.linalg.svd(Xc.T @ Yc)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    s = float(np.sum(S * np.diag(D))) / var
    return s * Xc @ R.T + my


def mpjpe_pa(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Procrustes-aligned MPJPE (mm): per frame, scale + rotation + translation of pred onto ref."""
    pred, ref = _as3(pred), _as3(ref)
    m = _mask(pred, ref, mask)
    errs = []
    for t in range(pred.shape[0]):
        sel = m[t]
        if sel.sum() < 3:
            continue
        aligned = similarity_align(pred[t, sel], ref[t, sel])
        errs.append(np.linalg.norm(aligned - ref[t, sel], axis=-1))
    return float(np.concatenate(errs).mean() * 1000.0) if errs else None


def mpjpe_2d(pred_px: np.ndarray, ref_px: np.ndarray, conf: np.ndarray, weighted: bool = False) -> float | None:
    """Mean 2D joint error (px) over keypoints with conf > 0 (weighted=True: confidence-weighted).

    pred_px, ref_px (T, J, 2) pixels; conf (T, J) in [0, 1] (0 = not detected or excluded).
    """
    pred, ref = _as3(pred_px), _as3(ref_px)
    c = np.nan_to_num(np.asarray(conf, np.float64))
    m = _mask(pred, ref, c > 0)
    if not m.any():
        return None
    d = np.linalg.norm(np.nan_to_num(pred - ref), axis=-1)
    if weighted:
        return float((d * c)[m].sum() / c[m].sum())
    return float(d[m].mean())


def total_variation(x: np.ndarray) -> float | None:
    """TV = (1/T) Σ_t Σ_k |ẍ_{t+1} − ẍ_t| of (T, J, 3) positions (m), ẍ as second differences per
    frame, so the result is in metres (see the module docstring). Joints with a NaN in any of the
    four frames of a term drop out of that term. None for fewer than 4 frames.
    """
    x = _as3(x)
    if x.shape[0] < 4:
        return None
    acc = x[2:] - 2 * x[1:-1] + x[:-2]
    jerk = np.linalg.norm(acc[1:] - acc[:-1], axis=-1)
    return float(np.nansum(jerk, axis=1).mean())


def foot_contacts(foot_low_points: np.ndarray, contact_height_m: float = CONTACT_HEIGHT_M) -> np.ndarray:
    """(T, F, P) bool: which of each foot's lowest points (T, F, P, 3; world, z up, m) touch z = 0."""
    z = _as3(foot_low_points)[..., 2]
    return np.isfinite(z) & (z <= contact_height_m)


def foot_skate_pct(foot_low_points: np.ndarray, contact_height_m: float = CONTACT_HEIGHT_M,
                   move_m: float = SKATE_MOVE_M) -> float | None:
    """% of adjacent frame pairs in which some foot skates (module docstring).

    foot_low_points (T, F, P, 3): per frame and foot, P points on the foot's underside in the world
    (z up, ground z = 0, m). None for fewer than 2 frames.
    """
    pts = _as3(foot_low_points)
    if pts.shape[0] < 2:
        return None
    c = foot_contacts(pts, contact_height_m)
    both = c[1:] & c[:-1]  # (T-1, F, P)
    step = np.linalg.norm(pts[1:, ..., :2] - pts[:-1, ..., :2], axis=-1)
    # 1 nm slack: a 2 cm step built from float sums must count as 2 cm; NaN steps never move
    still = both & ~(step >= move_m - 1e-9)
    skating = both.any(-1) & ~still.any(-1)  # (T-1, F)
    return float(100.0 * skating.any(-1).mean())


def continuity_max_mm(qpos_steps: np.ndarray, qvel_steps: np.ndarray, dt_s: float) -> float | None:
    """Largest |x_{k+1} - x_k - dt v_{k+1}| (mm) of the root over a stored rollout: qpos_steps (S, 71)
    and qvel_steps (S, 54) the states before each step (root position metres, world linear velocity
    m/s). MuJoCo's semi-implicit Euler moves the root by exactly dt v_{k+1}, so one continuous
    simulation scores rounding error; None for fewer than 2 steps."""
    gaps = continuity_gaps_m(qpos_steps, qvel_steps, dt_s)
    return None if gaps.size == 0 else float(1000.0 * gaps.max())


def continuity_gaps_m(qpos_steps: np.ndarray, qvel_steps: np.ndarray, dt_s: float) -> np.ndarray:
    """(S-1,) |x_{k+1} - x_k - dt v_{k+1}| (m) of the root at each step of a stored rollout (see
    continuity_max_mm)."""
    q = np.asarray(qpos_steps, np.float64)
    v = np.asarray(qvel_steps, np.float64)
    if q.shape[0] < 2:
        return np.zeros(0)
    return np.linalg.norm(q[1:, :3] - q[:-1, :3] - float(dt_s) * v[1:, :3], axis=-1)


def fell(root_z_m: np.ndarray, kin_root_z_m: np.ndarray, fps: float, drop_m: float = FALL_DROP_M, seconds: float = FALL_SECONDS) -> bool:
    """Whether the root (T,) stays more than drop_m below the kinematic root (T,) for >= seconds in a row."""
    low = (np.asarray(kin_root_z_m, np.float64) - np.asarray(root_z_m, np.float64)) > drop_m
    need = max(1, int(np.ceil(seconds * fps)))
    run = 0
    for b in low:
        run = run + 1 if b else 0
        if run >= need:
            return True
    return False


def contact_share(contacts: np.ndarray) -> float | None:
    """% of frames with any foot in contact; contacts (T, F, P) or (T, F) bool."""
    c = np.asarray(contacts, bool)
    if c.shape[0] == 0:
        return None
    return float(100.0 * c.reshape(c.shape[0], -1).any(-1).mean())


def penetration_mm(lowest_z: np.ndarray) -> tuple[float | None, float | None]:
    """(mean, max) over frames of max(0, −z) in mm, lowest_z (T,) the lowest body surface point (m)."""
    z = _as3(lowest_z)
    z = z[np.isfinite(z)]
    if z.size == 0:
        return None, None
    pen = np.maximum(0.0, -z) * 1000.0
    return float(pen.mean()), float(pen.max())


# ---------------------------------------------------------------- tracks and results
def surface_low_points(shape: body_mod.BodyShape, qpos_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Capsule end-sphere bottoms (endpoint z − radius) of every capsule.

    Returns (T, G, 2, 3) points in the world (m) and (G,) body index of each capsule. The lowest
    point of a capsule always is one of its two end-sphere bottoms.
    """
    q = _as3(qpos_frames)
    body_pos, body_quat, _ = body_mod.forward_kinematics(shape, *skeleton.split_qpos(q))
    ends = np.array(body_mod.capsule_endpoints_world(shape, body_pos, body_quat))
    ends[..., 2] -= np.asarray(shape.capsule_radius_m)[:, None]
    return ends, np.asarray(shape.capsule_body)


def foot_points(shape: body_mod.BodyShape, qpos_frames: np.ndarray) -> np.ndarray:
    """(T, 2, P, 3) end-sphere bottoms of the left and right foot capsules (world, m)."""
    pts, cb = surface_low_points(shape, qpos_frames)
    feet = []
    for b in FOOT_BODIES:
        sel = cb == skeleton.BODIES.index(b)
        feet.append(pts[:, sel].reshape(pts.shape[0], -1, 3))
    return np.stack(feet, 1)


def _none_if_nan(v):
    return None if v is None or not np.isfinite(v) else float(v)


def track_metrics(body: body_mod.BodyShape, qpos_frames: np.ndarray, landmarks_world: np.ndarray, scene: Scene,
                  estimates: KinematicEstimates | None = None, reference: KinematicEstimates | None = None,
                  bad_frames: np.ndarray | None = None) -> dict:
    """Metrics of one track (kinematic or physical) of T frames.

    body: BodyShape; qpos_frames (T, 71) world; landmarks_world (T, 22, 3) m; scene: Scene (its
    camera_from_world maps the track into the camera); estimates: KinematicEstimates giving the 2D
    keypoints for MPJPE-2d (with their intrinsics); reference: KinematicEstimates whose 3D joints
    (camera frame) are the ground truth; bad_frames (T,) bool excluded from 2D/3D errors.
    Keys: tv, foot_skate_pct, contact_pct (5 mm band), foot_skate_2cm_band_pct, contact_2cm_band_pct, penetration_mm, penetration_max_mm, mpjpe_2d (None
    without estimates) and, with a reference, mpjpe_g, mpjpe, mpjpe_pa.
    """
    q = _as3(qpos_frames)
    lm_w = _as3(landmarks_world)
    T = q.shape[0]
    bad = np.zeros(T, bool) if bad_frames is None else np.asarray(bad_frames, bool)
    pts, _ = surface_low_points(body, q)
    feet = foot_points(body, q)
    pen_mean, pen_max = penetration_mm(pts[..., 2].reshape(T, -1).min(1))
    out = {
        "tv": total_variation(lm_w),
        "foot_skate_pct": foot_skate_pct(feet),
        "contact_pct": contact_share(foot_contacts(feet)),
        "foot_skate_2cm_band_pct": foot_skate_pct(feet, CONTACT_HEIGHT_2CM_M),
        "contact_2cm_band_pct": contact_share(foot_contacts(feet, CONTACT_HEIGHT_2CM_M)),
        "penetration_mm": pen_mean,
        "penetration_max_mm": pen_max,
        "mpjpe_2d": None,
    }
    lm_cam = camera.transform_points(np.asarray(scene.camera_from_world), lm_w)
    if estimates is not None:
        _check_frames(estimates, T, "estimates")
        _, lm2, c2 = estimates.landmarks()
        c2 = np.where(bad[:, None], 0.0, c2)
        out["mpjpe_2d"] = mpjpe_2d(camera.project(lm_cam, np.asarray(estimates.intrinsics)), lm2, c2)
    if reference is not None:
        _check_frames(reference, T, "reference")
        ref3, _, cref = reference.landmarks()
        m = (cref > 0) & np.isfinite(ref3).all(-1) & ~bad[:, None]
        out["mpjpe_g"] = mpjpe_g(lm_cam, ref3, m)
        out["mpjpe"] = mpjpe(lm_cam, ref3, m)
        out["mpjpe_pa"] = mpjpe_pa(lm_cam, ref3, m)
    return {k: _none_if_nan(v) for k, v in out.items()}


def _check_frames(est, T: int, what: str) -> None:
    from .errors import InputError

    if est.n_frames != T:
        raise InputError(f"<{what}>", f"has {est.n_frames} frames but the result has {T}.",
                         f"pass the {what} of the clip that was reconstructed (same frames).", "keypoints_2d")


def report(result: ReconstructionResult, estimates: KinematicEstimates | None = None,
           reference: KinematicEstimates | None = None) -> dict:
    """{"kinematics": {...}, "physics": {...}} metrics of a ReconstructionResult (see track_metrics).

    kinematics = the retargeted kinematic input (kin_qpos_frames / kin_landmarks_world), physics =
    the simulated track; result.bad_frames are left out of the 2D and 3D errors, and the estimates'
    keypoints of the frames whose sides the pipeline exchanged back (settings["swapped_frames"],
    side_swaps) are exchanged the same way before the 2D errors. The physics row
    also has continuity_max_mm (over the stored steps) and fell (over the simulated frames).
    """
    from .side_swaps import as_read

    estimates = as_read(estimates, (result.settings or {}).get("swapped_frames"))
    common = dict(scene=result.scene, estimates=estimates, reference=reference, bad_frames=result.bad_frames)
    phys = track_metrics(result.body, result.qpos_frames, result.landmarks_world, **common)
    done = int((result.settings or {}).get("frames_done") or result.n_frames)
    phys["continuity_max_mm"] = _none_if_nan(continuity_max_mm(result.qpos_steps, result.qvel_steps, result.sim_dt_s))
    phys["fell"] = fell(result.qpos_frames[:done, 2], result.kin_qpos_frames[:done, 2], result.fps)
    return {
        "kinematics": track_metrics(result.body, result.kin_qpos_frames, result.kin_landmarks_world, **common),
        "physics": phys,
    }


def estimates_metrics(est: KinematicEstimates, reference: KinematicEstimates | None = None,
                      bad_frames: np.ndarray | None = None) -> dict:
    """Errors of raw estimates (their own 3D landmarks, camera frame) before any fitting: tv and,
    with a reference, mpjpe_g, mpjpe, mpjpe_pa and mpjpe_2d (the estimates' 2D vs the reference's).
    Landmarks the estimates do not map drop out."""
    lm3, lm2, c = est.landmarks()
    T = est.n_frames
    bad = np.zeros(T, bool) if bad_frames is None else np.asarray(bad_frames, bool)
    out = {"tv": total_variation(np.where((c > 0)[..., None], lm3, np.nan))}
    if reference is not None:
        _check_frames(reference, T, "reference")
        ref3, ref2, cref = reference.landmarks()
        m = (cref > 0) & (c > 0) & ~bad[:, None]
        out.update(mpjpe_g=mpjpe_g(lm3, ref3, m), mpjpe=mpjpe(lm3, ref3, m), mpjpe_pa=mpjpe_pa(lm3, ref3, m),
                   mpjpe_2d=mpjpe_2d(lm2, ref2, np.where(m, 1.0, 0.0)))
    return {k: _none_if_nan(v) for k, v in out.items()}


#: column order and headers of the printed tables
TABLE_COLUMNS = (
    ("mpjpe_g", "MPJPE-G mm"), ("mpjpe", "MPJPE mm"), ("mpjpe_pa", "PA mm"), ("mpjpe_2d", "2d px"),
    ("tv", "TV m"), ("foot_skate_pct", "skate %"), ("contact_pct", "contact %"),
    ("penetration_mm", "pen mm"), ("penetration_max_mm", "pen max mm"),
    ("continuity_max_mm", "cont mm"), ("fell", "fell"),
)


def format_table(rep: dict, rows: tuple[str, ...] = ("kinematics", "physics")) -> str:
    """Paper-style text table of a report (missing values as '–'); an "input" row comes first when
    the report has one."""
    rows = (("input",) if "input" in rep else ()) + tuple(rows)
    cols = [(k, h) for k, h in TABLE_COLUMNS if any(k in (rep.get(r) or {}) for r in rows)]
    width = [max(len(h), 7) for _, h in cols]
    lines = ["".ljust(11) + "  ".join(h.rjust(w) for (_, h), w in zip(cols, width))]
    for r in rows:
        vals = rep.get(r) or {}
        cells = []
        for (k, _), w in zip(cols, width):
            v = vals.get(k)
            if v is None:
                cell = "–"
            elif isinstance(v, bool):
                cell = "yes" if v else "no"
            else:
                cell = f"{v:.3f}" if k == "tv" else f"{v:.1f}"
            cells.append(cell.rjust(w))
        lines.append(r.ljust(11) + "  ".join(cells))
    return "\n".join(lines)
