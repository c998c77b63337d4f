"""Personalised capsule body: BodyShape from bone lengths + height/mass, de Leva masses,
forward kinematics (numpy/JAX), and the MuJoCo MjSpec of the body.

Units: metres, kilograms. Body frames at rest are aligned with the world (x fwd, y left, z up).
"""
from __future__ import annotations

import dataclasses
import json
from typing import TYPE_CHECKING

import numpy as np

from . import quat, skeleton
from .skeleton import BODIES, DEFAULT_OFFSETS_M

if TYPE_CHECKING:
    import jax
    import mujoco
    from jax.typing import ArrayLike

    from .estimates import KinematicEstimates

#: de Leva (1996) segment mass fractions (male adults), assigned to our bodies; they sum to 1.
DE_LEVA_MASS_FRACTION: dict[str, float] = {
    "pelvis": 0.1117,  # lower trunk
    "spine1": 0.0817, "spine2": 0.0816,  # middle trunk, split in two
    "spine3": 0.1596,  # upper trunk
    "neck": 0.0694,  # head + neck
    "l_shoulder": 0.0271, "l_elbow": 0.0162, "l_wrist": 0.0061,
    "r_shoulder": 0.0271, "r_elbow": 0.0162, "r_wrist": 0.0061,
    "l_hip": 0.1416, "l_knee": 0.0433, "l_ankle": 0.0137,
    "r_hip": 0.1416, "r_knee": 0.0433, "r_ankle": 0.0137,
}

#: capsules of the default 1.75 m body: body -> [(fromto (6,) in the body frame, radius)]
_FOOT = [((-0.04, -0.03, -0.06, -0.04, 0.03, -0.06), 0.025),  # heel, transverse
         ((-0.04, 0.025, -0.06, 0.15, 0.035, -0.06), 0.025),  # sole, one side
         ((-0.04, -0.025, -0.06, 0.15, -0.035, -0.06), 0.025)]  # sole, other side
DEFAULT_CAPSULES: dict[str, list[tuple[tuple[float, ...], float]]] = {
    "pelvis": [((0, -0.08, 0.05, 0, 0.08, 0.05), 0.09), ((-0.03, 0, 0.06, -0.03, 0, 0.10), 0.08)],
    "spine1": [((0, 0, 0.01, 0, 0, 0.10), 0.08)],
    "spine2": [((0, 0, 0.01, 0, 0, 0.10), 0.085)],
    "spine3": [((0, -0.07, 0.07, 0, 0.07, 0.07), 0.09), ((0, 0, 0.0, 0, 0, 0.15), 0.07),
               ((0, 0.02, 0.17, 0, 0.16, 0.17), 0.04), ((0, -0.02, 0.17, 0, -0.16, 0.17), 0.04)],
    "neck": [((0, 0, 0.0, 0, 0, 0.07), 0.045), ((0.01, 0, 0.13, 0.01, 0, 0.17), 0.10)],
    "l_shoulder": [((0, 0, -0.02, 0, 0, -0.26), 0.045)], "r_shoulder": [((0, 0, -0.02, 0, 0, -0.26), 0.045)],
    "l_elbow": [((0, 0, -0.02, 0, 0, -0.22), 0.038)], "r_elbow": [((0, 0, -0.02, 0, 0, -0.22), 0.038)],
    "l_wrist": [((0, 0, -0.02, 0, 0, -0.12), 0.035)], "r_wrist": [((0, 0, -0.02, 0, 0, -0.12), 0.035)],
    "l_hip": [((0, 0, -0.02, 0, 0, -0.38), 0.07)], "r_hip": [((0, 0, -0.02, 0, 0, -0.38), 0.07)],
    "l_knee": [((0, 0, -0.02, 0, 0, -0.37), 0.05)], "r_knee": [((0, 0, -0.02, 0, 0, -0.37), 0.05)],
    "l_ankle": _FOOT, "r_ankle": _FOOT,
}

