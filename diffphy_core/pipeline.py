"""The reconstruction pipeline: estimates -> body, ground, kinematic track -> optimisation -> result.

    setup = prepare(est)                # body, ground, retargeted kinematic qpos (fast, no physics)
    result = reconstruct(est, setup=setup, settings=Settings(), progress=cb, cancel=flag)
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from . import body as body_mod
from . import retarget
from .errors import InputError, NumericalError
from .estimates import KinematicEstimates
from .optimize import Progress, Settings, optimize
from .result import ReconstructionResult
from .scene import Scene


@dataclasses.dataclass
class Setup:
    """Everything the optimiser needs, in the world frame (z up, metres)."""

    fps: float
    body: body_mod.BodyShape
    scene: Scene
    intrinsics: np.ndarray  # (4,) px
    image_size: tuple[int, int]
    kin_qpos_frames: np.ndarray  # (T, 71) retargeted kinematic poses, world
    kin_qvel_frames: np.ndarray  # (T, 54) their finite-difference velocities
    kin_landmarks_world: np.ndarray  # (T, 22, 3)
    keypoints_2d: np.ndarray  # (T, 22, 2) px, NaN where undetected
    confidence: np.ndarray  # (T, 22) in [0, 1]
    bad_frames: np.ndarray  # (T,) bool: excluded from L_i and L_j

    @property
    def n_frames(self) -> int:
        return int(self.kin_qpos_frames.shape[0])


def lowest_surface_z(shape: body_mod.BodyShape, qpos: np.ndarray) -> np.ndarray:
    """(T,) height (m) of the lowest capsule surface point of each pose (T, 71)."""
    bp, bq, _ = body_mod.forward_kinematics(shape, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:].reshape(-1, 16, 4))
    ends = body_mod.capsule_endpoints_world(shape, bp, bq)  # (T, G, 2, 3)
    return (ends[..., 2] - shape.capsule_radius_m[None, :, None]).min(axis=(1, 2))


def prepare(est: KinematicEstimates, scene: Scene | None = None, body: body_mod.BodyShape | None = None,
            bad_frames: np.ndarray | None = None) -> Setup:
    """Personalise the body, retarget the 3D estimate, estimate the ground (unless a scene is given)
    and express the kinematic track in the world frame."""
    from . import ground

    lm3, lm2, conf = est.landmarks()
    shape = body if body is not None else body_mod.body_from_estimates(est)
    w = np.where(np.isfinite(lm3).all(-1), np.maximum(conf, 0.05 * (conf > 0)), 0.0)
    qpos_cam = retarget.solve_ik(shape, lm3, w)
    if scene is None:
        scene = Scene(world_from_camera=ground.estimate_ground(shape, qpos_cam))
    qpos = ground.qpos_to_world(qpos_cam, scene.world_from_camera)
    if not np.all(np.isfinite(qpos)):
        raise NumericalError("retargeting produced non-finite poses; check the 3D joints of the estimates")
    _, _, lm_w = body_mod.forward_kinematics(shape, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:].reshape(-1, 16, 4))
    qvel = retarget.finite_difference_qvel(qpos, 1.0 / est.fps)
    bad = est.bad_mask() if bad_frames is None else (np.asarray(bad_frames, bool) | est.bad_mask())
    if bad.shape != (est.n_frames,):
        raise InputError(None, f"bad-frame mask has shape {bad.shape}, expected ({est.n_frames},).",
                         "mark frames of this clip only.", "bad_frames")
    return Setup(fps=est.fps, body=shape, scene=scene, intrinsics=np.asarray(est.intrinsics, np.float64),
                 image_size=tuple(est.image_size), kin_qpos_frames=qpos, kin_qvel_frames=qvel,
                 kin_landmarks_world=lm_w, keypoints_2d=lm2, confidence=np.where(bad[:, None], 0.0, conf),
                 bad_frames=bad)


def _settle_initial_height(setup: Setup) -> Setup:
    """Start the simulation slightly in contact (1 mm) if the first pose is near the ground: an
    initial state exactly touching, floating or sunk makes the first steps a drop or a kick."""
    z = lowest_surface_z(setup.body, setup.kin_qpos_frames[:1])[0]
    if abs(z) < 0.08:
        q = setup.kin_qpos_frames.copy()
        q[0, 2] -= z + 0.001
        return dataclasses.replace(setup, kin_qpos_frames=q)
    return setup


def reconstruct(est: KinematicEstimates, scene: Scene | None = None, body: body_mod.BodyShape | None = None,
                settings: Settings = Settings(), progress: Callable[[Progress], None] | None = None,
                cancel: Callable[[], bool] | None = None, setup: Setup | None = None,
                bad_frames: np.ndarray | None = None, objective=None) -> ReconstructionResult:
    """Physics-based reconstruction of a clip. Cancel keeps the best motion so far.

    `objective` (optimize.WindowObjective) reuses a compiled loss for the same body, scene and
    settings; by default one is taken from the process-wide cache."""
    from . import sim

    setup = setup or prepare(est, scene, body, bad_frames)
    run_setup = _settle_initial_height(setup)
    out = optimize(run_setup, settings, progress, cancel, objective)
    qpos_frames = out["qpos_frames"]
    if not np.all(np.isfinite(qpos_frames)):
        raise NumericalError("the simulation produced non-finite poses in every attempt; try a smaller sim step")
    _, _, lm = body_mod.forward_kinematics(setup.body, qpos_frames[:, :3], qpos_frames[:, 3:7],
                                           qpos_frames[:, 7:].reshape(-1, 16, 4))
    model = out["model"]
    tau, F, cop = sim.kinetics(model, setup.scene, out["qpos_steps"], out["qvel_steps"], out["targets_steps"],
                               out["options"])
    plan = out["plan"]
    return ReconstructionResult(
        fps=setup.fps, sim_dt_s=plan.dt_s, body=setup.body, scene=setup.scene, intrinsics=setup.intrinsics,
        image_size=setup.image_size, kin_qpos_frames=setup.kin_qpos_frames, qpos_frames=qpos_frames,
        qpos_steps=out["qpos_steps"], qvel_steps=out["qvel_steps"], landmarks_world=lm,
        kin_landmarks_world=setup.kin_landmarks_world, joint_torques_nm=tau, contact_force_n=F, contact_cop_m=cop,
        contact_groups=sim.contact_groups(model, setup.scene), loss_history=out["loss_history"],
        bad_frames=setup.bad_frames,
        settings={**dataclasses.asdict(settings), "cancelled": out["cancelled"], "frames_done": out["frames_done"],
                  "steps_per_frame": plan.steps_per_frame, "window_frames": plan.frames,
                  "window_starts": plan.starts})
