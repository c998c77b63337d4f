"""The reconstruction pipeline: estimates -> body, ground, kinematic track -> optimisation -> result.

    setup = prepare(est)                # body, ground, retargeted kinematic qpos (fast, no physics)
    result = reconstruct(est, setup=setup, settings=Settings(), progress=cb, cancel=flag)
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import body as body_mod
from . import quat, retarget, skeleton
from .clip_setup import Setup
from .errors import InputError, NumericalError
from .estimates import KinematicEstimates
from .optimize import Checkpoint, Progress, Settings, optimize, plan_windows, run_fingerprint
from .result import ReconstructionResult
from .scene import Scene

if TYPE_CHECKING:
    from pathlib import Path

    from .optimize import WindowObjective


def lowest_surface_z(shape: body_mod.BodyShape, qpos: np.ndarray) -> np.ndarray:
    """(T,) height (m) of the lowest capsule surface point of each pose (T, 71)."""
    from .metrics import surface_low_points

    return surface_low_points(shape, qpos)[0][..., 2].min(axis=(1, 2))


def _frame_distance(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Mean rotation angle (rad) between the 17 rotations (root + joints) of two pose arrays (..., 71)."""
    ra = qa[..., 3:].reshape(qa.shape[:-1] + (17, 4))
    rb = qb[..., 3:].reshape(qb.shape[:-1] + (17, 4))
    return quat.geodesic(ra, rb).mean(-1)


