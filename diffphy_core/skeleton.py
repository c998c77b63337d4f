"""Our 16-ball-joint skeleton: names, tree, default rest offsets, landmarks, joint limits, and the
keypoint conventions of the estimators we import.

Rest pose: standing upright, arms hanging, every body frame aligned with the world
(x forward, y left, z up). A joint's rotation is its body's rotation relative to its parent
(identity at rest), as MuJoCo's ball-joint qpos. Default offsets are for a 1.75 m adult; `body.py`
scales them per person.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import jax

#: bodies with a ball joint, in qpos order (joint i drives body JOINTS[i])
JOINTS: tuple[str, ...] = (
    "spine1", "spine2", "spine3", "neck",
    "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)
N_JOINTS = len(JOINTS)
ROOT = "pelvis"
#: qpos layout (MuJoCo's free root + ball joints, quaternions w x y z): root position [:3] m, root
#: quaternion [3:7], joint quaternions [7:] (16 x 4); qvel: root linear [:3], root angular [3:6],
#: joints [6:] (16 x 3)
NQ = 7 + 4 * N_JOINTS


def split_qpos(qpos: np.ndarray | jax.Array,
               ) -> tuple[np.ndarray | jax.Array, np.ndarray | jax.Array, np.ndarray | jax.Array]:
    """(..., 71) qpos -> root position (..., 3) m, root quaternion (..., 4), joint quaternions
    (..., 16, 4). Works on numpy and jax arrays (views / slices, no copy)."""
    return qpos[..., :3], qpos[..., 3:7], qpos[..., 7:].reshape(qpos.shape[:-1] + (N_JOINTS, 4))
BODIES: tuple[str, ...] = (ROOT,) + JOINTS

PARENT: dict[str, str | None] = {
    "pelvis": None, "spine1": "pelvis", "spine2": "spine1", "spine3": "spine2", "neck": "spine3",
    "l_shoulder": "spine3", "l_elbow": "l_shoulder", "l_wrist": "l_elbow",
    "r_shoulder": "spine3", "r_elbow": "r_shoulder", "r_wrist": "r_elbow",
    "l_hip": "pelvis", "l_knee": "l_hip", "l_ankle": "l_knee",
    "r_hip": "pelvis", "r_knee": "r_hip", "r_ankle": "r_knee",
}
#: index of each body's parent in BODIES (-1 for the root)
PARENT_INDEX = np.array([-1 if PARENT[b] is None else BODIES.index(PARENT[b]) for b in BODIES])

#: body origin relative to its parent's origin at rest, metres, for a 1.75 m adult
DEFAULT_OFFSETS_M: dict[str, tuple[float, float, float]] = {
    "pelvis": (0.0, 0.0, 0.925),  # hip-joint midpoint above the floor when standing
    "spine1": (0.0, 0.0, 0.10), "spine2": (0.0, 0.0, 0.12), "spine3": (0.0, 0.0, 0.12),
    "neck": (0.0, 0.0, 0.22),
    "l_shoulder": (0.0, 0.18, 0.18), "l_elbow": (0.0, 0.0, -0.28), "l_wrist": (0.0, 0.0, -0.25),
    "r_shoulder": (0.0, -0.18, 0.18), "r_elbow": (0.0, 0.0, -0.28), "r_wrist": (0.0, 0.0, -0.25),
    "l_hip": (0.0, 0.09, 0.0), "l_knee": (0.0, 0.0, -0.42), "l_ankle": (0.0, 0.0, -0.42),
    "r_hip": (0.0, -0.09, 0.0), "r_knee": (0.0, 0.0, -0.42), "r_ankle": (0.0, 0.0, -0.42),
}
DEFAULT_HEIGHT_M = 1.75
DEFAULT_MASS_KG = 70.0

#: points on the body that estimators see: (name, body, offset in that body's frame at default size)
LANDMARK_DEFS: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    ("pelvis", "pelvis", (0.0, 0.0, 0.0)),
    ("l_hip", "l_hip", (0.0, 0.0, 0.0)), ("r_hip", "r_hip", (0.0, 0.0, 0.0)),
    ("l_knee", "l_knee", (0.0, 0.0, 0.0)), ("r_knee", "r_knee", (0.0, 0.0, 0.0)),
    ("l_ankle", "l_ankle", (0.0, 0.0, 0.0)), ("r_ankle", "r_ankle", (0.0, 0.0, 0.0)),
    ("l_heel", "l_ankle", (-0.05, 0.0, -0.06)), ("r_heel", "r_ankle", (-0.05, 0.0, -0.06)),
    ("l_toe", "l_ankle", (0.15, 0.0, -0.06)), ("r_toe", "r_ankle", (0.15, 0.0, -0.06)),
    ("spine", "spine2", (0.0, 0.0, 0.0)),
    ("thorax", "neck", (0.0, 0.0, 0.0)),
    ("nose", "neck", (0.10, 0.0, 0.15)),
    ("head", "neck", (0.01, 0.0, 0.15)),
    ("head_top", "neck", (0.0, 0.0, 0.25)),
    ("l_shoulder", "l_shoulder", (0.0, 0.0, 0.0)), ("r_shoulder", "r_shoulder", (0.0, 0.0, 0.0)),
    ("l_elbow", "l_elbow", (0.0, 0.0, 0.0)), ("r_elbow", "r_elbow", (0.0, 0.0, 0.0)),
    ("l_wrist", "l_wrist", (0.0, 0.0, 0.0)), ("r_wrist", "r_wrist", (0.0, 0.0, 0.0)),
)
LANDMARKS: tuple[str, ...] = tuple(n for n, _, _ in LANDMARK_DEFS)
N_LANDMARKS = len(LANDMARKS)
LANDMARK_BODY_INDEX = np.array([BODIES.index(b) for _, b, _ in LANDMARK_DEFS])
FOOT_LANDMARKS = {"l": ("l_heel", "l_toe"), "r": ("r_heel", "r_toe")}

#: anatomical limits per joint on the rotation-vector components (x fwd, y left, z up), radians.
#: Signs follow the rest frame: +y bends a hanging segment backwards, +x swings a left limb outwards.
JOINT_LIMITS_RAD: dict[str, tuple[tuple[float, float], ...]] = {
    "spine1": ((-0.35, 0.35), (-0.4, 0.6), (-0.35, 0.35)),
    "spine2": ((-0.35, 0.35), (-0.4, 0.6), (-0.35, 0.35)),
    "spine3": ((-0.35, 0.35), (-0.4, 0.6), (-0.35, 0.35)),
    "neck": ((-0.6, 0.6), (-0.8, 0.9), (-1.2, 1.2)),
    "l_shoulder": ((-0.6, 3.0), (-3.1, 1.0), (-1.6, 1.6)),
    "r_shoulder": ((-3.0, 0.6), (-3.1, 1.0), (-1.6, 1.6)),
    "l_elbow": ((-0.3, 0.3), (-2.7, 0.1), (-1.6, 1.6)),
    "r_elbow": ((-0.3, 0.3), (-2.7, 0.1), (-1.6, 1.6)),
    "l_wrist": ((-0.6, 0.6), (-1.3, 1.3), (-0.6, 0.6)),
    "r_wrist": ((-0.6, 0.6), (-1.3, 1.3), (-0.6, 0.6)),
    "l_hip": ((-0.6, 0.9), (-2.1, 0.6), (-0.9, 0.9)),
    "r_hip": ((-0.9, 0.6), (-2.1, 0.6), (-0.9, 0.9)),
    "l_knee": ((-0.25, 0.25), (-0.05, 2.6), (-0.5, 0.5)),
    "r_knee": ((-0.25, 0.25), (-0.05, 2.6), (-0.5, 0.5)),
    "l_ankle": ((-0.6, 0.6), (-0.6, 1.0), (-0.6, 0.6)),
    "r_ankle": ((-0.6, 0.6), (-0.6, 1.0), (-0.6, 0.6)),
}


def joint_limits_array() -> np.ndarray:
    """(16, 3, 2) lower/upper limits in radians, JOINTS order."""
    return np.array([JOINT_LIMITS_RAD[j] for j in JOINTS], dtype=np.float64)


# ---------------------------------------------------------------- keypoint conventions
COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)
H36M17 = (
    "pelvis", "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "spine", "thorax",
    "neck_nose", "head_top", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
)
BLAZEPOSE33 = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)
SMPL24 = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)

_LR = {"l": "left", "r": "right"}
_LIMB = ("hip", "knee", "ankle", "shoulder", "elbow", "wrist")


def _limbs(fmt):
    return {f"{s}_{j}": [fmt(s, j)] for s in "lr" for j in _LIMB}


#: landmark -> source keypoints averaged to give it, per convention
CONVENTION_MAPS: dict[str, dict[str, list[str]]] = {
    "diffphy22": {n: [n] for n in LANDMARKS},
    "coco17": {
        **_limbs(lambda s, j: f"{_LR[s]}_{j}"),
        "pelvis": ["left_hip", "right_hip"], "nose": ["nose"], "head": ["left_ear", "right_ear"],
    },
    "h36m17": {
        **_limbs(lambda s, j: f"{s}_{j}"),
        "pelvis": ["pelvis"], "spine": ["spine"], "thorax": ["thorax"], "nose": ["neck_nose"],
        "head_top": ["head_top"],
    },
    "blazepose33": {
        **_limbs(lambda s, j: f"{_LR[s]}_{j}"),
        "pelvis": ["left_hip", "right_hip"], "nose": ["nose"], "head": ["left_ear", "right_ear"],
        "l_heel": ["left_heel"], "r_heel": ["right_heel"],
        "l_toe": ["left_foot_index"], "r_toe": ["right_foot_index"],
    },
    "smpl24": {
        **_limbs(lambda s, j: f"{_LR[s]}_{j}"),
        "pelvis": ["pelvis"], "spine": ["spine2"], "thorax": ["neck"], "head": ["head"],
        "l_toe": ["left_foot"], "r_toe": ["right_foot"],
    },
}
CONVENTION_NAMES: dict[str, tuple[str, ...]] = {
    "diffphy22": LANDMARKS, "coco17": COCO17, "h36m17": H36M17, "blazepose33": BLAZEPOSE33,
    "smpl24": SMPL24,
}


def mirror_permutation(convention: str) -> np.ndarray:
    """(K,) index of each keypoint's left/right mirror image in `convention` (itself if central)."""
    names = CONVENTION_NAMES[convention]

    def mirror(n: str) -> str:
        for a, b in (("left", "right"), ("right", "left"), ("l_", "r_"), ("r_", "l_")):
            if n.startswith(a):
                return b + n[len(a):]
        for a, b in (("_left", "_right"), ("_right", "_left")):
            if n.endswith(a):
                return n[: -len(a)] + b
        return n

    return np.array([names.index(mirror(n)) if mirror(n) in names else i for i, n in enumerate(names)])


