"""Ground plane from the body's motion (paper eq. 1) and the camera -> world transform it implies.

The plane is n . x + d = 0 in the camera frame (OpenCV axes, metres) with the unit normal n
pointing up, away from the ground; the signed distance of a point x is n . x + d (> 0 above).
The body's surface is its capsules: a capsule's sphere-swept point at axis point c with radius r
lies n . c + d - r above the plane at its lowest, so each capsule is sampled along its axis and
every sample counts with its radius.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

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


def surface_points(shape: body.BodyShape, qpos, samples_per_capsule: int = 16):
    """Points on the capsules' axes and their radii: the body surface as sphere-swept points.

    qpos (T, 71) in any frame. Returns centres (T, G * samples, 3) m and radii (G * samples,) m;
    the surface point of sample i nearest a plane with unit normal n is centres[:, i] - radii[i] n.
    Samples are evenly spaced from one end of each capsule to the other (ends included), so a
    long capsule (a sole) counts more than a short one, as a mesh's vertices would.
    """
    q = _check_qpos(qpos)
    T = q.shape[0]
    body_pos, body_quat, _ = body.forward_kinematics(shape, q[:, :3], q[:, 3:7], q[:, 7:].reshape(T, -1, 4))
    ends = body.capsule_endpoints_world(shape, body_pos, body_quat)  # (T, G, 2, 3)
    s = np.linspace(0.0, 1.0, samples_per_capsule)[None, None, :, None]
    pts = ends[:, :, :1] * (1.0 - s) + ends[:, :, 1:] * s  # (T, G, S, 3)
    radii = np.repeat(shape.capsule_radius_m, samples_per_capsule)
    return pts.reshape(T, -1, 3), radii


def plane_cost(normal, offset_m, centres, radii, k: int = 20, clip_m: float = 0.20):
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


def _robust_initial_plane(centres, radii, n_prior, k: int = 20, iterations: int = 20, keep_m: float = 0.03,
                          spread_prior_m: float = 0.03):
    """Plane through the body's lowest points, its tilt anchored at n_prior where they don't tell.

    Starting from n_prior and the low percentile of each frame's lowest point (frames in the air
    don't count), each frame's k lowest points that lie near the current plane are selected (a band
    that starts wide, the prior may be tens of degrees off, and narrows to keep_m) and their heights
    along n_prior regressed on their two horizontal coordinates. A ridge term, as if the points
    were also spread by spread_prior_m, keeps the slope that the points do not determine at the
    prior's: contact points of a walk along one line form a narrow strip that fixes the tilt along
    the walk but barely the tilt about it (a least-variance SVD fit even flips 90 degrees there).
    When the feet stay flat in one place eq. 1 is zero for any plane through 20 coplanar sole
    points, pivoted about one sole's line too, so this fit also decides the tilt there."""
    n_prior = n_prior / np.linalg.norm(n_prior)
    e1, e2 = _tangent_basis(n_prior)
    n = n_prior
    for i in range(iterations):
        band = max(keep_m, 0.2 * 0.6 ** i)
        dist = centres @ n - radii  # (T, P) heights up to the offset
        d = -np.percentile(dist.min(1), 20)
        kk = min(k, dist.shape[1])
        idx = np.argpartition(dist, kk - 1, axis=1)[:, :kk]
        low = np.take_along_axis(dist, idx, 1)
        near = low + d < band
        surf = np.take_along_axis(centres, idx[..., None], 1) - radii[idx][..., None] * n
        pts = surf[near]  # the surface points under the current normal
        if pts.shape[0] < 3:
            break
        rel = pts - pts.mean(0)
        X = np.stack([rel @ e1, rel @ e2], -1)
        A = X.T @ X + pts.shape[0] * spread_prior_m ** 2 * np.eye(2)
        a, b = np.linalg.solve(A, X.T @ (rel @ n_prior))
        n_new = n_prior - a * e1 - b * e2
        n_new /= np.linalg.norm(n_new)
        settled = band <= keep_m and np.degrees(np.arccos(np.clip(n_new @ n, -1, 1))) < 1e-4
        n = n_new
        if settled:
            break
    dist = centres @ n - radii
    d = -np.percentile(dist.min(1), 20)
    return n, d


