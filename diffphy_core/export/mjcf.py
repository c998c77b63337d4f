"""MJCF + trajectory export: the personalised body (body.body_spec), the ground plane and the scene
boxes as static geoms, written by MjSpec.to_xml(); the track beside it as `<name>_qpos.npz`.

Axes and units are MuJoCo's and ours: z up, ground at z = 0, metres, radians, quaternions w-x-y-z.
The qpos layout is the model's own (free root: position 3 + quaternion 4, then 16 ball joints of
4 each, in `joint_names` order), so `data.qpos[:] = qpos[i]; mj_kinematics` replays frame i.
The model's keyframe `frame0` holds the first frame, so `python -m mujoco.viewer` opens on it.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import body as body_mod
from .. import skeleton
from ..sim import world_contact
from .frames import sample_track

if TYPE_CHECKING:
    import mujoco

    from ..result import ReconstructionResult

GROUND_HALF_SIZE_M = 50.0


def scene_spec(result: ReconstructionResult) -> mujoco.MjSpec:
    """MjSpec of body + ground + boxes (static geoms that collide with the body's capsules)."""
    import mujoco

    spec = body_mod.body_spec(result.body, friction=float(result.scene.friction))
    spec.modelname = "diffphy_scene"
    contact = world_contact(result.scene.friction)  # the simulation's friction and torsion
    spec.worldbody.add_light(name="sun", pos=[0.0, 0.0, 5.0], dir=[0.0, 0.0, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    # body capsules have contype 1, conaffinity 0: static geoms take conaffinity 1 so they collide
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE,
                            size=[GROUND_HALF_SIZE_M, GROUND_HALF_SIZE_M, 0.1], contype=0, conaffinity=1,
                            rgba=[0.55, 0.57, 0.6, 1.0], **contact)
    for k, box in enumerate(result.scene.boxes):
        q = np.asarray(box.quat_wxyz, float)
        spec.worldbody.add_geom(name=f"box_{k}_{box.name}", type=mujoco.mjtGeom.mjGEOM_BOX,
                                pos=[float(v) for v in box.center_m], quat=(q / np.linalg.norm(q)).tolist(),
                                size=[float(v) for v in box.half_size_m], contype=0, conaffinity=1,
                                rgba=[0.35, 0.5, 0.8, 1.0], **contact)
    return spec


def qpos_path_for(path_xml: Path) -> Path:
    return path_xml.with_name(path_xml.stem + "_qpos.npz")


def export_mjcf(result: ReconstructionResult, path: Path | str, source: str = "physics", fps: float | None = None) -> list[Path]:
    """Write `path` (.xml) and `<stem>_qpos.npz` beside it. Returns [xml, npz]."""
    import mujoco

    path = Path(path)
    tr = sample_track(result, source, fps)
    spec = scene_spec(result)
    spec.add_key(name="frame0", qpos=tr.qpos[0].tolist())
    model = spec.compile()  # fails here, not in the user's viewer, if the spec is inconsistent
    xml = spec.to_xml()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(xml)
    joint_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    qp = qpos_path_for(path)
    np.savez_compressed(
        qp, qpos=tr.qpos, times_s=tr.times_s, fps=np.float64(tr.fps), source=np.str_(tr.source),
        joint_names=np.asarray(joint_names, dtype=str), joint_qpos_adr=np.asarray(model.jnt_qposadr, np.int64),
        landmark_names=np.asarray(skeleton.LANDMARKS, dtype=str), landmarks_m=tr.landmarks_m,
        model_file=np.str_(path.name))
    return [path, qp]