def clean_kinematics(qpos: np.ndarray, jump_rad: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Replace single-frame pose outliers by interpolating their neighbours.

    Estimators swap left and right limbs or flip the body for a frame; IK then turns the pelvis by
    up to 180 degrees and back, which no physical body can follow. A frame is an outlier when it is
    far (mean rotation > jump_rad) from both neighbours while they are close to each other.
    Returns (cleaned qpos (T, 71), outlier mask (T,)).
    """
    q = qpos.copy()
    T = q.shape[0]
    bad = np.zeros(T, bool)
    if T >= 3:
        d_prev = _frame_distance(q[1:-1], q[:-2])
        d_next = _frame_distance(q[1:-1], q[2:])
        d_skip = _frame_distance(q[:-2], q[2:])
        bad[1:-1] = (d_prev > jump_rad) & (d_next > jump_rad) & (d_skip < 0.5 * np.minimum(d_prev, d_next))
    good = np.flatnonzero(~bad)
    for t in np.flatnonzero(bad):
        a, b = good[good < t].max(), good[good > t].min()
        w = (t - a) / (b - a)
        q[t, :3] = (1 - w) * q[a, :3] + w * q[b, :3]
        ra, rb = q[a, 3:].reshape(17, 4), q[b, 3:].reshape(17, 4)
        rb = rb * np.where(np.sum(ra * rb, -1, keepdims=True) < 0, -1.0, 1.0)
        q[t, 3:] = quat.normalize(quat.mul(ra, quat.exp(w * quat.log(quat.mul(quat.conj(ra), rb))))).reshape(-1)
    return q, bad


#: span (s) of the least-squares line whose slope is the root's linear velocity at each frame
ROOT_VELOCITY_SPAN_S = 0.2


def smoothed_qvel(qpos: np.ndarray, fps: float, sigma_frames: float = 1.5) -> np.ndarray:
    """Velocities (T, 54): the initial state's velocity should not inherit the estimator's
    per-frame jitter (12 mm at 30 fps is 0.4 m/s of noise). Rotations: finite differences,
    low-passed over frames. Root position (m/s): the slope of a least-squares line through the
    root over ROOT_VELOCITY_SPAN_S around the frame, one-sided at the clip's ends. A video clip's
    first frames can jump (Pose2Sim cam02: 8 cm in two frames at 60 fps, then 1 cm a frame), and
    a one-frame difference there started the body at 2.9 m/s instead of 0.7. Only the root's
    position gets the line: fits of rotations over a span undo the cancellation of the pelvis's
    and the hips' frame-to-frame turns in a retargeted track (docs/method.md, Optimisation)."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import savgol_filter

    v = retarget.finite_difference_qvel(qpos, 1.0 / fps)
    T = qpos.shape[0]
    if T <= 2:
        return v
    v = gaussian_filter1d(v, sigma_frames, axis=0, mode="nearest")
    span = min(int(round(ROOT_VELOCITY_SPAN_S * fps)) | 1, T if T % 2 else T - 1)  # odd, <= T
    if span >= 3:
        # a degree-1 Savitzky-Golay derivative is the local line's slope; "interp" fits the end
        # frames with the line through the first / last `span` frames
        v[:, :3] = savgol_filter(qpos[:, :3], span, 1, deriv=1, delta=1.0 / fps, axis=0, mode="interp")
    return v


def calibrate_body(shape: body_mod.BodyShape, qpos_cam: np.ndarray, lm3: np.ndarray, w: np.ndarray,
                   convention: str, rounds: int = 2) -> tuple[body_mod.BodyShape, np.ndarray]:
    """Fit where this clip's estimator puts the non-joint landmarks and the shoulders and hips, and
    solve the poses again: each estimator and mocap skeleton places "spine", "thorax", the head
    points and the hip and shoulder widths differently, and on clean CMU mocap the uncalibrated
    body fits the joints only to 38 mm (4.6 mm calibrated). Returns (shape, qpos_cam (T, 71))."""
    pairs = retarget.CALIBRATED_JOINT_PAIRS
    if convention in retarget.NON_ANATOMICAL_HIPS:
        pairs = tuple(p for p in pairs if p[0] != "l_hip")
    for _ in range(rounds):
        shape = retarget.calibrate_landmarks(shape, qpos_cam, lm3, w)
        shape = retarget.calibrate_joint_offsets(shape, qpos_cam, lm3, w, pairs=pairs)
        qpos_cam = retarget.solve_ik(shape, lm3, w, init_qpos=qpos_cam)
    return shape, qpos_cam


def placed_body(shape: body_mod.BodyShape, qpos_cam: np.ndarray, keypoints_px: np.ndarray, weights: np.ndarray,
                intrinsics: np.ndarray, fps: float) -> np.ndarray:
    """qpos_cam (T, 71) with each frame's root moved to where the body's own landmarks project onto
    the 2D keypoints (T, 22, 2) px, weights (T, 22) (placement.corrections_m: depth smoothed over
    0.6 s). The estimator's 3D has a size of its own, frame by frame (MediaPipe's torso shrinks by
    12 % for half a second on Pose2Sim cam02), and the joints were placed by that size; the body
    has one fixed size, and the simulation's 2D loss pulls it along the camera ray to where that
    size fits the keypoints, away from a kinematic root placed otherwise (docs/method.md, Placement)."""
    from . import placement

    _, _, lm = body_mod.forward_kinematics(shape, *skeleton.split_qpos(qpos_cam))
    corr = np.nan_to_num(placement.corrections_m(lm, keypoints_px, weights, intrinsics, float(fps)))
    if np.abs(corr).max(initial=0.0) < placement.NO_CORRECTION_M:
        return qpos_cam
    out = np.array(qpos_cam, np.float64, copy=True)
    out[:, :3] += corr
    return out


def prepare(est: KinematicEstimates, scene: Scene | None = None, body: body_mod.BodyShape | None = None,
            bad_frames: np.ndarray | None = None, calibrate: bool = True,
            temporal_filter: str = "savgol", placement: str = "keypoints",
            video: Path | str | None = None) -> Setup:
    """Personalise the body, retarget the 3D estimate, estimate the ground (unless a scene is given)
    and express the kinematic track in the world frame. calibrate: fit the body's landmarks, hip and
    shoulder placement to the clip (`calibrate_body`); setup.body is then that fitted body.
    temporal_filter: how the estimates' 3D joints and 2D keypoints are smoothed over time first
    (filtering.filter_estimates: "savgol", "one_euro", or "none" for input that is already smooth).
    placement: "keypoints" moves the 3D joints to where the 2D keypoints put them (placement.py),
    before the filter, and after retargeting the body to where its own landmarks project onto them
    (`placed_body`); "estimator" keeps the estimator's translation (Settings.placement).
    video: the clip's video (a fixed camera, the estimates' intrinsics); where its straight lines
    show the scene's vertical (image_vertical), the estimated ground is perpendicular to it and
    eq. 1 places its height; without one, or without such lines, the feet decide its tilt."""
    from . import filtering, ground, plausibility, side_swaps
    from .placement import placed

    est = plausibility.screened(est)  # refuses implausible estimates before any compute; marks jump frames bad
    est, swapped = side_swaps.unswapped(est)
    est = placed(est, placement)
    est = filtering.filter_estimates(est, temporal_filter)
    lm3, lm2, conf = est.landmarks()
    shape = body if body is not None else body_mod.body_from_estimates(est)
    w = np.where(np.isfinite(lm3).all(-1), np.maximum(conf, 0.05 * (conf > 0)), 0.0)
    qpos_cam = retarget.solve_ik(shape, lm3, w)
    if est.joint_rotations is not None:
        # the estimator's own joint rotations as a second starting pose; keep whichever fits better
        init = np.concatenate([qpos_cam[:, :7], est.joint_rotations.reshape(est.n_frames, -1)], 1)
        alt = retarget.solve_ik(shape, lm3, w, init_qpos=init)
        err_alt = np.nanmean(retarget.landmark_error_m(shape, alt, lm3, w), 1)
        better = err_alt < np.nanmean(retarget.landmark_error_m(shape, qpos_cam, lm3, w), 1)
        qpos_cam[better] = alt[better]
    if calibrate:
        shape, qpos_cam = calibrate_body(shape, qpos_cam, lm3, w, est.convention)
    if placement == "keypoints":
        w2 = np.where(np.isfinite(lm2).all(-1) & ~est.bad_mask()[:, None], conf, 0.0)
        qpos_cam = placed_body(shape, qpos_cam, lm2, w2, est.intrinsics, est.fps)
    ground_from, ground_note = "given", ""
    if scene is None:
        wfc = ground.estimate_ground(shape, qpos_cam, fps=est.fps)
        ground_from = "feet"
        if video is not None:
            from . import image_vertical

            vertical = image_vertical.vertical_from_video(video, est.intrinsics, ground.up_in_camera(wfc))
            if vertical is not None:
                wfc = ground.ground_with_normal(shape, qpos_cam, vertical.up_cam)
                ground_from, ground_note = "video", vertical.describe()
        scene = Scene(world_from_camera=sole_height_corrected(shape, qpos_cam, wfc))
    qpos = ground.qpos_to_world(qpos_cam, scene.world_from_camera)
    qpos, outliers = clean_kinematics(qpos)
    if not np.all(np.isfinite(qpos)):
        raise NumericalError("retargeting produced non-finite poses; check the 3D joints of the estimates")
    _, _, lm_w = body_mod.forward_kinematics(shape, *skeleton.split_qpos(qpos))
    qvel = smoothed_qvel(qpos, est.fps)
    if bad_frames is not None and np.shape(bad_frames) != (est.n_frames,):
        raise InputError(None, f"bad-frame mask has shape {np.shape(bad_frames)}, expected ({est.n_frames},).",
                         "mark frames of this clip only.", "bad_frames")
    bad = est.bad_mask() | outliers if bad_frames is None else (np.asarray(bad_frames, bool) | est.bad_mask() | outliers)
    return Setup(fps=est.fps, body=shape, scene=scene, intrinsics=np.asarray(est.intrinsics, np.float64),
                 image_size=tuple(est.image_size), kin_qpos_frames=qpos, kin_qvel_frames=qvel,
                 kin_landmarks_world=lm_w, keypoints_2d=lm2, confidence=np.where(bad[:, None], 0.0, conf),
                 bad_frames=bad, ground_from=ground_from, ground_note=ground_note, swapped_frames=swapped)


def ground_line(setup: Setup) -> str:
    """Where a prepared clip's ground tilt came from, in words (the CLI and the studio say it)."""
    if setup.ground_from == "video":
        return f"tilt from the video's vertical lines ({setup.ground_note}), height from the feet"
    if setup.ground_from == "feet":
        return "tilt and height from the feet's still contacts (no video, or no vertical lines found in it)"
    return "given"


#: percentile over frames of the lowest foot point that `sole_height_corrected` puts on the floor:
#: below the median, so that flight phases of a run or a jump (no foot down) do not count
SOLE_PERCENTILE = 25.0
#: the correction is only made when it is smaller than this (m): a larger one means no foot is ever down
SOLE_MAX_SHIFT_M = 0.10


def sole_height_corrected(shape: body_mod.BodyShape, qpos_cam: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """world_from_camera with the floor moved along its normal so that the feet's lowest surface
    points stand on it (SOLE_PERCENTILE of the per-frame lowest foot point at z = 0). Eq. 1 puts the
    plane through the middle of the k lowest surface points, so the soles of a standing foot sit
    below it (18 mm on clean Bandai walk): the simulated body, which cannot sink, then stands taller
    than the track it must follow."""
    from . import ground
    from .metrics import foot_points

    q = ground.qpos_to_world(qpos_cam, world_from_camera)
    low = foot_points(shape, q)[..., 2].min(axis=(1, 2))
    low = low[np.isfinite(low)]
    if low.size == 0:
        return world_from_camera
    shift = float(np.percentile(low, SOLE_PERCENTILE))
    if abs(shift) > SOLE_MAX_SHIFT_M:
        return world_from_camera
    out = np.array(world_from_camera, np.float64)
    out[2, 3] -= shift
    return out


def _settle_initial_height(setup: Setup) -> Setup:
    """Start the simulation slightly in contact (1 mm) if the first pose is near the ground: an
    initial state exactly touching, floating or sunk makes the first steps a drop or a kick."""
    z = lowest_surface_z(setup.body, setup.kin_qpos_frames[:1])[0]
    if abs(z) < 0.08:
        q = setup.kin_qpos_frames.copy()
        q[0, 2] -= z + 0.001
        return dataclasses.replace(setup, kin_qpos_frames=q)
    return setup


#: an output whose root jumps further than this (mm) at some step is not one simulation, and says so
CONTINUITY_WARN_MM = 1.0


def continuity_warning(result: ReconstructionResult) -> str:
    """One line about the largest jump of a result's stored steps (metrics.continuity_max_mm), or ""
    when it is CONTINUITY_WARN_MM or less: a jump is where soft joins re-anchored a window."""
    from .metrics import continuity_gaps_m

    gaps = continuity_gaps_m(result.qpos_steps, result.qvel_steps, result.sim_dt_s)
    if gaps.size == 0 or 1000.0 * gaps.max() <= CONTINUITY_WARN_MM:
        return ""
    k = int(np.argmax(gaps)) + 1
    gap = 1000.0 * float(gaps[k - 1])
    frame = k // max(1, int(result.settings.get("steps_per_frame", 1)))
    return (f"the motion is not one continuous simulation: the body jumps {gap:.0f} mm at frame {frame} "
            f"(continuity_max_mm; soft joins re-anchor windows). The default, --join continuous with "
            f"--mode sequential, has no jumps")


def reconstruct(est: KinematicEstimates, scene: Scene | None = None, body: body_mod.BodyShape | None = None,
                settings: Settings | None = None, progress: Callable[[Progress], None] | None = None,
                cancel: Callable[[], bool] | None = None, setup: Setup | None = None,
                bad_frames: np.ndarray | None = None, objective: WindowObjective | None = None,
                checkpoint_path: Path | str | None = None,
                resume: bool | str = False, video: Path | str | None = None) -> ReconstructionResult:
    """Physics-based reconstruction of a clip (settings: the default preset unless given). Cancel
    keeps the best motion so far.

    `objective` (optimize.WindowObjective) reuses a compiled loss for the same body, scene and
    settings; by default one is taken from the process-wide cache. checkpoint_path: after each
    finished window the run's state is written there (sequential mode); resume=True goes on from
    the checkpoint found there (if any) instead of starting from the first window, and refuses one
    of other inputs or settings; resume="if_matching" ignores such a checkpoint instead."""
    from pathlib import Path

    from . import sim

    if settings is None:
        from .optimize import settings_with

        settings = settings_with()  # the default preset, as the CLI and the studio use
    setup = setup or prepare(est, scene, body, bad_frames, placement=settings.placement, video=video)
    run_setup = _settle_initial_height(setup)
    # "auto" is sequential on every backend: only the sequential windows make one continuous
    # simulation; parallel mode (all windows batched, joined at a penalty) is explicit
    mode = "sequential" if settings.mode == "auto" else settings.mode
    if mode == "parallel":
        from .parallel import optimize_parallel

        out = optimize_parallel(run_setup, settings, progress, cancel)
    elif mode == "sequential":
        ckpt = None
        if resume and checkpoint_path is not None and Path(checkpoint_path).exists():
            ckpt = Checkpoint.load(checkpoint_path)
            if resume == "if_matching":  # the studio: a checkpoint of an edited project is stale, not an error
                plan = plan_windows(run_setup.n_frames, run_setup.fps, settings)
                if ckpt.fingerprint != run_fingerprint(run_setup, settings, plan):
                    ckpt = None
        on_window = (lambda c: c.save(checkpoint_path)) if checkpoint_path is not None else None
        out = optimize(run_setup, settings, progress, cancel, objective, resume=ckpt, on_window=on_window)
    else:
        raise InputError(None, f"unknown optimisation mode {settings.mode!r}.", "use auto, sequential or parallel.", "mode")
    qpos_frames = out.qpos_frames
    stopped = ""
    if out.nonfinite:
        if out.frames_done == 0:
            raise NumericalError("every simulation of the first window was non-finite; try a smaller sim step "
                                 "or check the estimates")
        stopped = (f"stopped at frame {out.frames_done - 1}: every simulation of the next window was "
                   "non-finite; the frames after it are the kinematic input")
    if not np.all(np.isfinite(qpos_frames)):
        raise NumericalError("the simulation produced non-finite poses in every attempt; try a smaller sim step")
    _, _, lm = body_mod.forward_kinematics(setup.body, *skeleton.split_qpos(qpos_frames))
    model = out.model
    tau, F, cop = sim.kinetics(model, setup.scene, out.qpos_steps, out.qvel_steps, out.targets_steps, out.options)
    plan = out.plan
    return ReconstructionResult(
        fps=setup.fps, sim_dt_s=plan.dt_s, body=setup.body, scene=setup.scene, intrinsics=setup.intrinsics,
        image_size=setup.image_size, kin_qpos_frames=setup.kin_qpos_frames, qpos_frames=qpos_frames,
        qpos_steps=out.qpos_steps, qvel_steps=out.qvel_steps, landmarks_world=lm,
        kin_landmarks_world=setup.kin_landmarks_world, joint_torques_nm=tau, contact_force_n=F, contact_cop_m=cop,
        contact_groups=sim.contact_groups(model, setup.scene), loss_history=out.loss_history,
        bad_frames=setup.bad_frames, pd_targets_steps=np.asarray(out.targets_steps),
        settings={**dataclasses.asdict(settings), "cancelled": out.cancelled, "frames_done": out.frames_done,
                  "stopped": stopped,
                  # soft joins: how far (mm) each window's start moved off its predecessor's state
                  "join_jumps_mm": [round(1e3 * float(j), 1) for j in out.join_jumps_m],
                  "guarded_windows": [int(w) for w in out.guarded_windows],
                  # the search's work: points evaluated and calls made for them (a batched call of
                  # several rows counts once; README, Speed)
                  "evaluations": int(out.evaluations), "objective_calls": int(out.objective_calls),
                  # where the time went, window by window (basin.window_work_line)
                  "window_work": [{"window": int(w), "seconds": round(float(s), 3), "calls": int(c)}
                                  for w, s, c in out.window_work],
                  # frames whose sides prepare exchanged back (side_swaps): metrics.report compares
                  # their 2D with the estimates' keypoints exchanged the same way
                  "swapped_frames": [] if setup.swapped_frames is None else np.flatnonzero(setup.swapped_frames).tolist(),
                  "steps_per_frame": plan.steps_per_frame, "window_frames": plan.frames,
                  "window_starts": plan.starts})