def body_up(shape: body.BodyShape, qpos) -> np.ndarray:
    """(3,) mean direction from the pelvis to the neck over the clip, in the poses' frame.

    People stand, walk and run upright on average; the forward lean of a walk lies along the
    direction of travel, which the contact points determine anyway, while the sideways sway that
    the points of a straight walk cannot see averages out."""
    q = _check_qpos(qpos)
    T = q.shape[0]
    body_pos, _, _ = body.forward_kinematics(shape, q[:, :3], q[:, 3:7], q[:, 7:].reshape(T, -1, 4))
    trunk = body_pos[:, skeleton.BODIES.index("neck")] - body_pos[:, 0]
    trunk /= np.maximum(np.linalg.norm(trunk, axis=-1, keepdims=True), 1e-12)
    up = trunk.mean(0)
    return up / max(np.linalg.norm(up), 1e-12)


def _tangent_basis(n):
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def fit_plane(centres, radii, k: int = 20, clip_m: float = 0.20, up_prior=(0.0, -1.0, 0.0),
              tilt_prior: float = 1.0):
    """Minimise eq. 1 over planes. Returns the unit normal (3,) and offset d (m) in the frame of
    the centres. The normal is normalize(n_init + a e1 + b e2) (two tilts) with n_init from
    `_robust_initial_plane`; tilt_prior * T * (a^2 + b^2) (m^2 per rad^2 and frame) is added to
    the cost so tilts that the contact points leave free stay where the robust fit put them
    instead of following the capsule feet's mismatch with the real feet."""
    n_init, d_init = _robust_initial_plane(centres, radii, np.asarray(up_prior, np.float64), k)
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


def world_from_plane(normal_cam, offset_m: float, origin_cam) -> np.ndarray:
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


def estimate_ground(shape: body.BodyShape, qpos_cam, k: int = 20, clip_m: float = 0.20,
                    up_hint_cam=(0.0, -1.0, 0.0)) -> np.ndarray:
    """world_from_camera (4, 4) from the body's motion in the camera frame (paper eq. 1).

    qpos_cam (T, 71): poses in the camera frame (OpenCV axes: y points down, so 'up' starts near
    up_hint_cam = -y). Minimises, over the plane (unit normal n, offset d), the sum over frames of
    the squared k smallest signed distances of the body's surface to the plane, each clipped at
    clip_m (frames in the air don't pull the plane), by L-BFGS over two tilts and the offset.
    It starts from a plane fitted through each frame's k lowest points whose tilt, where those
    points leave it open (a straight walk, feet planted in one spot), stays at the body's mean
    up direction (`body_up`; the hint instead when the body is more than 45 degrees from it), and
    a weak tilt prior keeps eq. 1 from trading that tilt for the capsule feet's mismatch.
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
    hint = hint / np.linalg.norm(hint)
    up = body_up(shape, q)
    # the body's mean up beats the camera's: cameras are often pitched 10-30 degrees; a body
    # lying or crawling (far from the hint) says nothing about up, so the hint stays then
    prior = up if up @ hint > np.cos(np.radians(45.0)) else hint
    centres, radii = surface_points(shape, q)
    n, d = fit_plane(centres, radii, k, clip_m, prior)
    return world_from_plane(n, d, q[0, :3])


def transform_qpos(qpos, transform_4x4) -> np.ndarray:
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


def qpos_to_world(qpos_cam, world_from_camera) -> np.ndarray:
    """(T, 71) camera-frame poses -> world-frame poses (z up, ground at z = 0)."""
    return transform_qpos(qpos_cam, world_from_camera)


def qpos_to_camera(qpos_world, world_from_camera) -> np.ndarray:
    """(T, 71) world-frame poses -> camera-frame poses (the inverse of `qpos_to_world`)."""
    return transform_qpos(qpos_world, camera.invert_transform(np.asarray(world_from_camera, np.float64)))
