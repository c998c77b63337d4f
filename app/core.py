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


def placement_of(session: Session) -> str:
    """The project's placement setting (Settings.placement): how its 3D joints are placed."""
    from diffphy_core import optimize

    return optimize.settings_with(session.edits.settings).placement


def build_tracks(session: Session) -> Tracks:
    """Estimates -> personalised body -> kinematic world track (pipeline.prepare), its plausibility
    warnings and the clip's ground truth, plus the physics track of the project's saved result
    when it fits the clip."""
    from diffphy_core import pipeline, plausibility

    est = session.load_estimates()
    shape = body_for(session, est)
    user_ground = session.edits.world_from_camera is not None
    setup = pipeline.prepare(est, scene=session.scene() if user_ground else None, body=shape,
                             placement=placement_of(session), video=session.video_path)
    estimated = np.asarray(setup.scene.world_from_camera, np.float64)
    ref = session.load_reference()
    tr = Tracks(est=est, body=setup.body, world_from_camera=estimated, estimated_world_from_camera=estimated,
                placement=placement_of(session),
                kin_qpos=np.asarray(setup.kin_qpos_frames), kin_landmarks=np.asarray(setup.kin_landmarks_world),
                reference=ref if ref is not None and ref.n_frames == est.n_frames else None,
                warnings=tuple(plausibility.setup_warnings(est, setup, session.estimates_name)))
    res = session.load_result()
    if res is not None and fits(res, tr.n_frames):
        tr = with_result(tr, res)
    return tr


def result_start(result) -> int:
    """Clip frame of a result's first frame: results of a time-range run say where they start."""
    return int((result.settings or {}).get("first_frame", 0))


def fits(result, n_frames: int) -> bool:
    a = result_start(result)
    return 0 <= a and a + result.n_frames <= n_frames


def placed(n_frames: int, values, start: int) -> np.ndarray:
    """Values of frames start.. (n, ...) on the clip's timeline (n_frames, ...), NaN elsewhere: a
    time-range run has no physics outside its range (the view shows the kinematic body alone there)."""
    v = np.asarray(values, np.float64)
    if start == 0 and v.shape[0] == n_frames:
        return v
    out = np.full((n_frames,) + v.shape[1:], np.nan)
    out[start: start + v.shape[0]] = v[: max(0, n_frames - start)]
    return out


def with_physics(tr: Tracks, qpos, landmarks, result=None, start: int | None = None) -> Tracks:
    """The tracks with a physics track (frames start.. of the clip; start defaults to the result's)."""
    import dataclasses

    if start is None:
        start = result_start(result) if result is not None else tr.result_start
    return dataclasses.replace(tr, phys_qpos=placed(tr.n_frames, qpos, start),
                               phys_landmarks=placed(tr.n_frames, landmarks, start),
                               result=result if result is not None else tr.result,
                               result_start=start if result is not None else tr.result_start)


def with_result(tr: Tracks, result) -> Tracks:
    return with_physics(tr, result.qpos_frames, result.landmarks_world, result, result_start(result))


def without_physics(tr: Tracks) -> Tracks:
    import dataclasses

    return dataclasses.replace(tr, phys_qpos=None, phys_landmarks=None, result=None, result_start=0)


def result_inputs(tr: Tracks):
    """(estimates, reference) cut to the frames of the shown result, as metrics.report needs them."""
    a, n = tr.result_start, tr.result.n_frames
    ref = tr.reference.slice(a, a + n) if tr.reference is not None else None
    return tr.est.slice(a, a + n), ref


def box_under_feet(shape, qpos_frame, name: str):
    """A box whose top is the lowest foot point of one (71,) pose, centred under both feet and
    reaching down to the ground (z = 0); a 5 cm slab when the feet are at or below the ground."""
    from diffphy_core.errors import InputError
    from diffphy_core.scene import Box

    feet = metrics.foot_points(shape, np.asarray(qpos_frame, np.float64)[None])[0].reshape(-1, 3)
    feet = feet[np.isfinite(feet).all(-1)]
    if not len(feet):
        raise InputError(None, "this frame has no kinematic foot position.", "pick another frame.", "boxes")
    top = float(feet[:, 2].min())
    lo, hi = feet[:, :2].min(0), feet[:, :2].max(0)
    half_xy = np.maximum((hi - lo) / 2.0 + 0.1, 0.15)  # 10 cm margin around the feet
    half_z = max(top / 2.0, 0.025)
    centre = ((lo + hi) / 2.0).tolist() + [top - half_z]
    return Box(center_m=tuple(float(c) for c in centre), half_size_m=(float(half_xy[0]), float(half_xy[1]), half_z),
               name=name)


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
    out = np.full(tr.n_frames, np.nan)
    if tr.phys_landmarks is None:
        return out
    _, lm2, c2 = tr.est.landmarks()
    c2 = np.where(bad[:, None], 0.0, c2)
    px = project_world(tr.world_from_camera, tr.est.intrinsics, tr.phys_landmarks)
    for t in np.flatnonzero(np.isfinite(tr.phys_landmarks).all((1, 2))):
        v = metrics.mpjpe_2d(px[t:t + 1], lm2[t:t + 1], c2[t:t + 1])
        out[t] = np.nan if v is None else v
    return out


def skate_flags(shape, qpos) -> np.ndarray:
    """(T,) bool: a foot skates between frame t and t+1 (metrics' definition); last frame False,
    and so are frames without physics."""
    q = np.asarray(qpos)
    ok = np.isfinite(q).all(1)
    flags = np.zeros(len(q), bool)
    idx = np.flatnonzero(ok)
    if len(idx):
        feet = metrics.foot_points(shape, q[idx])
        for i in range(len(idx) - 1):
            if idx[i + 1] == idx[i] + 1:
                flags[idx[i]] = bool(metrics.foot_skate_pct(feet[i:i + 2]))
    return flags


def foot_paths(tr: Tracks, landmarks) -> np.ndarray:
    """(2, T, 3) world paths of the left and right ankle landmarks (m)."""
    from diffphy_core import skeleton

    idx = [skeleton.LANDMARKS.index("l_ankle"), skeleton.LANDMARKS.index("r_ankle")]
    return np.transpose(np.asarray(landmarks)[:, idx], (1, 0, 2))


def contacts_at(result, frame: int, fps: float, start: int = 0) -> np.ndarray:
    """(N, 3) centres of pressure (m, world) of the contact groups touching at a video frame of the
    clip (the result's frames begin at clip frame `start`)."""
    if result is None or result.contact_cop_m.size == 0 or not 0 <= frame - start < result.n_frames:
        return np.zeros((0, 3))
    step = int(np.clip(round((frame - start) / fps / result.sim_dt_s), 0, result.contact_cop_m.shape[0] - 1))
    cop = np.asarray(result.contact_cop_m[step])
    return cop[np.isfinite(cop).all(-1)]


def metrics_report(result, est, reference=None) -> dict:
    return metrics.report(result, est, reference)
