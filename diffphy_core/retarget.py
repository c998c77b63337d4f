"""Retargeting: 3D landmarks (T, 22, 3) -> poses on our skeleton (T, 71), and pose velocities.

`solve_ik` is a batched Levenberg-Marquardt over all frames at once, float64. Per frame the pose is
the root position (m), the root quaternion and 16 joint quaternions; each step perturbs every
rotation on the right, q <- q (x) exp(delta), so the Jacobians are plain geometry (a point moved by a
rotation about a body axis) and need no automatic differentiation. The cost per frame is

    sum_l w_l |x_l(q) - y_l|^2                      landmarks, metres^2
  + sum_d reg_d r_d^2                               pull unobservable DoF (twists, wrists) to rest
  + limit_weight * sum_d violation_d^2              soft anatomical limits on r = log(q), radians^2
  + smooth_weight * sum_{t' = t +- 1} |log(q_t'^-1 q_t)|^2 + |p_t - p_t'|^2   temporal smoothness

with r the joint rotation vectors (the components `skeleton.JOINT_LIMITS_RAD` bounds).
Smoothness couples frames; it is handled block-Jacobi style: each round solves every frame with its
neighbours from the previous round held fixed.

Why numpy and not a jitted JAX solver: the same LM in JAX (jacfwd through forward kinematics) took
30-110 s to compile on 2 CPU cores; the analytic version needs no compile and retargets a 300-frame
clip in about a second.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import body, quat, skeleton
from .errors import InputError

#: initial LM damping: starting this damped keeps frames out of the local minima a bold first
#: Gauss-Newton step from the rest pose falls into (measured: 0 of 300 random poses stuck vs 13 at 1e-3)
_LAMBDA0 = 0.1
CHUNK = 256  # frames per batched solve; bounds the Jacobian's memory (CHUNK x 270 x 54 doubles)
N_VARS = 6 + 3 * skeleton.N_JOINTS  # root position, root rotation increment, joint rotation increments
_NQ = 7 + 4 * skeleton.N_JOINTS
_LM = {n: i for i, n in enumerate(skeleton.LANDMARKS)}
_J = {n: i for i, n in enumerate(skeleton.JOINTS)}


def _ancestors() -> np.ndarray:
    """(22, 17) 1 where body b is the landmark's body or one of its ancestors."""
    A = np.zeros((skeleton.N_LANDMARKS, len(skeleton.BODIES)))
    for li, b in enumerate(skeleton.LANDMARK_BODY_INDEX):
        while b >= 0:
            A[li, b] = 1.0
            b = skeleton.PARENT_INDEX[b]
    return A


_ANCESTOR = _ancestors()


@dataclasses.dataclass(frozen=True)
class IKWeights:
    """Cost weights of `solve_ik`. Landmark errors are in metres and weighted by the confidences,
    so a regulariser weight of 1e-4 makes 1 rad of deviation cost as much as 1 cm of error."""

    rest_reg: float = 1e-4  # every joint DoF, towards the rest pose
    unobservable_reg: float = 1e-2  # wrists and forearm twist: no landmark beyond the wrist sees them
    hinge_reg: float = 1e-2  # knee ab/adduction and twist, elbow ab/adduction: nearly hinges, and
    # a knee twist moves the ankle exactly as a hip twist does, so without this they split the twist
    limit_weight: float = 1.0  # per rad^2 of limit violation
    smooth_weight: float = 1e-4  # per rad^2 / m^2 of change between consecutive frames

    def reg_vector(self) -> np.ndarray:
        """(48,) per-DoF regulariser weights in JOINTS order, 3 components each."""
        reg = np.full((skeleton.N_JOINTS, 3), self.rest_reg)
        for side in "lr":
            reg[_J[f"{side}_wrist"], :] = self.unobservable_reg
            reg[_J[f"{side}_elbow"], 2] = self.unobservable_reg  # twist about the forearm axis
            reg[_J[f"{side}_elbow"], 0] = self.hinge_reg
            reg[_J[f"{side}_knee"], [0, 2]] = self.hinge_reg
        return reg.reshape(-1)