#: which length group scales each body's capsules and landmarks (offsets of child bodies too)
SEGMENT_OF_BODY = {
    "pelvis": "pelvis", "spine1": "torso", "spine2": "torso", "spine3": "torso", "neck": "head",
    "l_shoulder": "upper_arm", "r_shoulder": "upper_arm", "l_elbow": "forearm", "r_elbow": "forearm",
    "l_wrist": "hand", "r_wrist": "hand", "l_hip": "thigh", "r_hip": "thigh",
    "l_knee": "shin", "r_knee": "shin", "l_ankle": "foot", "r_ankle": "foot",
}
#: landmark pairs whose distance measures a segment (both sides averaged)
SEGMENT_BONES = {
    "thigh": [("l_hip", "l_knee"), ("r_hip", "r_knee")],
    "shin": [("l_knee", "l_ankle"), ("r_knee", "r_ankle")],
    "upper_arm": [("l_shoulder", "l_elbow"), ("r_shoulder", "r_elbow")],
    "forearm": [("l_elbow", "l_wrist"), ("r_elbow", "r_wrist")],
    "hip_width": [("l_hip", "r_hip")],
    "shoulder_width": [("l_shoulder", "r_shoulder")],
    "torso": [("pelvis", "thorax")],
    "foot": [("l_heel", "l_toe"), ("r_heel", "r_toe")],
}
SEGMENTS = ("pelvis", "torso", "head", "upper_arm", "forearm", "hand", "thigh", "shin", "foot",
            "hip_width", "shoulder_width")


def _child_segment(body: str) -> str:
    """Which segment length scales the offset from body's parent to body."""
    if body in ("l_hip", "r_hip"):
        return "hip_width"
    if body in ("l_shoulder", "r_shoulder"):
        return "shoulder_width"
    parent = skeleton.PARENT[body]
    return SEGMENT_OF_BODY[parent] if parent else "pelvis"


@dataclasses.dataclass
class BodyShape:
    """A personalised body. All arrays in BODIES / LANDMARKS order; metres and kilograms."""

    height_m: float
    mass_kg: float
    offsets_m: np.ndarray  # (17, 3) body origin in parent frame at rest
    landmark_offsets_m: np.ndarray  # (22, 3) landmark in its body's frame
    capsule_body: np.ndarray  # (G,) int index into BODIES
    capsule_fromto_m: np.ndarray  # (G, 6) in the body frame
    capsule_radius_m: np.ndarray  # (G,)
    body_mass_kg: np.ndarray  # (17,)
    segment_scale: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> str:
        d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(self).items()}
        return json.dumps(d)

    @staticmethod
    def from_json(s: str) -> "BodyShape":
        d = json.loads(s)
        for k in ("offsets_m", "landmark_offsets_m", "capsule_fromto_m", "capsule_radius_m", "body_mass_kg"):
            d[k] = np.asarray(d[k], np.float64)
        d["capsule_body"] = np.asarray(d["capsule_body"], np.int64)
        return BodyShape(**d)

    @property
    def standing_root_height_m(self) -> float:
        return float(self.offsets_m[0, 2])


