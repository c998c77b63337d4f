"""What every exporter starts from: one track (physics or kinematics) sampled at the output frame
rate, the z-up -> y-up axis change, and simulation-step kinetics averaged onto output frames.

Time convention: video frame i is at t = i / fps; simulation step s covers [s * dt, (s + 1) * dt).
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from .. import body as body_mod
from .. import quat
from ..errors import InputError

if TYPE_CHECKING:
    from ..result import ReconstructionResult

GRAVITY_M_S2 = 9.81

#: v_yup = YUP_FROM_ZUP @ v_zup. Our world is x forward, y left, z up; glTF and BVH importers want
#: y up with the character facing +z, hence (X, Y, Z)_yup = (y, z, x)_zup: a cyclic permutation,
#: i.e. a proper rotation, so rotations convert by conjugation and lengths stay in metres.
YUP_FROM_ZUP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def vec_to_yup(v: np.ndarray) -> np.ndarray:
    """(..., 3) z-up vectors -> y-up vectors."""
    return np.asarray(v, np.float64)[..., [1, 2, 0]]


def quat_to_yup(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) w-x-y-z rotations of the z-up world -> the same rotations in y-up axes (w-x-y-z).

    R_yup = P R P^T for the permutation P: the vector part permutes like a vector."""
    q = np.asarray(q_wxyz, np.float64)
    return q[..., [0, 2, 3, 1]]


@dataclasses.dataclass
class Track:
    """A pose track at the output frame rate, z-up world, metres, w-x-y-z quaternions.

    times_s (N,), root_pos_m (N, 3), root_quat (N, 4), joint_quats (N, 16, 4) local rotations,
    body_pos_m (N, 17, 3) and body_quat (N, 17, 4) world poses, landmarks_m (N, 22, 3).
    """

    source: str
    fps: float
    times_s: np.ndarray
    root_pos_m: np.ndarray
    root_quat: np.ndarray
    joint_quats: np.ndarray
    body_pos_m: np.ndarray
    body_quat: np.ndarray
    landmarks_m: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def qpos(self) -> np.ndarray:
        """(N, 71) MuJoCo qpos (free root + 16 ball joints)."""
        return np.concatenate([self.root_pos_m, self.root_quat, self.joint_quats.reshape(-1, 64)], -1)


def check_fps(fps: float | str | None, field: str = "fps") -> float | None:
    if fps is None:
        return None
    try:
        f = float(fps)
    except (TypeError, ValueError):
        raise InputError(None, f"frame rate must be a number, found {fps!r}.", "pass e.g. --fps 30.", field) from None
    if not np.isfinite(f) or f <= 0 or f > 10000:
        raise InputError(None, f"frame rate must be between 0 and 10000 frames/s, found {fps!r}.",
                         "pass a positive frame rate such as --fps 30, or leave it out to keep the video's.", field)
    return f