# ---------------------------------------------------------------- LM core (numpy, batched)
def _hat(v):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _right_jacobian_inv(phi):
    """(..., 3) rotation vectors -> (..., 3, 3) d log(exp(phi) exp(delta)) / d delta at delta = 0."""
    th = np.linalg.norm(phi, axis=-1)
    th_c = np.clip(th, 1e-6, np.pi - 1e-3)
    coef = np.where(th < 1e-4, 1.0 / 12.0,
                    1.0 / th_c ** 2 - (1.0 + np.cos(th_c)) / (2.0 * th_c * np.sin(th_c)))
    K = _hat(phi)
    return np.eye(3) + 0.5 * K + coef[..., None, None] * (K @ K)


def _cross(a, b):
    """np.cross without its per-call overhead (it dominated the solver's time)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


_NB = len(skeleton.BODIES)
_NL = skeleton.N_LANDMARKS
_NJ = skeleton.N_JOINTS
# index arrays that scatter per-body 3x3 blocks into the (54, 54) normal matrix
_BLK_R = (3 + 3 * np.arange(_NB)[:, None, None] + np.arange(3)[None, :, None]) * np.ones((1, 1, 3), int)
_BLK_C = np.swapaxes(_BLK_R, 1, 2)


class _Problem:
    """One chunk of frames: targets, weights, neighbours and the weights of the cost terms.

    The residual vector per frame is [landmarks (66), regulariser (48), limits (48), smoothness per
    neighbour (3 + 51)]; only the landmark rows' Jacobian is stored densely, the other terms add
    3x3 blocks to the normal equations directly.
    """

    def __init__(self, shape, target, sqrt_w, neighbours, reg_w, limits, limit_w, smooth_w):
        self.shape, self.target, self.sqrt_w = shape, target, sqrt_w
        self.neighbours = neighbours  # [(pos (C,3), quats (C,17,4), has (C,))]
        self.reg = reg_w.reshape(_NJ, 3)
        self.lo, self.hi = limits[:, 0].reshape(_NJ, 3), limits[:, 1].reshape(_NJ, 3)
        self.limit_w = limit_w
        self.smooth_w = smooth_w

    def evaluate(self, pos, quats):
        """Everything the cost and the normal equations need, per frame (a dict of (C, ...) arrays)."""
        body_pos, body_quat, lm = body.forward_kinematics(self.shape, pos, quats[:, 0], quats[:, 1:])
        r_lm = self.sqrt_w[..., None] * (lm - self.target)  # (C, 22, 3)
        rv = quat.log(quats[:, 1:])  # (C, 16, 3)
        viol_lo = np.maximum(self.lo - rv, 0.0)
        viol_hi = np.maximum(rv - self.hi, 0.0)
        cost = (np.sum(r_lm ** 2, (1, 2)) + np.sum(self.reg * rv ** 2, (1, 2))
                + self.limit_w * np.sum((viol_lo + viol_hi) ** 2, (1, 2)))
        ev = dict(pos=pos, quats=quats, body_pos=body_pos, body_quat=body_quat, lm=lm, r_lm=r_lm, rv=rv,
                  viol_lo=viol_lo, viol_hi=viol_hi)
        for k, (nb_pos, nb_quat, has) in enumerate(self.neighbours):
            dp = pos - nb_pos
            rel = quat.log(quat.mul(quat.conj(nb_quat), quats))  # (C, 17, 3)
            cost = cost + self.smooth_w * has * (np.sum(dp ** 2, -1) + np.sum(rel ** 2, (1, 2)))
            ev[f"dp{k}"], ev[f"rel{k}"] = dp, rel
        ev["cost"] = cost
        return ev

    def normal_equations(self, ev):
        """Gauss-Newton H (C, 54, 54) and gradient g (C, 54) of half the cost."""
        C = ev["pos"].shape[0]
        # landmarks: a rotation about body b's axis k moves every point below b by R_b e_k x (x - p_b)
        axes = np.swapaxes(quat.to_matrix(ev["body_quat"]), -1, -2)  # (C, 17, k, 3) body axes in the world
        lever = ev["lm"][:, :, None, :] - ev["body_pos"][:, None, :, :]  # (C, 22, 17, 3)
        d = _cross(axes[:, None, :, :, :], lever[:, :, :, None, :])  # (C, 22, 17, k, 3)
        d = d * (_ANCESTOR[None, :, :, None, None] * self.sqrt_w[:, :, None, None, None])
        J = np.empty((C, _NL * 3, N_VARS))
        J[:, :, 3:] = np.transpose(d, (0, 1, 4, 2, 3)).reshape(C, 3 * _NL, 3 * _NB)
        J[:, :, :3] = np.tile(np.eye(3), (_NL, 1))[None] * np.repeat(self.sqrt_w, 3, 1)[..., None]
        Jt = np.swapaxes(J, 1, 2)
        H = Jt @ J
        g = (Jt @ ev["r_lm"].reshape(C, -1, 1))[..., 0]
        # joint rotation vectors r = log(q): d r / d delta is the inverse right Jacobian
        Jr = _right_jacobian_inv(ev["rv"])  # (C, 16, 3, 3)
        active = (ev["viol_lo"] > 0) | (ev["viol_hi"] > 0)
        D = self.reg + self.limit_w * active  # (C, 16, 3) Gauss-Newton weights per component
        e = self.reg * ev["rv"] + self.limit_w * (ev["viol_hi"] - ev["viol_lo"])
        blocks = np.zeros((C, _NB, 3, 3))
        gb = np.zeros((C, _NB, 3))
        blocks[:, 1:] = np.einsum("cjki,cjk,cjkl->cjil", Jr, D, Jr)
        gb[:, 1:] = np.einsum("cjki,cjk->cji", Jr, e)
        for k, (_, _, has) in enumerate(self.neighbours):
            s = (self.smooth_w * has)[:, None]
            H[:, :3, :3] += s[..., None] * np.eye(3)
            g[:, :3] += s * ev[f"dp{k}"]
            Jn = _right_jacobian_inv(ev[f"rel{k}"])  # (C, 17, 3, 3)
            blocks += s[..., None, None] * np.einsum("cbki,cbkl->cbil", Jn, Jn)
            gb += s[..., None] * np.einsum("cbki,cbk->cbi", Jn, ev[f"rel{k}"])
        H[:, _BLK_R, _BLK_C] += blocks
        g[:, 3:] += gb.reshape(C, -1)
        return H, g


def _apply(pos, quats, dx):
    dpos = dx[:, :3]
    dq = quat.exp(dx[:, 3:].reshape(dx.shape[0], -1, 3))
    return pos + dpos, quat.normalize(quat.mul(quats, dq))


def _select(ok, new: dict, old: dict) -> dict:
    return {k: np.where(ok.reshape((-1,) + (1,) * (v.ndim - 1)), v, old[k]) for k, v in new.items()}


def _levenberg_marquardt(problem: _Problem, pos, quats, n_iter: int):
    """n_iter LM steps for every frame at once (each with its own damping). Returns pos, quats, cost (C,)."""
    C = pos.shape[0]
    lam = np.full(C, _LAMBDA0)
    ev = problem.evaluate(pos, quats)
    idx = np.arange(N_VARS)
    for _ in range(n_iter):
        H, g = problem.normal_equations(ev)
        H[:, idx, idx] += lam[:, None] * (H[:, idx, idx] + 1e-9)
        dx = -np.linalg.solve(H, g[..., None])[..., 0]
        ev_new = problem.evaluate(*_apply(ev["pos"], ev["quats"], dx))
        ok = ev_new["cost"] < ev["cost"]
        ev = _select(ok, ev_new, ev)
        lam = np.clip(np.where(ok, lam * 0.3, lam * 5.0), 1e-9, 1e9)
    return ev["pos"], ev["quats"], ev["cost"]


# ---------------------------------------------------------------- initialisation (numpy)
def _root_from_landmarks(landmarks: np.ndarray, w: np.ndarray):
    """Root position (T, 3) and orientation (T, 4) from the hip and shoulder lines.

    The body's y axis (left) follows the right-to-left hip line (else the shoulder line), z (up)
    the pelvis-to-shoulders direction made orthogonal to it. Frames where these are not visible
    take the nearest frame that has them; a clip with none starts upright at its landmarks' mean.
    """
    T = landmarks.shape[0]
    ok = w > 0

    def pt(name):
        return landmarks[:, _LM[name]], ok[:, _LM[name]]

    lh, lh_ok = pt("l_hip")
    rh, rh_ok = pt("r_hip")
    ls, ls_ok = pt("l_shoulder")
    rs, rs_ok = pt("r_shoulder")
    pel, pel_ok = pt("pelvis")
    hips = lh_ok & rh_ok
    shoulders = ls_ok & rs_ok
    y = np.where(hips[:, None], lh - rh, ls - rs)
    y_ok = hips | shoulders
    pelvis = np.where(pel_ok[:, None], pel, 0.5 * (lh + rh))
    pelvis_ok = pel_ok | hips
    up = 0.5 * (ls + rs) - pelvis
    up_ok = shoulders & pelvis_ok
    yn = np.linalg.norm(y, axis=-1, keepdims=True)
    y = y / np.maximum(yn, 1e-9)
    z = up - np.sum(up * y, -1, keepdims=True) * y
    zn = np.linalg.norm(z, axis=-1, keepdims=True)
    z = z / np.maximum(zn, 1e-9)
    x = np.cross(y, z)
    R = np.stack([x, y, z], -1)
    rot_ok = y_ok & up_ok & (yn[:, 0] > 1e-3) & (zn[:, 0] > 1e-3)

    any_lm = ok.any(1)
    mean_lm = np.where(any_lm[:, None], np.nansum(np.where(ok[..., None], landmarks, 0.0), 1)
                       / np.maximum(ok.sum(1), 1)[:, None], 0.0)
    pos = np.where(pelvis_ok[:, None], pelvis, mean_lm)
    pos_ok = pelvis_ok | any_lm
    q = quat.identity((T,))
    if rot_ok.any():
        q[rot_ok] = quat.from_matrix(R[rot_ok])
    frames = np.arange(T)
    for valid, arr in ((rot_ok, q), (pos_ok, pos)):
        if valid.any() and not valid.all():
            src = np.flatnonzero(valid)
            nearest = src[np.abs(frames[:, None] - src[None]).argmin(1)]
            arr[~valid] = arr[nearest[~valid]]
    return pos, quat.continuous(q)


def _frame_from_axes(z_axis, x_hint, ok):
    """(T, 3, 3) rotations whose z column is z_axis and whose x column lies towards x_hint
    (identity where ok is False or the hint is parallel to z)."""
    z = z_axis / np.maximum(np.linalg.norm(z_axis, axis=-1, keepdims=True), 1e-12)
    x = x_hint - np.sum(x_hint * z, -1, keepdims=True) * z
    xn = np.linalg.norm(x, axis=-1, keepdims=True)
    good = ok & (xn[:, 0] > 0.2 * np.linalg.norm(x_hint, axis=-1))
    x = x / np.maximum(xn, 1e-12)
    R = np.stack([x, np.cross(z, x), z], -1)
    R[~good] = np.eye(3)
    return R, good


def _swing(u_from, u_to):
    """(T, 3, 3) smallest rotations taking unit u_from (3,) onto the directions u_to (T, 3)."""
    u_to = u_to / np.maximum(np.linalg.norm(u_to, axis=-1, keepdims=True), 1e-12)
    axis = np.cross(u_from, u_to)
    s = np.linalg.norm(axis, axis=-1)
    ang = np.arctan2(s, np.sum(u_from * u_to, -1))
    # antiparallel: any axis orthogonal to u_from; x suits the limbs' -z rest direction
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    return quat.to_matrix(quat.exp(axis * ang[:, None]))


def _init_limbs(landmarks, w, root_q):
    """Joint quaternions (T, 16, 4): shoulders, hips, elbows and knees from the observed limb
    directions, the rest at rest. The parent (spine3 / pelvis) is assumed at the root's orientation.

    Each upper limb's frame gets z along minus the bone and x so that the observed lower limb bends
    the way the hinge bends (forearm forward, shin backward); a bold LM step from the rest pose can
    instead fold a raised arm backwards into the elbow limit and stay there.
    """
    T = landmarks.shape[0]
    ok = w > 0
    q = quat.identity((T, skeleton.N_JOINTS))
    R_root = quat.to_matrix(root_q)
    down = np.array([0.0, 0.0, -1.0])
    for side in "lr":
        for upper, lower, end, bend in (("shoulder", "elbow", "wrist", 1.0), ("hip", "knee", "ankle", -1.0)):
            a, b, c = (_LM[f"{side}_{n}"] for n in (upper, lower, end))
            seen_ab = ok[:, a] & ok[:, b]
            seen_abc = seen_ab & ok[:, c]
            # directions in the parent's (root-aligned) frame
            u = np.einsum("tji,tj->ti", R_root, landmarks[:, b] - landmarks[:, a])
            f = np.einsum("tji,tj->ti", R_root, landmarks[:, c] - landmarks[:, b])
            R_plane, planar = _frame_from_axes(-u, bend * f, seen_abc)
            R_swing = _swing(down, u)
            R_up = np.where(planar[:, None, None], R_plane, np.where(seen_ab[:, None, None], R_swing, np.eye(3)))
            q[:, _J[f"{side}_{upper}"]] = quat.from_matrix(R_up)
            cosang = np.sum(u * f, -1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(f, axis=-1), 1e-12)
            flex = np.where(planar, np.arccos(np.clip(cosang, -1.0, 1.0)), 0.0)
            # elbow flexion is a negative y rotation, knee flexion a positive one
            q[:, _J[f"{side}_{lower}"]] = quat.exp(np.stack([0 * flex, -bend * flex, 0 * flex], -1))
    return q


def _validate(landmarks, weights, init_qpos):
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (skeleton.N_LANDMARKS, 3):
        raise InputError(None, f"landmarks must have shape (T, {skeleton.N_LANDMARKS}, 3), found {lm.shape}.",
                         "map keypoints with skeleton.to_landmarks first.", "landmarks")
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != lm.shape[:2]:
        raise InputError(None, f"weights must have shape {lm.shape[:2]}, found {w.shape}.",
                         "give one confidence per frame and landmark.", "weights")
    if np.any(w < 0):
        raise InputError(None, "weights must be >= 0.", "use confidences in [0, 1].", "weights")
    w = np.where(np.isfinite(w) & np.isfinite(lm).all(-1), w, 0.0)
    lm = np.where(w[..., None] > 0, lm, 0.0)
    if init_qpos is not None:
        init_qpos = np.asarray(init_qpos, dtype=np.float64)
        if init_qpos.shape != (lm.shape[0], 7 + 4 * skeleton.N_JOINTS) or not np.isfinite(init_qpos).all():
            raise InputError(None, f"init_qpos must be finite with shape ({lm.shape[0]}, 71), found {init_qpos.shape}.",
                             "pass None to initialise from the landmarks.", "init_qpos")
    return lm, w, init_qpos


# ---------------------------------------------------------------- public API
def solve_ik(shape: body.BodyShape, landmarks: np.ndarray, weights: np.ndarray, init_qpos: np.ndarray | None = None,
             iterations: int = 25,
             weights_cfg: IKWeights = IKWeights(), smooth_rounds: int = 1) -> np.ndarray:
    """Poses (T, 71) whose landmarks best match the given ones (any frame; usually the camera's).

    landmarks (T, 22, 3) m in skeleton.LANDMARKS order; weights (T, 22) >= 0 (confidences).
    NaN landmarks and weight-0 landmarks are ignored. init_qpos (T, 71) optional starting poses;
    without it the root starts from the hip and shoulder lines (any yaw), shoulders/hips/elbows/knees
    from the observed limb directions and the other joints at rest,
    and every frame gets a second try warm-started from the previous frame's solution (the lower
    cost wins). iterations: LM steps of the first round; each of the `smooth_rounds` later rounds
    (temporal smoothness on) runs half as many.
    Returns qpos (T, 71): root position (m), root quaternion, 16 joint quaternions (w-x-y-z).
    """
    lm, w, init_qpos = _validate(landmarks, weights, init_qpos)
    T = lm.shape[0]
    nj = skeleton.N_JOINTS
    if T == 0:
        return np.zeros((0, _NQ))
    if init_qpos is None:
        pos, root_q = _root_from_landmarks(lm, w)
        quats = np.concatenate([root_q[:, None], _init_limbs(lm, w, root_q)], 1)
    else:
        pos = init_qpos[:, :3].copy()
        quats = quat.normalize(np.concatenate([init_qpos[:, 3:7][:, None], init_qpos[:, 7:].reshape(T, nj, 4)], 1))
    sqrt_w = np.sqrt(w)
    reg_w = weights_cfg.reg_vector()
    limits = skeleton.joint_limits_array().reshape(-1, 2)
    frame = np.arange(T)

    def run_round(pos, quats, smooth_w, n_iter):
        nb_prev = nb_next = None
        if smooth_w > 0:
            nb_prev = (pos[np.maximum(frame - 1, 0)], quats[np.maximum(frame - 1, 0)], (frame > 0) * 1.0)
            nb_next = (pos[np.minimum(frame + 1, T - 1)], quats[np.minimum(frame + 1, T - 1)], (frame < T - 1) * 1.0)
        out_p, out_q, out_c = [], [], []
        for c in range(0, T, CHUNK):
            sl = slice(c, c + CHUNK)
            cut = (lambda n, sl=sl: None if n is None else tuple(a[sl] for a in n))
            nbs = [] if nb_prev is None else [cut(nb_prev), cut(nb_next)]
            problem = _Problem(shape, lm[sl], sqrt_w[sl], nbs, reg_w, limits, weights_cfg.limit_weight, smooth_w)
            p, q, cost = _levenberg_marquardt(problem, pos[sl], quats[sl], n_iter)
            out_p.append(p)
            out_q.append(q)
            out_c.append(cost)
        return np.concatenate(out_p), np.concatenate(out_q), np.concatenate(out_c)

    pos, quats, cost = run_round(pos, quats, 0.0, int(iterations))
    if T > 1 and init_qpos is None:
        # frames stuck in a poor local minimum (a limb folded the wrong way, a flipped torso) get a
        # second try from the previous frame's pose, at their own root position
        prev = np.maximum(frame - 1, 0)
        pos2, quats2, cost2 = run_round(pos, quats[prev], 0.0, int(iterations))
        better = cost2 < cost - 1e-12
        pos = np.where(better[:, None], pos2, pos)
        quats = np.where(better[:, None, None], quats2, quats)
    if weights_cfg.smooth_weight > 0 and T > 1:
        for _ in range(smooth_rounds):
            pos, quats, _ = run_round(pos, quats, weights_cfg.smooth_weight, max(1, int(iterations) // 2))
    # joint quaternions as exp of their rotation vectors (w >= 0), the root continuous in time
    jq = quat.exp(quat.log(quats[:, 1:]))
    root_q = quat.continuous(quats[:, 0])
    return np.concatenate([pos, root_q, jq.reshape(T, -1)], -1)


def landmark_error_m(shape: body.BodyShape, qpos: np.ndarray, landmarks: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(T, 22) distance (m) between the pose's landmarks and the given ones; NaN where weight 0."""
    qpos = np.asarray(qpos, np.float64)
    _, _, lm = body.forward_kinematics(shape, *skeleton.split_qpos(qpos))
    err = np.linalg.norm(lm - np.asarray(landmarks, np.float64), axis=-1)
    return np.where(np.asarray(weights) > 0, err, np.nan)


