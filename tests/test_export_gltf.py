"""GLB export, read back with pygltflib (node TRS + animation samplers evaluated by hand here) and
with trimesh (its own glTF loader and scene graph)."""
from __future__ import annotations

import numpy as np
import pygltflib as gl
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from test_export_synth import make_result

from diffphy_core import body as body_mod
from diffphy_core import skeleton
from diffphy_core.export import EXPORTERS, export_glb

_DTYPE = {gl.FLOAT: np.float32, gl.UNSIGNED_INT: np.uint32, gl.UNSIGNED_SHORT: np.uint16}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
P = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)  # y-up from z-up: (X, Y, Z) = (y, z, x)


def _accessor(g: gl.GLTF2, blob: bytes, i: int) -> np.ndarray:
    a = g.accessors[i]
    v = g.bufferViews[a.bufferView]
    n = a.count * _WIDTH[a.type]
    arr = np.frombuffer(blob, dtype=_DTYPE[a.componentType], count=n, offset=v.byteOffset + (a.byteOffset or 0))
    return arr.reshape(a.count, -1) if _WIDTH[a.type] > 1 else arr


def _world_from_gltf(g, blob, n_frames):
    """(N, nodes, 4, 4) world transforms of the body nodes from static TRS + animation keys."""
    anim = g.animations[0]
    n_nodes = len(g.nodes)
    trans = np.array([[n.translation or [0, 0, 0] for n in g.nodes]] * n_frames, float)
    rot = np.array([[n.rotation or [0, 0, 0, 1] for n in g.nodes]] * n_frames, float)
    for ch in anim.channels:
        vals = _accessor(g, blob, anim.samplers[ch.sampler].output)
        if ch.target.path == "translation":
            trans[:, ch.target.node] = vals
        elif ch.target.path == "rotation":
            rot[:, ch.target.node] = vals
    parent = {c: p for p, n in enumerate(g.nodes) for c in n.children}
    world = np.zeros((n_frames, n_nodes, 4, 4))
    for f in range(n_frames):
        for k in sorted(range(len(skeleton.BODIES)), key=lambda i: _depth(parent, i)):
            L = np.eye(4)
            L[:3, :3] = Rotation.from_quat(rot[f, k]).as_matrix()  # glTF and scipy: x-y-z-w
            L[:3, 3] = trans[f, k]
            world[f, k] = L if k not in parent else world[f, parent[k]] @ L
    return world


def _depth(parent, i):
    d = 0
    while i in parent:
        i = parent[i]
        d += 1
    return d


def _fk(r, q):
    return body_mod.forward_kinematics(r.body, q[:, :3], q[:, 3:7], q[:, 7:].reshape(-1, 16, 4))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    r = make_result(n_frames=16)
    path = tmp_path_factory.mktemp("glb") / "m.glb"
    assert export_glb(r, path) == [path]
    return r, path


def test_glb_structure_and_animation_keys(exported):
    r, path = exported
    g = gl.GLTF2().load(str(path))
    blob = g.binary_blob()
    assert g.asset.version == "2.0"
    assert len(g.nodes) == 17 + 1 + len(r.scene.boxes)
    assert [n.name for n in g.nodes[:17]] == list(skeleton.BODIES)
    for i in range(1, len(skeleton.BODIES)):
        assert i in g.nodes[skeleton.PARENT_INDEX[i]].children
    assert len(g.animations) == 1
    anim = g.animations[0]
    paths = sorted((c.target.node, c.target.path) for c in anim.channels)
    assert paths == sorted([(0, "translation")] + [(i, "rotation") for i in range(17)])
    for s in anim.samplers:
        assert s.interpolation == "LINEAR"
        t = _accessor(g, blob, s.input)
        assert t.shape == (16,)
        assert np.allclose(t, np.arange(16) / 30.0, atol=1e-6)
        assert _accessor(g, blob, s.output).shape[0] == 16


def test_glb_node_world_transforms_match_forward_kinematics(exported):
    r, path = exported
    g = gl.GLTF2().load(str(path))
    world = _world_from_gltf(g, g.binary_blob(), r.n_frames)[:, :17]
    pos, bq, _ = _fk(r, r.qpos_frames)
    pos_yup = np.asarray(pos) @ P.T
    R_yup = P @ Rotation.from_quat(np.asarray(bq).reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix().reshape(-1, 17, 3, 3) @ P.T
    assert np.max(np.linalg.norm(world[..., :3, 3] - pos_yup, axis=-1)) < 1e-3
    rel = np.einsum("fnji,fnjk->fnik", world[..., :3, :3], R_yup)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    assert ang.max() < 0.1


def test_glb_loads_in_trimesh_with_meshes_in_place(exported):
    r, path = exported
    sc = trimesh.load(str(path))
    assert isinstance(sc, trimesh.Scene)
    assert len(sc.geometry) == 17 + 1 + len(r.scene.boxes)
    pos, bq, _ = _fk(r, r.qpos_frames[:1])
    ends = np.asarray(body_mod.capsule_endpoints_world(r.body, pos, bq))[0] @ P.T  # (G, 2, 3) y-up
    for i, b in enumerate(skeleton.BODIES):
        T, geom = sc.graph.get(b)
        assert np.linalg.norm(T[:3, 3] - np.asarray(pos)[0, i] @ P.T) < 1e-3  # frame 0 in the static TRS
        v = trimesh.transform_points(sc.geometry[geom].vertices, T)
        # every vertex lies on the surface of one of this body's capsules
        d = np.full(len(v), np.inf)
        for gi in np.flatnonzero(r.body.capsule_body == i):
            a, c = ends[gi]
            u = np.clip((v - a) @ (c - a) / max((c - a) @ (c - a), 1e-12), 0, 1)
            dist = np.linalg.norm(v - (a + u[:, None] * (c - a)), axis=-1) - r.body.capsule_radius_m[gi]
            d = np.minimum(d, np.abs(dist))
        assert d.max() < 2e-3, b
    # the ground's top face is at height (glTF Y) 0, the boxes where the scene has them
    Tg, gg = sc.graph.get("ground")
    top = trimesh.transform_points(sc.geometry[gg].vertices, Tg)[:, 1].max()
    assert abs(top) < 1e-6
    box = r.scene.boxes[0]
    Tb, gb = sc.graph.get(f"box_0_{box.name}")
    vb = trimesh.transform_points(sc.geometry[gb].vertices, Tb) @ P  # back to z-up
    assert np.allclose(vb.mean(0), box.center_m, atol=1e-6)
    assert vb[:, 2].min() == pytest.approx(box.center_m[2] - box.half_size_m[2], abs=1e-6)


def test_glb_kinematics_source_and_resampling(tmp_path):
    r = make_result(n_frames=7)
    (path,) = EXPORTERS["glb"](r, tmp_path / "k.glb", source="kinematics", fps=12.0)
    g = gl.GLTF2().load(str(path))
    t = _accessor(g, g.binary_blob(), g.animations[0].samplers[0].input)
    assert np.allclose(t, np.arange(3) / 12.0, atol=1e-6)  # 0..0.2 s at 12 fps
    world = _world_from_gltf(g, g.binary_blob(), 3)
    pos, _, _ = _fk(r, r.kin_qpos_frames)
    # output frame 0 coincides with video frame 0
    assert np.max(np.linalg.norm(world[0, :17, :3, 3] - np.asarray(pos)[0] @ P.T, axis=-1)) < 1e-3
