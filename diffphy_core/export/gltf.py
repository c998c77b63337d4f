"""glTF 2.0 binary (.glb) export: the capsule body on a node hierarchy that mirrors the skeleton,
keyframed root translation + joint rotations (LINEAR), the ground and the scene boxes as static
meshes.

Axes as glTF requires: +Y up, the character faces +Z, +X is its left, i.e. glTF (X, Y, Z) =
our world's (y, z, x); metres. Rotations are written x-y-z-w (glTF's order). Node `pelvis` carries
the world root translation and rotation, every other body node its rest offset (translation) and
its joint's local rotation. Static node TRS hold the first frame's pose, so viewers without
animation support show frame 0. Keyframe times are seconds from the first frame.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pygltflib as gl
import trimesh

from .. import skeleton
from .frames import YUP_FROM_ZUP, quat_to_yup, sample_track, vec_to_yup

if TYPE_CHECKING:
    from ..body import BodyShape
    from ..result import ReconstructionResult

BODY_RGBA = (0.85, 0.55, 0.35, 1.0)
GROUND_RGBA = (0.55, 0.57, 0.6, 1.0)
BOX_RGBA = (0.35, 0.5, 0.8, 1.0)
GROUND_THICKNESS_M = 0.01


def capsule_mesh(fromto_m: np.ndarray, radius_m: float) -> trimesh.Trimesh:
    """A capsule between two points (m) in the frame they are given in."""
    a, b = np.asarray(fromto_m[:3], float), np.asarray(fromto_m[3:], float)
    d = b - a
    L = float(np.linalg.norm(d))
    m = trimesh.creation.capsule(height=max(L, 1e-6), radius=float(radius_m), count=[16, 8])
    if L > 1e-9:
        m.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], d / L))
    m.apply_translation(0.5 * (a + b))
    return m


def body_meshes(shape: BodyShape) -> list[trimesh.Trimesh | None]:
    """Per body (BODIES order): its capsules merged, in the body frame, converted to y-up axes."""
    out = []
    for i in range(len(skeleton.BODIES)):
        gi = np.flatnonzero(shape.capsule_body == i)
        if gi.size == 0:
            out.append(None)
            continue
        m = trimesh.util.concatenate([capsule_mesh(shape.capsule_fromto_m[g], shape.capsule_radius_m[g]) for g in gi])
        T = np.eye(4)
        T[:3, :3] = YUP_FROM_ZUP
        m.apply_transform(T)
        out.append(m)
    return out


class _Blob:
    """Accumulates the single binary buffer of a GLB and its views/accessors."""

    def __init__(self, g: gl.GLTF2):
        self.g = g
        self.data = bytearray()

    def add(self, arr: np.ndarray, component: int, type_: str, target: int | None = None, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        while len(self.data) % 4:
            self.data.append(0)
        off = len(self.data)
        self.data += arr.tobytes()
        self.g.bufferViews.append(gl.BufferView(buffer=0, byteOffset=off, byteLength=arr.nbytes, target=target))
        n = arr.shape[0]
        acc = gl.Accessor(bufferView=len(self.g.bufferViews) - 1, componentType=component, count=int(n), type=type_)
        if minmax:
            flat = arr.reshape(n, -1)
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        self.g.accessors.append(acc)
        return len(self.g.accessors) - 1


def _material(g: gl.GLTF2, name: str, rgba) -> int:
    g.materials.append(gl.Material(name=name, pbrMetallicRoughness=gl.PbrMetallicRoughness(
        baseColorFactor=list(rgba), metallicFactor=0.0, roughnessFactor=0.8), doubleSided=False))
    return len(g.materials) - 1


def _mesh(g: gl.GLTF2, blob: _Blob, m: trimesh.Trimesh, name: str, material: int) -> int:
    pos = blob.add(np.asarray(m.vertices, np.float32), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER, minmax=True)
    nrm = blob.add(np.asarray(m.vertex_normals, np.float32), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER)
    idx = blob.add(np.asarray(m.faces, np.uint32).reshape(-1), gl.UNSIGNED_INT, gl.SCALAR, gl.ELEMENT_ARRAY_BUFFER)
    g.meshes.append(gl.Mesh(name=name, primitives=[gl.Primitive(
        attributes=gl.Attributes(POSITION=pos, NORMAL=nrm), indices=idx, material=material)]))
    return len(g.meshes) - 1


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


def export_glb(result: ReconstructionResult, path: Path | str, source: str = "physics", fps: float | None = None) -> list[Path]:
    """Write `path` (.glb). Returns [path]."""
    path = Path(path)
    tr = sample_track(result, source, fps)
    shape = result.body
    g = gl.GLTF2(asset=gl.Asset(version="2.0", generator="DiffPhy Studio"))
    g.scene = 0
    blob = _Blob(g)
    mat_body = _material(g, "body", BODY_RGBA)
    mat_ground = _material(g, "ground", GROUND_RGBA)
    mat_box = _material(g, "box", BOX_RGBA)

    # body nodes, BODIES order, so node index == body index
    local_yup = quat_to_yup(np.concatenate([tr.root_quat[:, None], tr.joint_quats], 1))  # (N, 17, 4)
    root_yup = vec_to_yup(tr.root_pos_m)
    meshes = body_meshes(shape)
    for i, b in enumerate(skeleton.BODIES):
        t = root_yup[0] if i == 0 else vec_to_yup(shape.offsets_m[i])
        node = gl.Node(name=b, translation=[float(v) for v in t],
                       rotation=[float(v) for v in _xyzw(local_yup[0, i])])
        if meshes[i] is not None:
            node.mesh = _mesh(g, blob, meshes[i], f"{b}_capsules", mat_body)
        g.nodes.append(node)
    for i, _b in enumerate(skeleton.BODIES[1:], start=1):
        g.nodes[skeleton.PARENT_INDEX[i]].children.append(i)
    scene_nodes = [0]

    # ground: a thin slab with its top face at height 0, centred under the motion
    centre = tr.root_pos_m[:, :2].mean(0)
    extent = float(np.ptp(tr.root_pos_m[:, :2], axis=0).max()) + 10.0
    slab = trimesh.creation.box(extents=[extent, GROUND_THICKNESS_M, extent])
    gi = _mesh(g, blob, slab, "ground", mat_ground)
    g.nodes.append(gl.Node(name="ground", mesh=gi, translation=[float(centre[1]), -GROUND_THICKNESS_M / 2, float(centre[0])]))
    scene_nodes.append(len(g.nodes) - 1)
    for k, box in enumerate(result.scene.boxes):
        # box frame in y-up axes: vertices P v, translation P c, rotation P R P^T
        m = trimesh.creation.box(extents=(2 * np.asarray(box.half_size_m, float)).tolist())
        T = np.eye(4)
        T[:3, :3] = YUP_FROM_ZUP
        m.apply_transform(T)
        mi = _mesh(g, blob, m, f"box_{box.name}", mat_box)
        q = np.asarray(box.quat_wxyz, float)
        q = q / np.linalg.norm(q)
        g.nodes.append(gl.Node(name=f"box_{k}_{box.name}", mesh=mi,
                               translation=[float(v) for v in vec_to_yup(box.center_m)],
                               rotation=[float(v) for v in _xyzw(quat_to_yup(q))]))
        scene_nodes.append(len(g.nodes) - 1)
    g.scenes.append(gl.Scene(name="diffphy", nodes=scene_nodes))

    # animation: one sampler per channel, all sharing the key times
    times = blob.add(np.asarray(tr.times_s - tr.times_s[0], np.float32), gl.FLOAT, gl.SCALAR, minmax=True)
    anim = gl.Animation(name=f"diffphy_{tr.source}")
    out = blob.add(root_yup.astype(np.float32), gl.FLOAT, gl.VEC3)
    anim.samplers.append(gl.AnimationSampler(input=times, output=out, interpolation=gl.ANIM_LINEAR))
    anim.channels.append(gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(node=0, path=gl.TRANSLATION)))
    for i in range(len(skeleton.BODIES)):
        out = blob.add(_xyzw(local_yup[:, i]).astype(np.float32), gl.FLOAT, gl.VEC4)
        anim.samplers.append(gl.AnimationSampler(input=times, output=out, interpolation=gl.ANIM_LINEAR))
        anim.channels.append(gl.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                 target=gl.AnimationChannelTarget(node=i, path=gl.ROTATION)))
    g.animations.append(anim)

    while len(blob.data) % 4:
        blob.data.append(0)
    g.buffers.append(gl.Buffer(byteLength=len(blob.data)))
    g.set_binary_blob(bytes(blob.data))
    path.parent.mkdir(parents=True, exist_ok=True)
    g.save_binary(str(path))
    return [path]
