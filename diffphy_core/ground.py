"""Ground plane from the body's motion (paper eq. 1) and the camera -> world transform it implies.

The plane is n . x + d = 0 in the camera frame (OpenCV axes, metres) with the unit normal n
pointing up, away from the ground; the signed distance of a point x is n . x + d (> 0 above).
The body's surface is its capsules: a capsule's sphere-swept point at axis point c with radius r
lies n . c + d - r above the plane at its lowest, so each capsule is sampled along its axis and
every sample counts with its radius.

The tilt of the ground comes from `static_contact_normal`: the plane under the feet's sample points
that stand still (a contact point does not slide), fitted across frames while the plane's height in
the camera frame may wander (a monocular estimate floats and sinks by centimetres) and balanced
against the direction from the support to the centre of mass. Eq. 1 then places the plane's height.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solveh_banded
from scipy.optimize import minimize
from scipy.signal import savgol_filter

from . import body, camera, quat, skeleton
from .errors import InputError

_NQ = 7 + 4 * skeleton.N_JOINTS


def _check_qpos(qpos, name="qpos"):
    q = np.asarray(qpos, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != _NQ or q.shape[0] == 0:
        raise InputError(None, f"{name} must have shape (T, {_NQ}) with T >= 1, found {q.shape}.",
                         "pass poses from retarget.solve_ik.", name)
    if not np.isfinite(q).all():
        raise InputError(None, f"{name} contains NaN or inf.", "retarget again; solve_ik returns finite poses.", name)
    return q


def surface_points(shape: body.BodyShape, qpos: np.ndarray, samples_per_capsule: int = 16,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Points on the capsules' axes and their radii: the body surface as sphere-swept points.

    qpos (T, 71) in any frame. Returns centres (T, G * samples, 3) m and radii (G * samples,) m;
    the surface point of sample i nearest a plane with unit normal n is centres[:, i] - radii[i] n.
    Samples are evenly spaced from one end of each capsule to the other (ends included), so a
    long capsule (a sole) counts more than a short one, as a mesh's vertices would.
    """
    q = _check_qpos(qpos)
    T = q.shape[0]
    body_pos, body_quat, _ = body.forward_kinematics(shape, *skeleton.split_qpos(q))
    ends = body.capsule_endpoints_world(shape, body_pos, body_quat)  # (T, G, 2, 3)
    s = np.linspace(0.0, 1.0, samples_per_capsule)[None, None, :, None]
    pts = ends[:, :, :1] * (1.0 - s) + ends[:, :, 1:] * s  # (T, G, S, 3)
    radii = np.repeat(shape.capsule_radius_m, samples_per_capsule)
    return pts.reshape(T, -1, 3), radii


def plane_cost(normal: np.ndarray, offset_m: float, centres: np.ndarray, radii: np.ndarray, k: int = 20,
               clip_m: float = 0.20) -> tuple[float, np.ndarray, float]:
    """Paper eq. 1 for one plane: sum over frames of the k smallest signed distances, each
    clipped at clip_m from above, squared. normal (3,) unit; centres (T, P, 3); radii (P,).
    Returns (cost m^2, gradient w.r.t. normal (3,), gradient w.r.t. offset); the radii do not
    depend on the plane, so d dist / d normal is the centre alone."""
    dist = centres @ normal + offset_m - radii  # (T, P)
    k = min(k, dist.shape[1])
    idx = np.argpartition(dist, k - 1, axis=1)[:, :k]
    sel = np.take_along_axis(dist, idx, 1)
    live = sel < clip_m
    val = np.where(live, sel, clip_m)
    cost = float(np.sum(val ** 2))
    coef = np.where(live, 2.0 * sel, 0.0)  # d cost / d dist
    pts = np.take_along_axis(centres, idx[..., None], 1)  # (T, k, 3)
    g_n = np.einsum("tk,tkc->c", coef, pts)
    return cost, g_n, float(np.sum(coef))


def sample_masses_kg(shape: body.BodyShape, samples_per_capsule: int = 16) -> np.ndarray:
    """(G * samples,) kg: each capsule's share of its body's mass (by volume, as body.body_spec
    gives it to MuJoCo), spread evenly over the samples of `surface_points`."""
    vol = np.array([body._capsule_volume(ft, r) for ft, r in zip(shape.capsule_fromto_m, shape.capsule_radius_m)])
    per_body = np.bincount(shape.capsule_body, weights=vol, minlength=len(shape.body_mass_kg))
    m = np.asarray(shape.body_mass_kg)[shape.capsule_body] * vol / per_body[shape.capsule_body]
    return np.repeat(m / samples_per_capsule, samples_per_capsule)


def centre_of_mass(centres: np.ndarray, masses_kg: np.ndarray) -> np.ndarray:
    """(T, 3) the body's centre of mass from the sample centres (T, P, 3) and their masses (P,)."""
    return np.einsum("tpc,p->tc", centres, masses_kg) / np.sum(masses_kg)