def make_body(height_m: float | None = None, mass_kg: float | None = None,
              segment_lengths_m: dict[str, float] | None = None, radius_scale: float = 1.0) -> BodyShape:
    """Build a BodyShape.

    height_m scales the default 1.75 m body uniformly; measured segment lengths (from
    `measure_segments`) then replace individual segments. Mass defaults to a BMI-22 mass for the
    height; radii scale with the height and with sqrt(mass / BMI-22 mass) so a heavier person gets
    thicker capsules (times radius_scale, a user override).
    """
    seg_in = dict(segment_lengths_m or {})
    default_len = _default_segment_lengths()
    if height_m is None:
        # estimate the height from the measured long bones relative to the default body
        ratios = [seg_in[s] / default_len[s] for s in ("thigh", "shin", "upper_arm", "forearm", "torso") if s in seg_in]
        height_m = skeleton.DEFAULT_HEIGHT_M * (float(np.median(ratios)) if ratios else 1.0)
    h = height_m / skeleton.DEFAULT_HEIGHT_M
    mass_bmi22 = 22.0 * height_m ** 2
    if mass_kg is None:
        mass_kg = mass_bmi22
    scale = {s: h for s in SEGMENTS}
    for s, L in seg_in.items():
        if s in default_len and np.isfinite(L) and L > 0:
            # bound each segment to a plausible range around the height-scaled default
            scale[s] = float(np.clip(L / default_len[s], 0.7 * h, 1.3 * h))
    girth = h * np.sqrt(np.clip(mass_kg / mass_bmi22, 0.5, 2.5)) * radius_scale

    offsets = np.zeros((len(BODIES), 3))
    for i, b in enumerate(BODIES):
        offsets[i] = np.asarray(DEFAULT_OFFSETS_M[b]) * scale[_child_segment(b)]
    # standing root height follows the legs: thigh + shin + ankle height
    offsets[0, 2] = 0.42 * scale["thigh"] + 0.42 * scale["shin"] + 0.085 * scale["foot"]
    lm = np.zeros((skeleton.N_LANDMARKS, 3))
    for i, (_, b, o) in enumerate(skeleton.LANDMARK_DEFS):
        lm[i] = np.asarray(o) * scale[SEGMENT_OF_BODY[b]]
    cb, cft, cr = [], [], []
    for b in BODIES:
        s = scale[SEGMENT_OF_BODY[b]]
        for ft, r in DEFAULT_CAPSULES[b]:
            cb.append(BODIES.index(b))
            cft.append(np.asarray(ft, np.float64) * s)
            cr.append(r * (h if b.endswith("ankle") else girth))  # feet keep their sole height
    body_mass = np.array([DE_LEVA_MASS_FRACTION[b] for b in BODIES]) * mass_kg
    return BodyShape(height_m=float(height_m), mass_kg=float(mass_kg), offsets_m=offsets, landmark_offsets_m=lm,
                     capsule_body=np.array(cb), capsule_fromto_m=np.array(cft), capsule_radius_m=np.array(cr),
                     body_mass_kg=body_mass, segment_scale=scale)


def _default_segment_lengths() -> dict[str, float]:
    rest = skeleton.rest_landmarks_default()
    return _bones(rest[None])


def _bones(landmarks: np.ndarray) -> dict[str, float]:
    idx = {n: i for i, n in enumerate(skeleton.LANDMARKS)}
    out = {}
    for seg, pairs in SEGMENT_BONES.items():
        d = [np.linalg.norm(landmarks[:, idx[a]] - landmarks[:, idx[b]], axis=-1) for a, b in pairs]
        d = np.concatenate(d)
        d = d[np.isfinite(d)]
        if d.size:
            out[seg] = float(np.median(d))
    return out


def measure_segments(landmarks_3d: np.ndarray, mapped: np.ndarray | None = None) -> dict[str, float]:
    """Median segment lengths (m) from (T, 22, 3) landmarks; segments with unmapped ends are left out.

    Only segments whose landmarks are anatomical joints in every convention are used: COCO-style
    hips sit higher and wider than the hip joints, so hip width is not measured from them.
    """
    lengths = _bones(landmarks_3d)
    for seg in ("hip_width", "shoulder_width", "torso", "foot"):
        lengths.pop(seg, None)
    return lengths


def body_from_estimates(est: KinematicEstimates, height_m: float | None = None, mass_kg: float | None = None,
                        radius_scale: float = 1.0) -> BodyShape:
    """Personalise the body from KinematicEstimates' 3D joints (+ optional height/mass)."""
    lm3, _, _ = est.landmarks()
    return make_body(height_m if height_m is not None else est.subject_height_m,
                     mass_kg if mass_kg is not None else est.subject_mass_kg,
                     measure_segments(lm3), radius_scale)


# ---------------------------------------------------------------- forward kinematics
def forward_kinematics(shape: BodyShape, root_pos: ArrayLike, root_quat: ArrayLike, joint_quats: ArrayLike,
                       ) -> tuple[np.ndarray | jax.Array, np.ndarray | jax.Array, np.ndarray | jax.Array]:
    """World poses of every body and landmark (numpy or JAX arrays).

    root_pos (..., 3) m, root_quat (..., 4), joint_quats (..., 16, 4) local rotations.
    Returns body_pos (..., 17, 3), body_quat (..., 17, 4), landmarks (..., 22, 3).
    """
    xp = quat._xp(joint_quats) if quat._xp(joint_quats) is not np else quat._xp(root_pos)
    pos = [root_pos]
    rot = [root_quat]
    offsets = xp.asarray(shape.offsets_m)
    for i in range(1, len(BODIES)):
        p = skeleton.PARENT_INDEX[i]
        pos.append(pos[p] + quat.rotate(rot[p], offsets[i]))
        rot.append(quat.mul(rot[p], joint_quats[..., i - 1, :]))
    body_pos = xp.stack(pos, -2)
    body_quat = xp.stack(rot, -2)
    bi = skeleton.LANDMARK_BODY_INDEX
    lm = body_pos[..., bi, :] + quat.rotate(body_quat[..., bi, :], xp.asarray(shape.landmark_offsets_m))
    return body_pos, body_quat, lm


