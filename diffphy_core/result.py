"""ReconstructionResult: what `diffphy reconstruct` writes (result.npz) and exporters/metrics read.

qpos layout (MuJoCo's): [root position (3, m, world), root quaternion (4, wxyz), 16 joint
quaternions (64, wxyz, JOINTS order)] = 71 numbers per pose.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from .body import BodyShape
from .errors import DiffPhyError, InputError, NumericalError
from .scene import Scene
from .skeleton import split_qpos

NQ = 7 + 4 * 16


@dataclasses.dataclass
class ReconstructionResult:
    fps: float  # video frames per second
    sim_dt_s: float  # simulation step, seconds
    body: BodyShape
    scene: Scene
    intrinsics: np.ndarray  # (4,) fx fy cx cy px
    image_size: tuple[int, int]
    kin_qpos_frames: np.ndarray  # (T, 71) kinematic (retargeted) pose per video frame
    qpos_frames: np.ndarray  # (T, 71) simulated pose per video frame
    qpos_steps: np.ndarray  # (S, 71) simulated pose per simulation step
    qvel_steps: np.ndarray  # (S, 54)
    landmarks_world: np.ndarray  # (T, 22, 3) simulated landmarks, m
    kin_landmarks_world: np.ndarray  # (T, 22, 3) kinematic landmarks, m
    joint_torques_nm: np.ndarray  # (S, 48) PD motor torques (kp term + kd damping), N m
    contact_force_n: np.ndarray  # (S, C, 3) world-frame contact force per contact group, N
    contact_cop_m: np.ndarray  # (S, C, 3) centre of pressure per group (NaN when no contact), m
    contact_groups: tuple[str, ...]  # names of the C groups, e.g. ("l_foot", "r_foot", "body", "box:chair")
    loss_history: np.ndarray  # (N,) best loss after each optimiser iteration, summed over windows
    bad_frames: np.ndarray  # (T,) bool
    settings: dict = dataclasses.field(default_factory=dict)
    # (S, 16, 3) PD targets (rotation vectors, rad, joint frames) of each simulation step: with
    # qpos_steps / qvel_steps a window replays step by step in MuJoCo C (sim.pd_torque); empty in
    # results written before they were stored
    pd_targets_steps: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 16, 3)))

    @property
    def n_frames(self) -> int:
        return int(self.qpos_frames.shape[0])

    def save(self, path: Path | str) -> None:
        path = Path(path)
        d = {k: getattr(self, k) for k in (
            "kin_qpos_frames", "qpos_frames", "qpos_steps", "qvel_steps", "landmarks_world",
            "kin_landmarks_world", "joint_torques_nm", "contact_force_n", "contact_cop_m",
            "loss_history", "bad_frames", "intrinsics", "pd_targets_steps")}
        if not np.all(np.isfinite(self.qpos_frames)):
            raise NumericalError(f"refusing to save {path}: the result holds NaN/inf poses")
        tmp = path.with_name(path.name + ".tmp.npz")
        try:
            np.savez_compressed(
                tmp, fps=np.float64(self.fps), sim_dt_s=np.float64(self.sim_dt_s),
                image_size=np.asarray(self.image_size, np.int64), body_json=np.str_(self.body.to_json()),
                scene_json=np.str_(self.scene.to_json()), contact_groups=np.asarray(self.contact_groups, dtype=str),
                settings_json=np.str_(json.dumps(self.settings)), **d)
            os.replace(tmp, path)
        except OSError as e:
            tmp.unlink(missing_ok=True)  # a half-written file must not be mistaken for a result
            raise DiffPhyError(f"could not write {path}: {e.strerror or e}. Free some space or pick another "
                               "--out folder; the previous file there is unchanged.") from None

    @staticmethod
    def load(path: Path | str) -> "ReconstructionResult":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                r = {k: z[k] for k in z.files}
        except Exception as e:
            raise InputError(path, f"is not a readable result .npz ({type(e).__name__}: {e}).",
                             "pass the result.npz written by `diffphy reconstruct`.") from None
        need = ["qpos_frames", "body_json", "scene_json", "fps"]
        miss = [k for k in need if k not in r]
        if miss:
            raise InputError(path, f"is not a reconstruction result (missing {miss}).",
                             "pass the result.npz written by `diffphy reconstruct`.", miss[0])
        return ReconstructionResult(
            fps=float(r["fps"]), sim_dt_s=float(r["sim_dt_s"]), body=BodyShape.from_json(str(r["body_json"])),
            scene=Scene.from_json(str(r["scene_json"])), intrinsics=r["intrinsics"],
            image_size=tuple(int(v) for v in r["image_size"]), kin_qpos_frames=r["kin_qpos_frames"],
            qpos_frames=r["qpos_frames"], qpos_steps=r["qpos_steps"], qvel_steps=r["qvel_steps"],
            landmarks_world=r["landmarks_world"], kin_landmarks_world=r["kin_landmarks_world"],
            joint_torques_nm=r["joint_torques_nm"], contact_force_n=r["contact_force_n"],
            contact_cop_m=r["contact_cop_m"], contact_groups=tuple(str(s) for s in r["contact_groups"]),
            loss_history=r["loss_history"], bad_frames=r["bad_frames"].astype(bool),
            settings=json.loads(str(r["settings_json"])),
            pd_targets_steps=r.get("pd_targets_steps", np.zeros((0, 16, 3))))

    def track(self, source: str = "physics") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(root_pos (T,3), root_quat (T,4), joint_quats (T,16,4), landmarks (T,22,3)) of a source."""
        if source not in ("physics", "kinematics"):
            raise ValueError(f"source must be 'physics' or 'kinematics', not {source!r}")
        q = self.qpos_frames if source == "physics" else self.kin_qpos_frames
        lm = self.landmarks_world if source == "physics" else self.kin_landmarks_world
        return (*split_qpos(q), lm)