def finite_difference_qvel(qpos: np.ndarray, dt_s: float) -> np.ndarray:
    """(T, 71) poses -> (T, 54) MuJoCo velocities by central differences (one-sided at the ends).

    Layout as MuJoCo's free root + ball joints: root linear velocity (m/s, world frame), root
    angular velocity (rad/s, body frame), 16 x 3 joint angular velocities (rad/s, child frame).
    Rotations differ by log(q_a^-1 q_b), the shortest rotation, as mj_differentiatePos does.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 7 + 4 * skeleton.N_JOINTS:
        raise InputError(None, f"qpos must have shape (T, 71), found {qpos.shape}.", "pass poses from solve_ik.", "qpos")
    if not dt_s > 0:
        raise InputError(None, f"dt_s must be > 0, found {dt_s}.", "pass 1 / fps.", "dt_s")
    T = qpos.shape[0]
    if T < 2:
        return np.zeros((T, 6 + 3 * skeleton.N_JOINTS))
    ia = np.concatenate([[0], np.arange(T - 2), [T - 2]])
    ib = np.concatenate([[1], np.arange(2, T), [T - 1]])
    span = (ib - ia)[:, None] * dt_s
    a, b = qpos[ia], qpos[ib]
    lin = (b[:, :3] - a[:, :3]) / span
    qa = np.concatenate([a[:, 3:7][:, None], a[:, 7:].reshape(T, -1, 4)], 1)
    qb = np.concatenate([b[:, 3:7][:, None], b[:, 7:].reshape(T, -1, 4)], 1)
    ang = quat.log(quat.mul(quat.conj(qa), qb)) / span[:, None]
    return np.concatenate([lin, ang.reshape(T, -1)], -1)


def _calibration_inputs(shape: body.BodyShape, qpos, landmarks, weights):
    """(landmarks (T, 22, 3), weights with 0 where a landmark is NaN, body positions (T, 17, 3) and
    rotations (T, 17, 4) of the poses qpos (T, 71))."""
    qpos = np.asarray(qpos, np.float64)
    lm = np.asarray(landmarks, np.float64)
    w = np.where(np.isfinite(lm).all(-1), np.asarray(weights, np.float64), 0.0)
    bpos, bquat, _ = body.forward_kinematics(shape, *skeleton.split_qpos(qpos))
    return lm, w, bpos, bquat


def _bounded(shift: np.ndarray, max_norm: float) -> np.ndarray:
    n = np.linalg.norm(shift)
    return shift if n <= max_norm else shift * (max_norm / n)


#: landmarks that are not joint centres: where an estimator puts them ("pelvis" between the hips, "spine", "thorax", the head
#: points, heels and toes) differs between conventions and skeletons by several centimetres
CALIBRATED_LANDMARKS = ("pelvis", "spine", "thorax", "nose", "head", "head_top", "l_heel", "r_heel", "l_toe", "r_toe")


def calibrate_landmarks(shape: body.BodyShape, qpos: np.ndarray, landmarks: np.ndarray, weights: np.ndarray,
                        names: tuple[str, ...] = CALIBRATED_LANDMARKS, max_shift_m: float = 0.15) -> body.BodyShape:
    """Move non-joint landmarks to where this clip's estimator puts them on the body.

    For each named landmark, the offset in its body's frame that best fits the observations over all
    frames, given the poses qpos (T, 71): the weighted mean of R_b^T (x_obs - p_b) (a linear least
    squares problem with that closed form), kept within max_shift_m of the default offset. Joint
    centres are left alone: they define the bones the physics body is built from. Marker calibration
    as in motion-capture pipelines; the poses should then be solved again with the returned shape.
    """
    lm, w, bpos, bquat = _calibration_inputs(shape, qpos, landmarks, weights)
    offsets = shape.landmark_offsets_m.copy()
    for name in names:
        i = _LM[name]
        wi = w[:, i]
        if wi.sum() < 1e-6:
            continue
        b = skeleton.LANDMARK_BODY_INDEX[i]
        local = quat.rotate(quat.conj(bquat[:, b]), np.nan_to_num(lm[:, i]) - bpos[:, b])
        fit = (wi[:, None] * local).sum(0) / wi.sum()
        offsets[i] = shape.landmark_offsets_m[i] + _bounded(fit - shape.landmark_offsets_m[i], max_shift_m)
    return dataclasses.replace(shape, landmark_offsets_m=offsets)


#: joints whose landmark is the joint centre in every convention but whose placement on the parent
#: (shoulder and hip width and height) varies between people and skeletons; mirrored pairs
CALIBRATED_JOINT_PAIRS = (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"))
#: conventions whose hip keypoints are not the hip joint centres (they sit higher and wider)
NON_ANATOMICAL_HIPS = ("coco17", "blazepose33", "body25")


def calibrate_joint_offsets(shape: body.BodyShape, qpos: np.ndarray, landmarks: np.ndarray, weights: np.ndarray,
                            pairs: tuple[tuple[str, str], ...] = CALIBRATED_JOINT_PAIRS, max_shift_m: float = 0.08) -> body.BodyShape:
    """Place shoulders and hips on their parent where this clip's joints are.

    For a joint whose landmark is its body's origin, the offset in the parent's frame that best fits
    the observations is the weighted mean of R_parent^T (x_obs - p_parent) over frames. Left and right
    are fitted together (mirrored in y) so the body stays symmetric; each offset stays within
    max_shift_m of its current value. Solve the poses again with the returned shape.
    """
    lm, w, bpos, bquat = _calibration_inputs(shape, qpos, landmarks, weights)
    offsets = shape.offsets_m.copy()
    mirror = np.array([1.0, -1.0, 1.0])
    for left, right in pairs:
        fits, wsum = [], 0.0
        for name, sign in ((left, np.ones(3)), (right, mirror)):
            i, b = _LM[name], skeleton.BODIES.index(name)
            p = skeleton.PARENT_INDEX[b]
            wi = w[:, i]
            local = quat.rotate(quat.conj(bquat[:, p]), np.nan_to_num(lm[:, i]) - bpos[:, p])
            fits.append(sign * (wi[:, None] * local).sum(0))
            wsum += wi.sum()
        if wsum < 1e-6:
            continue
        fit_left = (fits[0] + fits[1]) / wsum
        b_left, b_right = skeleton.BODIES.index(left), skeleton.BODIES.index(right)
        shift = _bounded(fit_left - shape.offsets_m[b_left], max_shift_m)
        offsets[b_left] = shape.offsets_m[b_left] + shift
        offsets[b_right] = shape.offsets_m[b_right] + mirror * shift
    return dataclasses.replace(shape, offsets_m=offsets)