def capsule_endpoints_world(shape: BodyShape, body_pos: ArrayLike, body_quat: ArrayLike) -> np.ndarray | jax.Array:
    """(..., G, 2, 3) capsule end points in the world from body poses (..., 17, 3/4)."""
    xp = quat._xp(body_pos)
    b = shape.capsule_body
    ft = xp.asarray(shape.capsule_fromto_m)
    a = body_pos[..., b, :] + quat.rotate(body_quat[..., b, :], ft[:, :3])
    c = body_pos[..., b, :] + quat.rotate(body_quat[..., b, :], ft[:, 3:])
    return xp.stack([a, c], -2)


# ---------------------------------------------------------------- MuJoCo spec
#: bodies whose capsules collide with the world, per contact set. "all" is every capsule; "lower"
#: keeps what touches the ground or a seat in standing, walking, jumping, sitting and kneeling
#: (feet, shanks, thighs, pelvis, hands), which roughly halves the contact rows MJX solves per step.
CONTACT_SETS = {
    "all": BODIES,
    "lower": ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_wrist", "r_wrist"),
    "feet": ("l_ankle", "r_ankle"),
}


def body_spec(shape: BodyShape, kd: float = 5.0, armature: float = 0.01, friction: float = 0.8,
              contact: str = "all") -> mujoco.MjSpec:
    """MjSpec with the body under the worldbody: free root, 16 ball joints (damping = kd, so the
    derivative term of the PD controller is integrated implicitly), capsules whose masses follow
    de Leva with inertia from their geometry, and a site per landmark."""
    import mujoco

    spec = mujoco.MjSpec()
    spec.modelname = "diffphy_body"
    spec.compiler.degree = False
    handles = {}
    colliding = set(CONTACT_SETS[contact])
    for i, b in enumerate(BODIES):
        parent = spec.worldbody if i == 0 else handles[skeleton.PARENT[b]]
        body = parent.add_body(name=b, pos=shape.offsets_m[i].tolist())
        handles[b] = body
        if i == 0:
            body.add_freejoint(name="root")
        else:
            body.add_joint(name=b, type=mujoco.mjtJoint.mjJNT_BALL, damping=kd, armature=armature)
        gi = np.flatnonzero(shape.capsule_body == i)
        vols = np.array([_capsule_volume(shape.capsule_fromto_m[g], shape.capsule_radius_m[g]) for g in gi])
        for k, g in enumerate(gi):
            body.add_geom(name=f"{b}_c{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                          fromto=shape.capsule_fromto_m[g].tolist(), size=[shape.capsule_radius_m[g], 0, 0],
                          mass=float(shape.body_mass_kg[i] * vols[k] / vols.sum()),
                          friction=[friction, 0.005, 0.0001], contype=int(b in colliding), conaffinity=0,
                          rgba=[0.85, 0.55, 0.35, 1.0])
    for li, (name, b, _) in enumerate(skeleton.LANDMARK_DEFS):
        handles[b].add_site(name=f"lm_{name}", pos=shape.landmark_offsets_m[li].tolist(), size=[0.01, 0, 0])
    return spec


def _capsule_volume(fromto, r) -> float:
    L = float(np.linalg.norm(np.asarray(fromto[3:]) - np.asarray(fromto[:3])))
    return float(np.pi * r * r * L + 4.0 / 3.0 * np.pi * r ** 3)


def landmark_site_ids(model: mujoco.MjModel) -> np.ndarray:
    """(22,) MuJoCo site ids of the landmarks in LANDMARKS order (MuJoCo sorts sites by body)."""
    import mujoco

    return np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"lm_{n}") for n in skeleton.LANDMARKS])
