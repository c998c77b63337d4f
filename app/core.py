"""The studio's bridge to diffphy_core: every number the studio shows comes from a core call here.

Nothing in this module draws or touches viser; it turns a Session into display arrays.
"""
from __future__ import annotations

import numpy as np

from diffphy_core import body as body_mod
from diffphy_core import camera, metrics, quat
from diffphy_core.session import Session

from .state import Tracks


def body_for(session: Session, est) -> body_mod.BodyShape:
    return body_mod.body_from_estimates(est, session.edits.height_m, session.edits.mass_kg)


def build_tracks(session: Session) -> Tracks:
    """Estimates -> personalised body -> kinematic world track (pipeline.prepare), plus the
    physics track of the project's saved result when it matches the clip."""
    from diffphy_core import pipeline

    est = session.load_estimates()
    shape = body_for(session, est)
    user_ground = session.edits.world_from_camera is not None
    setup = pipeline.prepare(est, scene=session.scene() if user_ground else None, body=shape)
    estimated = np.asarray(setup.scene.world_from_camera, np.float64)
    tr = Tracks(est=est, body=setup.body, world_from_camera=estimated, estimated_world_from_camera=estimated,
                kin_qpos=np.asarray(setup.kin_qpos_frames), kin_landmarks=np.asarray(setup.kin_landmarks_world))
    res = session.load_result()
    if res is not None and res.n_frames == tr.n_frames:
        tr = with_physics(tr, res.qpos_frames, res.landmarks_world, res)
    return tr


def with_physics(tr: Tracks, qpos, landmarks, result=None) -> Tracks:
    import dataclasses

    return dataclasses.replace(tr, phys_qpos=np.asarray(qpos), phys_landmarks=np.asarray(landmarks),
                               result=result if result is not None else tr.result)


def rebase(tr: Tracks, world_from_camera) -> Tracks:
    """Express the tracks under another ground (camera -> world transform) without re-solving IK:
    the camera-frame motion is unchanged, so every world pose moves by new ∘ old⁻¹."""
    import dataclasses

    new = np.asarray(world_from_camera, np.float64)
    delta = new @ camera.invert_transform(tr.world_from_camera)
    q_delta = quat.from_matrix(delta[:3, :3])

    def move(qpos, lm):
        if qpos is None:
            return None, None
        q = np.array(qpos, np.float64)
        q[:, :3] = camera.transform_points(delta, q[:, :3])
        q[:, 3:7] = quat.normalize(quat.mul(np.broadcast_to(q_delta, q[:, 3:7].shape), q[:, 3:7]))
        return q, camera.transform_points(delta, np.asarray(lm))

    kq, kl = move(tr.kin_qpos, tr.kin_landmarks)
    pq, pl = move(tr.phys_qpos, tr.phys_landmarks)
    return dataclasses.replace(tr, world_from_camera=new, kin_qpos=kq, kin_landmarks=kl,
                               phys_qpos=pq, phys_landmarks=pl)


def body_poses(shape, qpos_frame):
    """(17, 3) positions and (17, 4) orientations of the bodies for one (71,) pose."""
    q = np.asarray(qpos_frame, np.float64)
    pos, rot, _ = body_mod.forward_kinematics(shape, q[:3], q[3:7], q[7:].reshape(16, 4))
    return np.asarray(pos), np.asarray(rot)


def landmarks_of(shape, qpos) -> np.ndarray:
    """(T, 22, 3) world landmarks (m) of (T, 71) poses."""
    q = np.asarray(qpos, np.float64)
    _, _, lm = body_mod.forward_kinematics(shape, q[:, :3], q[:, 3:7], q[:, 7:].reshape(-1, 16, 4))
    return np.asarray(lm)


def project_world(world_from_camera, intrinsics, points_world):
    """(..., 2) pixels of world points (m) seen by the clip's camera."""
    cam = camera.transform_points(camera.invert_transform(np.asarray(world_from_camera)), np.asarray(points_world))
    return camera.project(cam, np.asarray(intrinsics))


def per_frame_2d_error_px(tr: Tracks, bad: np.ndarray) -> np.ndarray:
    """(T,) mean pixel error of the reprojected simulated landmarks per frame (NaN where none)."""
    if tr.phys_landmarks is None:
        return np.full(tr.n_frames, np.nan)
    _, lm2, c2 = tr.est.landmarks()
    c2 = np.where(bad[:, None], 0.0, c2)
    px = project_world(tr.world_from_camera, tr.est.intrinsics, tr.phys_landmarks)
    out = [metrics.mpjpe_2d(px[t:t + 1], lm2[t:t + 1], c2[t:t + 1]) for t in range(tr.n_frames)]
    return np.array([np.nan if v is None else v for v in out])


def skate_flags(shape, qpos) -> np.ndarray:
    """(T,) bool: a foot skates between frame t and t+1 (metrics' definition); last frame False."""
    feet = metrics.foot_points(shape, np.asarray(qpos))
    flags = [bool(metrics.foot_skate_pct(feet[t:t + 2])) for t in range(len(feet) - 1)]
    return np.array(flags + [False])


def foot_paths(tr: Tracks, landmarks) -> np.ndarray:
    """(2, T, 3) world paths of the left and right ankle landmarks (m)."""
    from diffphy_core import skeleton

    idx = [skeleton.LANDMARKS.index("l_ankle"), skeleton.LANDMARKS.index("r_ankle")]
    return np.transpose(np.asarray(landmarks)[:, idx], (1, 0, 2))


def contacts_at(result, frame: int, fps: float) -> np.ndarray:
    """(N, 3) centres of pressure (m, world) of the contact groups touching at a video frame."""
    if result is None or result.contact_cop_m.size == 0:
        return np.zeros((0, 3))
    step = int(np.clip(round(frame / fps / result.sim_dt_s), 0, result.contact_cop_m.shape[0] - 1))
    cop = np.asarray(result.contact_cop_m[step])
    return cop[np.isfinite(cop).all(-1)]


def metrics_report(result, est) -> dict:
    return metrics.report(result, est)
