"""Analysis export: one .npz with the track, body parameters, camera and kinetics per output frame,
and `<stem>_frames.csv` with per-frame root position and ground-reaction forces.

World z up, metres, seconds, newtons, radians, quaternions w-x-y-z. Kinetics (physics source only)
are box-averaged from simulation steps onto output frames (see frames.step_windows); body-weight
normalised values divide forces by m·g (g = 9.81 m/s²) and torques by m (N·m/kg). `units_json` in
the npz names the unit and frame of every array.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import skeleton
from .frames import GRAVITY_M_S2, frame_kinetics, has_kinetics, sample_track

if TYPE_CHECKING:
    from ..result import ReconstructionResult

FORMAT_VERSION = 1
DOF_NAMES = tuple(f"{j}_{a}" for j in skeleton.JOINTS for a in "xyz")

UNITS = {
    "times_s": "s, from the first video frame",
    "root_translation_m": "m, pelvis position, world (z up)",
    "root_quat_wxyz": "pelvis orientation, world, w-x-y-z",
    "joint_quats_wxyz": "(N,16,4) local joint rotations (child relative to parent), JOINTS order, w-x-y-z",
    "qpos": "(N,71) MuJoCo qpos: root pos (3), root quat (4), 16 joint quats",
    "body_pos_m": "(N,17,3) m, world position of every body origin (joint centre), body_names order",
    "landmarks_m": "(N,22,3) m, world, landmark_names order",
    "height_m": "m", "mass_kg": "kg",
    "body_offsets_m": "(17,3) m, body origin in its parent's frame at rest",
    "segment_mass_kg": "(17,) kg, per body",
    "landmark_offsets_m": "(22,3) m, landmark in its body's frame",
    "world_from_camera": "(4,4) rigid transform, camera (OpenCV axes) -> world, m",
    "intrinsics_px": "fx fy cx cy, pixels",
    "joint_torques_nm": "(N,48) N·m, PD motor torque per ball-joint DoF (3 per joint, child-body axes)",
    "joint_torques_nm_per_kg": "(N,48) N·m/kg, joint_torques_nm / mass_kg",
    "contact_force_n": "(N,C,3) N, world frame, per contact group",
    "contact_force_bw": "(N,C,3) body weights, contact_force_n / (mass_kg · 9.81)",
    "contact_cop_m": "(N,C,3) m, world, centre of pressure per group, NaN without contact",
}


def _bad_frames(result, times_s: np.ndarray) -> np.ndarray:
    bad = np.asarray(result.bad_frames, bool)
    if bad.size == 0:
        return np.zeros(len(times_s), bool)
    idx = np.clip(np.rint(times_s * float(result.fps)).astype(int), 0, bad.size - 1)
    return bad[idx]


def _col(name: str) -> str:
    return name.replace(":", "_").replace(" ", "_")


def export_npz(result: ReconstructionResult, path: Path | str, source: str = "physics", fps: float | None = None) -> list[Path]:
    """Write `path` (.npz) and `<stem>_frames.csv`. Returns [npz, csv]."""
    path = Path(path)
    tr = sample_track(result, source, fps)
    shape = result.body
    mass = float(shape.mass_kg)
    weight_n = mass * GRAVITY_M_S2
    d = dict(
        format_version=np.int64(FORMAT_VERSION), source=np.str_(tr.source), fps=np.float64(tr.fps),
        times_s=tr.times_s, root_translation_m=tr.root_pos_m, root_quat_wxyz=tr.root_quat,
        joint_quats_wxyz=tr.joint_quats, qpos=tr.qpos, body_pos_m=tr.body_pos_m, landmarks_m=tr.landmarks_m,
        joint_names=np.asarray(skeleton.JOINTS, str), body_names=np.asarray(skeleton.BODIES, str),
        landmark_names=np.asarray(skeleton.LANDMARKS, str),
        height_m=np.float64(shape.height_m), mass_kg=np.float64(mass), body_offsets_m=shape.offsets_m,
        segment_mass_kg=shape.body_mass_kg, landmark_offsets_m=shape.landmark_offsets_m,
        capsule_body=shape.capsule_body, capsule_fromto_m=shape.capsule_fromto_m,
        capsule_radius_m=shape.capsule_radius_m,
        world_from_camera=np.asarray(result.scene.world_from_camera, np.float64),
        intrinsics_px=np.asarray(result.intrinsics, np.float64), image_size_px=np.asarray(result.image_size, np.int64),
        bad_frames=_bad_frames(result, tr.times_s), gravity_m_s2=np.float64(GRAVITY_M_S2),
    )
    kin = frame_kinetics(result, tr.times_s, tr.fps) if source == "physics" and has_kinetics(result) else None
    if kin is not None:
        d.update(
            dof_names=np.asarray(DOF_NAMES, str), joint_torques_nm=kin.joint_torques_nm,
            joint_torques_nm_per_kg=kin.joint_torques_nm / mass,
            contact_groups=np.asarray(kin.contact_groups, str), contact_force_n=kin.contact_force_n,
            contact_force_bw=kin.contact_force_n / weight_n, contact_cop_m=kin.contact_cop_m)
    d["units_json"] = np.str_(json.dumps({k: v for k, v in UNITS.items() if k in d}))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **d)
    csv_path = path.with_name(path.stem + "_frames.csv")
    _write_csv(csv_path, tr, d["bad_frames"], kin, weight_n)
    return [path, csv_path]


def _write_csv(path: Path, tr, bad: np.ndarray, kin, weight_n: float) -> None:
    """Per-frame table; empty cells where a value is undefined (CoP without contact)."""
    header = ["frame", "time_s", "bad_frame", "root_x_m", "root_y_m", "root_z_m"]
    if kin is not None:
        for g in kin.contact_groups:
            c = _col(g)
            header += [f"{c}_fx_n", f"{c}_fy_n", f"{c}_fz_n", f"{c}_fz_bw", f"{c}_cop_x_m", f"{c}_cop_y_m", f"{c}_cop_z_m"]
        header += ["total_fz_n", "total_fz_bw"]

    def fmt(v: float) -> str:
        return "" if not np.isfinite(v) else f"{v:.6g}"

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for i in range(tr.n_frames):
            row = [str(i), f"{tr.times_s[i]:.6f}", str(int(bad[i]))] + [f"{v:.6f}" for v in tr.root_pos_m[i]]
            if kin is not None:
                for k in range(len(kin.contact_groups)):
                    f = kin.contact_force_n[i, k]
                    row += [fmt(f[0]), fmt(f[1]), fmt(f[2]), fmt(f[2] / weight_n)] + [fmt(v) for v in kin.contact_cop_m[i, k]]
                fz = float(kin.contact_force_n[i, :, 2].sum())
                row += [fmt(fz), fmt(fz / weight_n)]
            w.writerow(row)