def output_times(n_video_frames: int, video_fps: float, fps: float | None) -> np.ndarray:
    """Output frame times (s): the video's frames, or a new grid over the same duration."""
    if fps is None or abs(fps - video_fps) < 1e-9 * video_fps:
        return np.arange(n_video_frames) / video_fps
    duration = (n_video_frames - 1) / video_fps
    n = int(np.floor(duration * fps + 1e-9)) + 1
    return np.arange(n) / fps


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation of unit quaternions (..., 4) with weights u (...)."""
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    d = np.sum(q0 * q1, -1)
    q1 = np.where((d < 0)[..., None], -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(th)
    small = s < 1e-8  # nearly equal rotations: lerp is exact to rounding
    s_safe = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * th) / s_safe)
    w1 = np.where(small, u, np.sin(u * th) / s_safe)
    out = w0[..., None] * q0 + w1[..., None] * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def resample_qpos(qpos: np.ndarray, video_fps: float, times_s: np.ndarray) -> np.ndarray:
    """(T, 71) poses at the video frames -> (N, 71) at times_s: linear root position, slerp rotations."""
    T = qpos.shape[0]
    x = np.clip(times_s * video_fps, 0.0, T - 1)
    i0 = np.minimum(np.floor(x).astype(int), max(T - 2, 0))
    i1 = np.minimum(i0 + 1, T - 1)
    u = x - i0
    if T == 1:
        return np.repeat(qpos, len(times_s), 0)
    pos = qpos[i0, :3] * (1 - u)[:, None] + qpos[i1, :3] * u[:, None]
    quats0 = qpos[i0, 3:].reshape(-1, 17, 4)
    quats1 = qpos[i1, 3:].reshape(-1, 17, 4)
    quats = slerp(quats0, quats1, np.repeat(u[:, None], 17, 1))
    return np.concatenate([pos, quats.reshape(-1, 68)], -1)


def sample_track(result: ReconstructionResult, source: str = "physics", fps: float | None = None) -> Track:
    """The result's physics or kinematic track at the video fps (fps None) or resampled to fps."""
    if source not in ("physics", "kinematics"):
        raise InputError(None, f"source must be 'physics' or 'kinematics', found {source!r}.",
                         "pass --source physics (the simulated motion) or --source kinematics.", "source")
    fps = check_fps(fps)
    qpos = np.asarray(result.qpos_frames if source == "physics" else result.kin_qpos_frames, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 71 or qpos.shape[0] < 1:
        raise InputError(None, f"the {source} track has shape {qpos.shape}, expected (T, 71).",
                         "re-run `diffphy reconstruct` to write a complete result.", "qpos_frames")
    if not np.all(np.isfinite(qpos)):
        raise InputError(None, f"the {source} track contains NaN poses.",
                         "re-run `diffphy reconstruct`, or export the other source.", "qpos_frames")
    times = output_times(qpos.shape[0], float(result.fps), fps)
    resampled = fps is not None and abs(fps - float(result.fps)) > 1e-9 * float(result.fps)
    if resampled:
        qpos = resample_qpos(qpos, float(result.fps), times)
    out_fps = fps if resampled else float(result.fps)
    q = qpos[:, 3:].reshape(-1, 17, 4)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = quat.continuous(q)  # no sign flips between frames: LINEAR/slerp in players stays short-arc
    root_pos, root_quat, joint_quats = qpos[:, :3], q[:, 0], q[:, 1:]
    bpos, bquat, lm = body_mod.forward_kinematics(result.body, root_pos, root_quat, joint_quats)
    return Track(source=source, fps=out_fps, times_s=times, root_pos_m=root_pos, root_quat=root_quat,
                 joint_quats=joint_quats, body_pos_m=np.asarray(bpos), body_quat=np.asarray(bquat),
                 landmarks_m=np.asarray(lm))


def has_kinetics(result: ReconstructionResult) -> bool:
    tau = np.asarray(result.joint_torques_nm)
    return tau.ndim == 2 and tau.shape[0] > 0 and float(result.sim_dt_s) > 0


def step_windows(n_steps: int, sim_dt_s: float, times_s: np.ndarray, fps: float) -> list[np.ndarray]:
    """Simulation steps averaged into each output frame: those starting in [t - h, t + h), h = 1/(2 fps).

    A box average over one frame period keeps the impulse of short contact spikes that picking the
    nearest step would miss or exaggerate."""
    starts = np.arange(n_steps) * sim_dt_s
    h = 0.5 / fps
    out = []
    for t in times_s:
        idx = np.flatnonzero((starts >= t - h - 1e-12) & (starts < t + h - 1e-12))
        if idx.size == 0 and n_steps and t <= n_steps * sim_dt_s + 1e-12:
            # frame rate above the simulation rate: the step that covers t
            idx = np.array([int(np.clip(np.floor(t / sim_dt_s + 1e-9), 0, n_steps - 1))])
        out.append(idx)  # empty past the simulated span (a cancelled run): no kinetics there
    return out


@dataclasses.dataclass
class FrameKinetics:
    """Kinetics averaged onto output frames (z-up world, SI units).

    joint_torques_nm (N, 48): per ball-joint DoF (3 per joint, JOINTS order, child-body axes);
    contact_force_n (N, C, 3) world frame; contact_cop_m (N, C, 3), NaN in frames without contact.
    Frames past the simulated steps (a cancelled run) are NaN throughout.
    """

    joint_torques_nm: np.ndarray
    contact_force_n: np.ndarray
    contact_cop_m: np.ndarray
    contact_groups: tuple[str, ...]


def frame_kinetics(result: ReconstructionResult, times_s: np.ndarray, fps: float) -> FrameKinetics:
    tau = np.asarray(result.joint_torques_nm, np.float64)
    f = np.asarray(result.contact_force_n, np.float64)
    cop = np.asarray(result.contact_cop_m, np.float64)
    S = tau.shape[0]
    if f.shape[0] != S or cop.shape != f.shape:
        raise InputError(None, f"kinetics arrays disagree: torques {tau.shape}, forces {f.shape}, CoP {cop.shape}.",
                         "re-run `diffphy reconstruct` to write a complete result.", "contact_force_n")
    wins = step_windows(S, float(result.sim_dt_s), times_s, fps)
    C = f.shape[1]
    tau_f = np.full((len(wins), tau.shape[1]), np.nan)
    f_f = np.full((len(wins), C, 3), np.nan)
    cop_f = np.full((len(wins), C, 3), np.nan)
    for i, w in enumerate(wins):
        if w.size == 0:
            continue
        tau_f[i] = tau[w].mean(0)
        f_f[i] = f[w].mean(0)
        # CoP of the window: average of the steps' CoPs weighted by their normal (vertical) force
        fz = np.clip(f[w, :, 2], 0.0, None)
        ok = np.isfinite(cop[w]).all(-1) & (fz > 0)
        wz = np.where(ok, fz, 0.0)
        tot = wz.sum(0)
        num = np.einsum("sc,scd->cd", wz, np.where(ok[..., None], cop[w], 0.0))
        has = tot > 0
        cop_f[i, has] = num[has] / tot[has, None]
    return FrameKinetics(tau_f, f_f, cop_f, tuple(result.contact_groups))
