"""A contact-aware feed-forward first guess of the PD targets (docs/method.md, "First guess").

PD control alone lags: a stance knee carrying body weight needs ~100 N m, which kp = 1000 N m/rad
only produces 0.1 rad away from its target, so a body started on the kinematic targets sags and
leans within a window and the optimiser spends its budget finding the offsets. Here we estimate
them per frame, before any optimisation:

1. inverse dynamics of the kinematic track with contacts switched off (MuJoCo C `mj_inverse`):
   the generalised force qfrc (54,) that would produce the track's accelerations, including the
   joints' damping;
2. ground reaction forces at the foot points near the floor that best explain the root's 6 rows
   of qfrc (the root has no actuator: only the ground can push it): a small non-negative least
   squares problem over the edges of each point's linearised friction cone (scipy's NNLS);
3. joint torques tau = qfrc[6:] - J_joints^T f, and PD-target offsets tau / kp in each joint's
   frame, bounded in size.

Frames in the air get no ground forces (their root residual is left unexplained, as it should be
for a track that is not physically consistent). Scene boxes are not contact candidates here.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import quat, retarget, skeleton

if TYPE_CHECKING:
    import mujoco

#: a foot point this close to the ground (m) may carry force in the first guess
CONTACT_CANDIDATE_M = 0.04
#: largest PD-target offset of one joint (rad): keeps a frame whose track cannot be explained from
#: driving a joint to its limit
MAX_OFFSET_RAD = 0.5
#: Gaussian low-pass (frames) of the velocities and accelerations that inverse dynamics reads:
#: estimator jitter differentiated twice is noise, not motion
SMOOTH_FRAMES = 2.0
#: ridge weight on the cone-edge forces (per N^2, relative to the N^2 of the root wrench rows): picks
#: the smallest forces among equally good ones (double support is otherwise underdetermined)
RIDGE = 1e-4


def track_derivatives(qpos: np.ndarray, fps: float, sigma_frames: float = SMOOTH_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """(qvel (T, 54), qacc (T, 54)) of a track (T, 71) by smoothed finite differences (m/s, rad/s, /s^2)."""
    from scipy.ndimage import gaussian_filter1d

    v = retarget.finite_difference_qvel(qpos, 1.0 / fps)
    if qpos.shape[0] < 3:
        return v, np.zeros_like(v)
    v = gaussian_filter1d(v, sigma_frames, axis=0, mode="nearest")
    a = np.gradient(v, 1.0 / fps, axis=0)
    a = gaussian_filter1d(a, sigma_frames, axis=0, mode="nearest")
    return v, a


def _cone_edges(mu: float) -> np.ndarray:
    """(4, 3) edges n ± mu t of the pyramidal friction cone for the ground's normal +z."""
    return np.array([[mu, 0, 1], [-mu, 0, 1], [0, mu, 1], [0, -mu, 1]], np.float64)


def _foot_points(model, data, foot_bodies):
    """[(point (3,), body id)] end-sphere bottoms of every capsule of the given bodies (world, m)."""
    pts = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b not in foot_bodies:
            continue
        r, half = model.geom_size[g, 0], model.geom_size[g, 1]
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        for s in (-1.0, 1.0):
            p = data.geom_xpos[g] + s * half * axis
            pts.append((p - np.array([0.0, 0.0, r]), b))
    return pts


def feedforward_offsets(model: mujoco.MjModel, qpos: np.ndarray, fps: float, kp: float,
                        friction: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """PD-target offsets (T, 16, 3) rad, in the knot layout of `optimize` (added to log(q_kin)), and
    per frame the vertical ground force of the first guess (T,) N.

    model: the body's MuJoCo model (sim.build_model) whose joint damping is the PD kd; qpos (T, 71)
    the kinematic track in the world (z up, ground z = 0)."""
    import mujoco
    from scipy.optimize import nnls

    T = qpos.shape[0]
    qvel, qacc = track_derivatives(qpos, fps)
    m = model
    saved = int(m.opt.disableflags)
    m.opt.disableflags = saved | int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    d = mujoco.MjData(m)
    feet = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("l_ankle", "r_ankle")}
    edges = _cone_edges(friction)
    jacp = np.zeros((3, m.nv))
    tau = np.zeros((T, m.nv - 6))
    fz = np.zeros(T)
    try:
        for t in range(T):
            d.qpos[:] = qpos[t]
            d.qvel[:] = qvel[t]
            d.qacc[:] = qacc[t]
            mujoco.mj_inverse(m, d)
            qfrc = d.qfrc_inverse.copy()
            cand = [(p, b) for p, b in _foot_points(m, d, feet) if p[2] < CONTACT_CANDIDATE_M]
            if cand:
                # generalised force of each cone edge at each point: J^T e  (nv, P * 4)
                cols = []
                for p, b in cand:
                    mujoco.mj_jac(m, d, jacp, None, p, b)
                    cols.append(jacp.T @ edges.T)
                G = np.concatenate(cols, 1)
                A = np.vstack([G[:6], np.sqrt(RIDGE) * np.eye(G.shape[1])])
                rhs = np.concatenate([qfrc[:6], np.zeros(G.shape[1])])
                beta, _ = nnls(A, rhs, maxiter=50 * G.shape[1])
                qfrc = qfrc - G @ beta
                fz[t] = float(np.sum(beta.reshape(-1, 4).sum(1)))
            tau[t] = qfrc[6:]
    finally:
        m.opt.disableflags = saved
    err = (tau / kp).reshape(T, skeleton.N_JOINTS, 3)
    n = np.linalg.norm(err, axis=-1, keepdims=True)
    err = err * np.minimum(1.0, MAX_OFFSET_RAD / np.maximum(n, 1e-12))
    # the target q̂ = q_kin ⊗ exp(err) gives kp * err at the kinematic pose; optimize's knots add
    # their variables to log(q_kin), so return log(q̂) - log(q_kin)
    jq = qpos[:, 7:].reshape(T, skeleton.N_JOINTS, 4)
    jq = jq * np.where(jq[..., :1] < 0, -1.0, 1.0)
    target = quat.mul(jq, quat.exp(err))
    target = target * np.where(np.sum(target * jq, -1, keepdims=True) < 0, -1.0, 1.0)
    return quat.log(target) - quat.log(jq), fz