def contact_weights(centres: np.ndarray, radii: np.ndarray, normal: np.ndarray, band_m: float,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Soft contact of every surface point with the plane of normal `normal` through the body's low
    points: (weights (T, P) in [0, 1], surface points (T, P, 3)).

    The plane's offset puts it at the 20th percentile of the frames' lowest points (frames in the
    air do not count); a point below it weighs 1, a point z above it exp(-(z / band_m)^2), and
    nothing beyond 3 band_m: a swing foot or an airborne frame has no say, a sole on the ground
    counts with all its samples, heel and toe, left and right foot alike."""
    h = centres @ normal - radii
    z = h - np.percentile(h.min(1), 20)
    w = np.where(z < 0, 1.0, np.exp(-(z / band_m) ** 2)) * (z < 3 * band_m)
    return w, centres - radii[:, None] * normal


def _envelope_plane(centres, radii, n_start, n_prior, spread_prior_m: float, per_frame: bool,
                    band_start_m: float = 0.10, band_m: float = 0.01, iterations: int = 30):
    """Plane under the body's contact points, its tilt anchored at n_prior where they don't tell.

    Reweighted least squares: the contact weights of the current plane (a band that starts at
    band_start_m, wide enough for a start tens of degrees off, and narrows to band_m) weight a
    regression of the contact points' heights along n_prior on their two horizontal coordinates.
    A ridge term, as if the points were also spread by spread_prior_m, keeps the slopes that the
    points do not determine at the prior's: a foot planted in one place is a strip of sole, a
    straight walk a line of footprints. per_frame scales each frame's weights to sum to at most 1,
    so a flat sole (its 48 samples) outweighs neither a heel strike nor the prior.
    Returns (unit normal (3,), contact weights (T, P) of the final plane at band_m)."""
    n_prior = n_prior / np.linalg.norm(n_prior)
    e1, e2 = _tangent_basis(n_prior)
    n = n_start / np.linalg.norm(n_start)
    for i in range(iterations):
        w, surf = contact_weights(centres, radii, n, max(band_m, band_start_m * 0.7 ** i))
        if per_frame:
            w = w / np.maximum(w.sum(1, keepdims=True), 1.0)
        keep = w > 1e-8
        pts, ww = surf[keep], w[keep]
        rel = pts - (ww[:, None] * pts).sum(0) / ww.sum()
        X = np.stack([rel @ e1, rel @ e2], -1)
        A = (X * ww[:, None]).T @ X + ww.sum() * spread_prior_m ** 2 * np.eye(2)
        a, b = np.linalg.solve(A, (X * ww[:, None]).T @ (rel @ n_prior))
        n_new = n_prior - a * e1 - b * e2
        n_new /= np.linalg.norm(n_new)
        settled = max(band_m, band_start_m * 0.7 ** i) <= band_m and _angle_deg(n_new, n) < 1e-4
        n = n_new
        if settled:
            break
    return n, contact_weights(centres, radii, n, band_m)[0]


def support_up(com_m: np.ndarray, surface_points_m: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """(3,) mean unit direction, over the frames with ground contact, from the frame's contact
    centroid (surface points (T, P, 3) weighted by contact (T, P)) to its centre of mass (T, 3).

    A body that keeps its balance keeps its centre of mass above its support: exactly when still,
    on one foot or two; a walk's centre of mass sways over the stance foot, forwards and back, left
    and right, and those leans cancel over the steps. Unlike the trunk (`body_up`) this holds for a
    person bending forwards or sideways. Frames count by their contact (at most 1)."""
    ws = weights.sum(1)
    live = ws > 1e-3
    if not live.any():
        return None
    c = np.einsum("tp,tpc->tc", weights[live], surface_points_m[live]) / ws[live, None]
    v = com_m[live] - c
    v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    up = np.einsum("t,tc->c", np.minimum(ws[live], 1.0), v)
    return up / max(np.linalg.norm(up), 1e-12)


def contact_scatter_m(centres: np.ndarray, radii: np.ndarray, normal: np.ndarray) -> float:
    """How far the frames' lowest points scatter about the plane of normal `normal` (m): the gap
    between their median and 5th percentile heights over 1.645 (a normal distribution's sigma).
    Frames in the air only raise the median; millimetres for mocap and clean tracks, centimetres
    for a monocular estimate whose depth error moves every frame along the camera's rays."""
    low = (centres @ normal - radii).min(1)
    return float((np.percentile(low, 50) - np.percentile(low, 5)) / 1.645)


def robust_plane_normal(centres: np.ndarray, radii: np.ndarray, masses_kg: np.ndarray, n_prior: np.ndarray,
                        contact_spread_m: float = 0.03,
                        support_sigma_rad: float = 0.08, rounds: int = 20) -> np.ndarray:
    """(3,) unit normal of the ground under the contact points, balanced against `support_up`.

    First the plane under the contact points with a weak pull towards n_prior (the body's mean up
    or the camera's). Then, in rounds, the support direction of that plane's contacts becomes the
    prior, worth contact points spread by support_spread_m in every frame: monocular depth errors
    move whole frames along the camera's rays, so footprints of different frames disagree in height
    by centimetres (a still stance foot drifting 14 cm on the Pose2Sim clip's MediaPipe track),
    while the centre of mass over the support is a within-frame relation those errors leave alone.
    Much stronger weights make the loop unstable (a tilt moves the contact centroid towards the
    low end of the sole, which tilts the support direction further)."""
    com = centre_of_mass(centres, masses_kg)
    n, w = _envelope_plane(centres, radii, n_prior, n_prior, contact_spread_m, per_frame=False)
    # the prior is worth what a tilt of support_sigma_rad costs contact points scattered this much
    # about the first plane; measured once: a scatter re-measured about each round's plane grows
    # with that plane's error and feeds it
    spread = max(contact_scatter_m(centres, radii, n), 1e-3) / np.tan(support_sigma_rad)
    for _ in range(rounds):
        up = support_up(com, centres - radii[:, None] * n, w)
        if up is None:
            break
        n_new, w = _envelope_plane(centres, radii, n, up, spread, per_frame=True, band_start_m=0.03)
        moved = _angle_deg(n_new, n)
        n = n_new
        if moved < 1e-3:
            break
    return n


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def body_up(shape: body.BodyShape, qpos: np.ndarray) -> np.ndarray:
    """(3,) mean direction from the pelvis to the neck over the clip, in the poses' frame.

    People stand, walk and run upright on average; the forward lean of a walk lies along the
    direction of travel, which the contact points determine anyway, while the sideways sway that
    the points of a straight walk cannot see averages out."""
    q = _check_qpos(qpos)
    body_pos, _, _ = body.forward_kinematics(shape, *skeleton.split_qpos(q))
    trunk = body_pos[:, skeleton.BODIES.index("neck")] - body_pos[:, 0]
    trunk /= np.maximum(np.linalg.norm(trunk, axis=-1, keepdims=True), 1e-12)
    up = trunk.mean(0)
    return up / max(np.linalg.norm(up), 1e-12)


def _tangent_basis(n):
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def fit_plane(centres: np.ndarray, radii: np.ndarray, n_init: np.ndarray, k: int = 20, clip_m: float = 0.20,
              tilt_prior: float = 1.0) -> tuple[np.ndarray, float]:
    """Minimise eq. 1 over planes. Returns the unit normal (3,) and offset d (m) in the frame of
    the centres. The normal is normalize(n_init + a e1 + b e2) (two tilts) with n_init from
    `robust_plane_normal`; tilt_prior * T * (a^2 + b^2) (m^2 per rad^2 and frame) is added to
    the cost so tilts that the k lowest points leave free (they often lie along one sole) stay
    where the robust fit put them instead of following the capsule feet's mismatch with the real
    feet; the offset starts at the 20th percentile of the frames' lowest points."""
    n_init = np.asarray(n_init, np.float64) / np.linalg.norm(n_init)
    d_init = -np.percentile((centres @ n_init - radii).min(1), 20)
    e1, e2 = _tangent_basis(n_init)
    w_tilt = tilt_prior * centres.shape[0]

    def unpack(x):
        v = n_init + x[0] * e1 + x[1] * e2
        nv = np.linalg.norm(v)
        return v / nv, v, nv

    def f(x):
        n, v, nv = unpack(x)
        cost, g_n, g_d = plane_cost(n, x[2], centres, radii, k, clip_m)
        g_v = (np.eye(3) - np.outer(n, n)) / nv @ g_n
        cost += w_tilt * (x[0] ** 2 + x[1] ** 2)
        return cost, np.array([g_v @ e1 + 2 * w_tilt * x[0], g_v @ e2 + 2 * w_tilt * x[1], g_d])

    res = minimize(f, np.array([0.0, 0.0, d_init]), jac=True, method="L-BFGS-B",
                   options=dict(maxiter=200, gtol=1e-12, ftol=1e-15))
    n, _, _ = unpack(res.x)
    return n, float(res.x[2])


def fit_offset(normal: np.ndarray, centres: np.ndarray, radii: np.ndarray, k: int = 20, clip_m: float = 0.20) -> float:
    """Eq. 1 over the offset alone (m): the height of the plane of unit normal `normal` under the
    k lowest points of every frame, frames in the air clipped (see `plane_cost`)."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    d0 = -np.percentile((centres @ n - radii).min(1), 20)

    def f(x):
        cost, _, g_d = plane_cost(n, x[0], centres, radii, k, clip_m)
        return cost, np.array([g_d])

    res = minimize(f, np.array([d0]), jac=True, method="L-BFGS-B", options=dict(maxiter=200, gtol=1e-12, ftol=1e-15))
    return float(res.x[0])


# ---------------------------------------------------------------- the plane under still feet
#: a contact point moving slower than this across the line of sight counts as still (m/s, the scale
#: of exp(-(v / scale)^2)): a foot in swing moves at 1-5 m/s, contact points of a stance foot at
#: under 0.1 m/s on mocap and 0.1-0.2 m/s on monocular estimates (their jitter); at 0.15 the short
#: stances of a run at 30 fps got too few frames
STILL_SPEED_M_S = 0.25
#: the plane's height in the camera frame may wander about its mean by this much (m, one sigma)
#: over this time scale (s): a monocular estimate floats and sinks as a whole (the noisy protocol's
#: float is 3 cm over 0.6 s; synth.error_model.ErrorParams) and its depth errors move still feet along the line
#: of sight, so footprints of different moments disagree in height by centimetres, while two feet
#: of the same frame do not. 2 to 8 cm and 0.25 to 2 s moved no measured angle by more than 1 degree.
HEIGHT_WANDER_M = 0.03
HEIGHT_WANDER_S = 0.5
#: seconds of contact that count as one independent observation of the plane: a foot's pose error
#: persists over a stance (and the estimates are smoothed), so 30 frames of one still foot are not
#: 30 measurements; with 0.15 s the contact points outvoted the support prior where they only
#: repeated one footprint's error
CONTACT_CORRELATION_S = 1.0
#: one-sigma angle (deg) of the prior that the centre of mass stands above the support, averaged
#: over the contact frames (`support_up`): off by 1-5 degrees on every clip measured (kicks and
#: hops, a run's lean, a one-legged balance), so it decides only what the contacts leave open
SUPPORT_SIGMA_DEG = 5.0
#: how much a frame's depth error may differ from its neighbour's where no still foot shows it, in
#: units of one foot-frame's misfit (m^-2 x m^2): weak, so wherever a foot stands still it alone
#: decides (MediaPipe's translation moves by centimetres between frames) and between footprints the
#: error is interpolated. Without the correction a noisy Bandai walk across the view came out 4
#: degrees off (its depth error read as a slope towards the camera); 0.1 and 1 corrected it less.
DEPTH_DRIFT_SMOOTH = 0.01
#: the contact points' height scatter is taken as at least this (m): below it the capsule feet no
#: longer match anyone's feet
CONTACT_SIGMA_FLOOR_M = 0.001
#: where eq. 1 puts the lowest points of all frames on one plane within this (m, `contact_scatter_m`)
#: the capsule body is the body that made the motion (synthetic input) and its lowest points are
#: exact contacts, so eq. 1 also refines the tilt; on mocap they scatter by 2.5-10 mm (capsule feet
#: are not the mocap's feet) and on monocular estimates by centimetres, and eq. 1's tilt was worse
#: there than the still contacts' (by up to 3.4 degrees on the Pose2Sim clip)
EXACT_CONTACT_M = 0.0015


def foot_samples(shape: body.BodyShape, samples_per_capsule: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Which of `surface_points`' samples lie on the feet: (indices (P,), foot (P,): 0 left, 1 right)."""
    idx, foot = [], []
    for k, s in enumerate("lr"):
        g = np.flatnonzero(shape.capsule_body == skeleton.BODIES.index(f"{s}_ankle"))
        i = (g[:, None] * samples_per_capsule + np.arange(samples_per_capsule)).ravel()
        idx.append(i)
        foot.append(np.full(len(i), k))
    return np.concatenate(idx), np.concatenate(foot)


def speed_across_view_m_s(points_cam: np.ndarray, fps: float) -> np.ndarray:
    """(T, P) speed (m/s) of points (T, P, 3) in the camera frame, without its component along the
    line of sight: a monocular estimate's depth error moves a still foot along that line, while a
    real motion shows in the image. The larger of a quadratic Savitzky-Golay derivative over 0.2 s
    (smooths the jitter) and the frame differences to either neighbour (a one-frame jump, such as a
    left/right swap, has no centred derivative)."""
    p = np.asarray(points_cam, np.float64)
    T = p.shape[0]
    if T < 2:
        return np.zeros(p.shape[:2])
    win = min(max(5, int(round(0.2 * fps)) | 1), T if T % 2 else T - 1)
    v = savgol_filter(p, win, 2, deriv=1, axis=0, mode="interp") * fps if win >= 3 else np.gradient(p, axis=0) * fps
    diff = np.zeros_like(p)
    step = np.diff(p, axis=0) * fps
    ray = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-9)

    def across(u):
        return np.linalg.norm(u - np.sum(u * ray, -1, keepdims=True) * ray, axis=-1)

    diff[1:] = step
    back = across(diff)
    diff[:] = 0.0
    diff[:-1] = step
    return np.maximum(across(v), np.maximum(back, across(diff)))


def _solve_tridiagonal(band, rhs):
    """solveh_banded for a symmetric tridiagonal matrix (upper form, band (2, T)); T = 1 too."""
    if band.shape[1] == 1:
        return rhs / (band[1][:, None] if np.ndim(rhs) == 2 else band[1])
    return solveh_banded(band, rhs)


def depth_drift_m(points_cam: np.ndarray, weights: np.ndarray, rays: np.ndarray, smooth: float = DEPTH_DRIFT_SMOOTH,
                  normal: np.ndarray | None = None) -> np.ndarray:
    """(T,) the depth error of each frame (m) along its line of sight `rays` (T, 3, unit): a
    monocular estimate places the whole body too near or too far, frame by frame, so a still foot
    slides along the line of sight. points_cam (T, P, 3), weights (T, P): how still and in contact
    each point is, in units of one foot-frame (at most 1 per foot and frame). Every run of frames
    in which a point keeps weight > 1e-3 is one footprint at one fixed world position; the errors d
    minimise sum w |p - d_t ray_t - footprint|^2 + smooth sum (d_t+1 - d_t)^2 + 1e-4 sum d_t^2
    (the last fixes what no footprint sees: one error common to all frames looks like a slightly
    larger or smaller scene). With the footprints eliminated this is a linear system in d whose
    matrix is tridiagonal plus one rank-3 term per footprint; conjugate gradients solve it with the
    tridiagonal part as preconditioner (alternating between footprints and errors converged far
    too slowly: centimetres off after 2000 rounds). With `normal` (3,) only the slide parallel
    to that plane counts: the estimate also floats up and down as a whole, and a vertical wander
    read as depth error would slide the footprints horizontally, towards or away from the camera,
    in step with their height: a slope (9 degrees on a hop in place with 3 cm of float)."""
    from scipy.sparse.linalg import LinearOperator, cg

    T, P = weights.shape
    on = weights > 1e-3
    starts = on & ~np.vstack([np.zeros((1, P), bool), on[:-1]])
    run = np.zeros((T, P), np.int64)  # footprint id per (frame, point), 0 = none
    run[on] = np.cumsum(starts.T.ravel()).reshape(P, T).T[on]
    n_runs = int(run.max())
    if n_runs == 0:
        return np.zeros(T)
    w = np.where(on, weights, 0.0)
    if normal is not None:
        nn = np.asarray(normal, np.float64) / np.linalg.norm(normal)
        points_cam = points_cam - (points_cam @ nn)[..., None] * nn
        rays = rays - (rays @ nn)[:, None] * nn
    ids = run.ravel()
    W_run = np.maximum(np.bincount(ids, weights=w.ravel(), minlength=n_runs + 1), 1e-12)
    wr = w[..., None] * rays[:, None, :]  # (T, P, 3)

    def footprint_sum(x):  # (T, P, 3) -> per footprint (n_runs + 1, 3)
        return np.stack([np.bincount(ids, weights=x[..., k].ravel(), minlength=n_runs + 1) for k in range(3)], -1)

    band = np.zeros((2, T))
    band[0, 1:] = -smooth
    band[1] = w.sum(1) + 1e-4
    band[1, :-1] += smooth
    band[1, 1:] += smooth

    def matvec(v):
        v = np.ravel(v)
        out = band[1] * v
        out[:-1] += band[0, 1:] * v[1:]
        out[1:] += band[0, 1:] * v[:-1]
        m = footprint_sum(wr * v[:, None, None]) / W_run[:, None]  # each footprint's mean shift
        out -= np.einsum("tpc,tpc->t", wr, m[run])
        return out

    foot = footprint_sum(w[..., None] * points_cam) / W_run[:, None]
    b = np.einsum("tpc,tpc->t", wr, points_cam - foot[run])
    A = LinearOperator((T, T), matvec=matvec, dtype=np.float64)
    M = LinearOperator((T, T), matvec=lambda r: _solve_tridiagonal(band, np.ravel(r)), dtype=np.float64)
    d, _ = cg(A, b, M=M, rtol=1e-10, atol=0.0, maxiter=10 * T)
    return d


def _plane_with_wandering_height(G, z, w, frame, T, q_diag, q_off, R, Rt):
    """min over g (3: two tilts and a height) and f (T,: the height's wander per frame) of
    sum_i w_i (z_i - G_i . g - f_frame(i))^2 + f^T Q f + g^T R g - 2 Rt . g, with Q tridiagonal
    (q_diag (T,), q_off (T - 1,)). f is eliminated through Q's band. Returns (g, f)."""
    D = np.bincount(frame, weights=w, minlength=T)
    BG = np.stack([np.bincount(frame, weights=w * G[:, j], minlength=T) for j in range(G.shape[1])], -1)
    bz = np.bincount(frame, weights=w * z, minlength=T)
    band = np.zeros((2, T))
    band[0, 1:] = q_off
    band[1] = D + q_diag
    sol = _solve_tridiagonal(band, np.concatenate([BG, bz[:, None]], 1))
    MB, Mb = sol[:, :-1], sol[:, -1]
    S = (G * w[:, None]).T @ G - BG.T @ MB
    g = np.linalg.solve(S + R, (G * w[:, None]).T @ z - BG.T @ Mb + Rt)
    return g, Mb - MB @ g


def static_contact_normal(centres: np.ndarray, radii: np.ndarray, masses_kg: np.ndarray, feet_idx: np.ndarray,
                          foot: np.ndarray, fps: float, n_start: np.ndarray, rays: np.ndarray | None = None,
                          still_speed_m_s: float = STILL_SPEED_M_S, wander_m: float = HEIGHT_WANDER_M,
                          wander_s: float = HEIGHT_WANDER_S, correlation_s: float = CONTACT_CORRELATION_S,
                          support_sigma_deg: float = SUPPORT_SIGMA_DEG, sigma_floor_m: float = CONTACT_SIGMA_FLOOR_M,
                          band_start_m: float = 0.05, iterations: int = 40,
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(unit normal (3,), the plane's height along it per frame (T,) m, contact weights (T, P)) of
    the ground under the feet's still contact points, or None when no foot stands still near a
    common plane. centres (T, G*S, 3), radii (G*S,) from `surface_points`; feet_idx, foot from
    `foot_samples`; n_start: where the search starts.

    A foot sample point counts as much as it stands still (exp(-(v / still_speed)^2) of its speed
    across the view) and lies near the plane (Tukey's biweight of its height above the plane, in
    units of the contact points' scatter, a band that starts at band_start_m and narrows), each
    foot at most 1 per frame. Heights are symmetric about the plane (not the lowest points of each
    foot, which jitter biases downwards: by 1 degree towards the toes on the demo's noisy input).
    Weighted least squares then fits two tilts and a height, plus a height that wanders with the
    frame (Gaussian, wander_m about the mean, smooth over wander_s), so that within-frame contact
    (two feet, a flat sole) and across-frame contact far apart count and a drift of the estimate
    does not read as a slope; the support -> centre-of-mass direction enters as a Gaussian prior
    on the tilts (support_sigma_deg). The contact points' scatter that scales them comes from the
    fit without the prior, so a biased prior cannot loosen its own measure of the data.
    rays (T, 3) unit, optional: each frame's line of sight to the body. Then, once the plane has
    converged, the depth error along it that slides the still feet (`depth_drift_m`, parallel to
    that plane) is taken out of the points and the fit repeated from there: on a walk across the
    view the error otherwise reads as a slope towards the camera (4 degrees on one noisy Bandai
    walk). Estimated from the first rounds' plane instead, which may be degrees off, it aliased
    the float into the slide (4 degrees on a synthetic hop that is exact without it).
    """
    C0, Rr = centres[:, feet_idx], radii[feet_idx]
    com0 = centre_of_mass(centres, masses_kg)
    T, P = C0.shape[:2]
    still = np.exp(-(speed_across_view_m_s(C0, fps) / still_speed_m_s) ** 2)
    frame = np.repeat(np.arange(T), P)
    per_obs = max(1.0, min(fps * correlation_s, T))  # a clip shorter than that is still one observation
    lag = max(1.0, wander_s * fps)
    q_off = np.full(T - 1, -(lag / wander_m) ** 2)
    q_diag = np.full(T, 1.0 / wander_m ** 2)
    q_diag[:-1] -= q_off
    q_diag[1:] -= q_off
    q_diag, q_off = q_diag / per_obs, q_off / per_obs
    prior = np.diag([1.0, 1.0, 0.0]) / np.radians(support_sigma_deg) ** 2

    def fit(C, com, n):
        off, cut, sig_data, W, W_raw = None, 0.10, None, None, None
        for it in range(iterations):
            surf = C - Rr[:, None] * n
            h = surf @ n
            res = h - (np.percentile(h.min(1), 20) if off is None else off[:, None])
            near = (still > 0.05) & (np.abs(res) < cut)
            if near.sum() < 3:
                return None
            sig = sig_data if sig_data is not None else max(sigma_floor_m, 1.4826 * float(np.median(np.abs(res[near]))))
            cut = 4.685 * max(sig, band_start_m * 0.75 ** it)
            W_raw = still * np.where(np.abs(res) < cut, (1.0 - (res / cut) ** 2) ** 2, 0.0)
            W = W_raw.copy()
            for k in (0, 1):
                W[:, foot == k] /= np.maximum(W[:, foot == k].sum(1, keepdims=True), 1.0)
            if W.sum() < 1e-6:
                return None
            e1, e2 = _tangent_basis(n)
            pts = surf.reshape(-1, 3)
            w = W.ravel() / (sig ** 2 * per_obs)
            G = np.stack([pts @ e1, pts @ e2, np.ones(len(pts))], -1)
            z = pts @ n
            up = support_up(com, surf, W)
            target = np.zeros(3) if up is None else np.array([-(up @ e1), -(up @ e2), 0.0]) / max(up @ n, 1e-6)
            R = prior if up is not None else np.zeros((3, 3))
            tiny = np.diag([1e-9, 1e-9, 0.0]) * w.sum()  # keeps directions no contact point spans solvable
            g0, f0 = _plane_with_wandering_height(G, z, w, frame, T, q_diag, q_off, tiny, np.zeros(3))
            g, f = _plane_with_wandering_height(G, z, w, frame, T, q_diag, q_off, R + tiny, R @ target)
            v0 = n - g0[0] * e1 - g0[1] * e2
            r0 = surf @ (v0 / np.linalg.norm(v0)) - ((g0[2] + f0) / np.linalg.norm(v0))[:, None]
            inlier = (W > 1e-3) & (np.abs(r0) < cut)
            if inlier.sum() > 3:
                sig_data = max(sigma_floor_m, 1.4826 * float(np.median(np.abs(r0[inlier]))))
            v = n - g[0] * e1 - g[1] * e2
            nv = np.linalg.norm(v)
            moved = _angle_deg(v, n)
            n, off = v / nv, (g[2] + f) / nv
            if moved < 1e-3 and it >= 5:
                break
        return n, off, W, W_raw

    out = fit(C0, com0, np.asarray(n_start, np.float64) / np.linalg.norm(n_start))
    if out is None or rays is None:
        return None if out is None else out[:3]
    n, _, _, W_raw = out
    d = depth_drift_m(C0, W_raw / max(1, P // 2), rays, normal=n)  # a whole still sole weighs 1
    again = fit(C0 - d[:, None, None] * rays[:, None, :], com0 - d[:, None] * rays, n)
    return out[:3] if again is None else again[:3]


def world_from_plane(normal_cam: np.ndarray, offset_m: float, origin_cam: np.ndarray) -> np.ndarray:
    """(4, 4) world_from_camera for the ground n . x + d = 0 (camera frame).

    World z = n (up), the ground is z = 0, world x = the camera's optical axis projected onto the
    ground (the camera looks along +x), y = z cross x, and the world origin is origin_cam
    projected onto the ground. A camera looking straight down takes its image 'up' (-y) as x.
    """
    n = np.asarray(normal_cam, np.float64)
    n = n / np.linalg.norm(n)
    x = np.array([0.0, 0.0, 1.0]) - n[2] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, -1.0, 0.0]) - (-n[1]) * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.stack([x, y, n], 0)  # rows: world axes in camera coordinates
    o = np.asarray(origin_cam, np.float64)
    o = o - (n @ o + offset_m) * n
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ o
    return T


def estimate_ground(shape: body.BodyShape, qpos_cam: np.ndarray, k: int = 20, clip_m: float = 0.20,
                    up_hint_cam: tuple[float, float, float] | np.ndarray = (0.0, -1.0, 0.0),
                    fps: float = 30.0) -> np.ndarray:
    """world_from_camera (4, 4) from the body's motion in the camera frame.

    qpos_cam (T, 71): poses in the camera frame (OpenCV axes: y points down, so 'up' starts near
    up_hint_cam = -y), sampled at fps (the contact points' speeds need it).
    The normal comes from the feet's still contact points (`static_contact_normal`): the lowest
    points of each frame, which eq. 1 alone would fit, are on a walk the swing foot skimming the
    floor, on a hop the one planted sole (about which a plane pivots freely), and on a monocular
    estimate points of frames that float and sink by centimetres; a still contact point is on the
    ground, the plane's height may wander between frames, and the depth error that slides still
    feet along the line of sight to the body (`depth_drift_m`) is taken out first. The height is then eq. 1's (paper
    eq. 1, `fit_offset`): over frames, the squared k smallest signed distances of the body's
    surface to the plane, each clipped at clip_m (frames in the air don't pull it).
    Without still feet (no foot ever still near a common plane: lying, crawling, sliding) the
    previous estimate stays: the plane under all low points (`robust_plane_normal`) refined by
    eq. 1 over tilts and offset (`fit_plane`). The search starts at the body's mean up direction
    (`body_up`; the hint when the body is more than 45 degrees from it).
    The result (see `world_from_plane`): world z up along n with the ground at z = 0, world x the
    optical axis projected onto the ground, origin under the first frame's pelvis.
    """
    q = _check_qpos(qpos_cam, "qpos_cam")
    hint = np.asarray(up_hint_cam, np.float64)
    if hint.shape != (3,) or not np.isfinite(hint).all() or np.linalg.norm(hint) < 1e-9:
        raise InputError(None, f"up_hint_cam must be a non-zero 3-vector, found {up_hint_cam}.",
                         "pass the camera-frame up direction, e.g. (0, -1, 0).", "up_hint_cam")
    if k < 1 or not clip_m > 0:
        raise InputError(None, f"k must be >= 1 and clip_m > 0, found k={k}, clip_m={clip_m}.",
                         "use the defaults k=20, clip_m=0.20.", "k")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(None, f"fps must be a positive number, found {fps}.", "pass the clip's frame rate.", "fps")
    hint = hint / np.linalg.norm(hint)
    up = body_up(shape, q)
    # the body's mean up beats the camera's: cameras are often pitched 10-30 degrees; a body
    # lying or crawling (far from the hint) says nothing about up, so the hint stays then
    prior = up if up @ hint > np.cos(np.radians(45.0)) else hint
    centres, radii = surface_points(shape, q)
    masses = sample_masses_kg(shape)
    feet_idx, foot = foot_samples(shape)
    # a start under the low points of all frames: from the body's up alone, a start 10 degrees off
    # over a 4 m run leaves the far footprints outside the first contact band
    start, _ = _envelope_plane(centres, radii, prior, prior, 0.03, per_frame=False)
    rays = q[:, :3] / np.maximum(np.linalg.norm(q[:, :3], axis=-1, keepdims=True), 1e-9)
    found = static_contact_normal(centres, radii, masses, feet_idx, foot, fps, start, rays)
    if found is None:
        return world_from_plane(*fit_plane(centres, radii, robust_plane_normal(centres, radii, masses, prior), k, clip_m),
                                q[0, :3])
    n = found[0]
    n_eq1, d_eq1 = fit_plane(centres, radii, n, k, clip_m)
    if contact_scatter_m(centres, radii, n_eq1) < EXACT_CONTACT_M:
        return world_from_plane(n_eq1, d_eq1, q[0, :3])
    return world_from_plane(n, fit_offset(n, centres, radii, k, clip_m), q[0, :3])


def ground_with_normal(shape: body.BodyShape, qpos_cam: np.ndarray, normal_cam: np.ndarray, k: int = 20,
                       clip_m: float = 0.20) -> np.ndarray:
    """world_from_camera (4, 4) of the ground perpendicular to a known up direction normal_cam
    (3,) in the camera frame (the video's vertical, `image_vertical`): eq. 1 (`fit_offset`) places
    its height under the body, origin under the first frame's pelvis as in `estimate_ground`."""
    q = _check_qpos(qpos_cam, "qpos_cam")
    n = np.asarray(normal_cam, np.float64)
    if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
        raise InputError(None, f"normal_cam must be a non-zero 3-vector, found {normal_cam}.",
                         "pass the camera-frame up direction.", "normal_cam")
    n = n / np.linalg.norm(n)
    centres, radii = surface_points(shape, q)
    return world_from_plane(n, fit_offset(n, centres, radii, k, clip_m), q[0, :3])


def up_in_camera(world_from_camera: np.ndarray) -> np.ndarray:
    """(3,) the world's up (z) in the camera frame of a world_from_camera (4, 4)."""
    return np.asarray(world_from_camera, np.float64)[2, :3].copy()


def transform_qpos(qpos: np.ndarray, transform_4x4: np.ndarray) -> np.ndarray:
    """Poses (T, 71) moved rigidly by a 4x4 transform: the root's position and orientation change,
    the joints (relative rotations) do not."""
    q = np.array(_check_qpos(qpos), copy=True)
    Tm = np.asarray(transform_4x4, np.float64)
    if Tm.shape != (4, 4) or not np.isfinite(Tm).all():
        raise InputError(None, f"transform must be a finite 4x4 matrix, found shape {Tm.shape}.",
                         "pass scene.world_from_camera.", "world_from_camera")
    q[:, :3] = camera.transform_points(Tm, q[:, :3])
    rq = quat.from_matrix(Tm[:3, :3])
    q[:, 3:7] = quat.continuous(quat.normalize(quat.mul(rq, q[:, 3:7])))
    return q


def qpos_to_world(qpos_cam: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """(T, 71) camera-frame poses -> world-frame poses (z up, ground at z = 0)."""
    return transform_qpos(qpos_cam, world_from_camera)


def qpos_to_camera(qpos_world: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """(T, 71) world-frame poses -> camera-frame poses (the inverse of `qpos_to_world`)."""
    return transform_qpos(qpos_world, camera.invert_transform(np.asarray(world_from_camera, np.float64)))
