"""Triangle meshes of the capsule body, one mesh per body in that body's own frame.

Capsules are rigid in their body's frame, so the mesh is built once per BodyShape and each frame
only moves 17 body poses (from body.forward_kinematics).
"""
from __future__ import annotations

import numpy as np
import trimesh

from diffphy_core import skeleton


def capsule_mesh(p0, p1, radius_m: float, sections: int = 12) -> trimesh.Trimesh:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    m = trimesh.creation.capsule(height=max(length, 1e-6), radius=float(radius_m), count=[sections, sections])
    if length > 1e-9:
        m.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length))
    m.apply_translation((p0 + p1) / 2.0)
    return m


def body_meshes(shape) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """body index -> (vertices (V, 3) m in the body frame, faces (F, 3)) of its capsules."""
    out = {}
    for bi in range(len(skeleton.BODIES)):
        sel = np.flatnonzero(np.asarray(shape.capsule_body) == bi)
        if sel.size == 0:
            continue
        parts = [capsule_mesh(shape.capsule_fromto_m[g, :3], shape.capsule_fromto_m[g, 3:], shape.capsule_radius_m[g])
                 for g in sel]
        m = trimesh.util.concatenate(parts)
        out[bi] = (np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32))
    return out


def unit_box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)