def landmark_matrix(convention: str) -> tuple[np.ndarray, np.ndarray]:
    """Linear map from a convention's keypoints to our landmarks.

    Returns (W, mapped): W (22, K) with rows summing to 1 for mapped landmarks (0 otherwise), and
    mapped (22,) bool. landmarks = W @ keypoints.
    """
    names = CONVENTION_NAMES[convention]
    W = np.zeros((N_LANDMARKS, len(names)))
    for li, lm in enumerate(LANDMARKS):
        src = CONVENTION_MAPS[convention].get(lm)
        if src:
            for s in src:
                W[li, names.index(s)] = 1.0 / len(src)
    return W, W.sum(1) > 0


def to_landmarks(keypoints: np.ndarray, confidence: np.ndarray, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """Map (T, K, D) keypoints and (T, K) confidences of a convention onto our 22 landmarks.

    A landmark averaged from several keypoints takes the lowest of their confidences; NaN
    keypoints (not detected) give NaN landmarks with confidence 0.
    Returns (T, 22, D) landmarks and (T, 22) confidences.
    """
    W, mapped = landmark_matrix(convention)
    kp = np.asarray(keypoints, dtype=np.float64)
    conf = np.asarray(confidence, dtype=np.float64)
    out = np.einsum("lk,tkd->tld", W, np.nan_to_num(kp))
    c = np.zeros(conf.shape[:1] + (N_LANDMARKS,))
    bad = ~np.isfinite(kp).all(-1)
    for li in np.flatnonzero(mapped):
        src = np.flatnonzero(W[li])
        c[:, li] = conf[:, src].min(1)
        missing = bad[:, src].any(1)
        c[missing, li] = 0.0
        out[missing, li] = np.nan
    out[:, ~mapped] = np.nan
    return out, np.where(np.isfinite(c), c, 0.0)


def rest_landmarks_default() -> np.ndarray:
    """(22, 3) landmark positions in the default rest pose, world frame, metres."""
    pos = {}
    for b in BODIES:
        p = PARENT[b]
        off = np.array(DEFAULT_OFFSETS_M[b])
        pos[b] = off if p is None else pos[p] + off
    return np.array([pos[b] + np.array(o) for _, b, o in LANDMARK_DEFS])


# OpenPose BODY_25 (added for the OpenPose importer: its heels and toes feed the ground contact)
BODY25 = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip",
    "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)
CONVENTION_MAPS["body25"] = {
    **_limbs(lambda s, j: f"{s.upper()}{j.capitalize()}"),
    "pelvis": ["MidHip"], "thorax": ["Neck"], "nose": ["Nose"], "head": ["LEar", "REar"],
    "l_heel": ["LHeel"], "r_heel": ["RHeel"],
    "l_toe": ["LBigToe", "LSmallToe"], "r_toe": ["RBigToe", "RSmallToe"],
}
CONVENTION_NAMES["body25"] = BODY25
