"""BVH export, read back by a third-party reader (bvhio) whose forward kinematics must reproduce
our body positions (converted to y up) within 1 mm at every frame."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp
from test_export_synth import make_result

from diffphy_core import body as body_mod
from diffphy_core import skeleton
from diffphy_core.errors import InputError
from diffphy_core.export import EXPORTERS, export_bvh

bvhio = pytest.importorskip("bvhio")


def _bvh_world_positions(path, n_frames):
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    out = np.zeros((n_frames, len(skeleton.BODIES), 3))
    for f in range(n_frames):
        root.loadPose(f)
        for i, b in enumerate(skeleton.BODIES):
            p = joints[b].PositionWorld
            out[f, i] = (p.x, p.y, p.z)
    return out


def _fk_yup(shape, qpos):
    pos, _, _ = body_mod.forward_kinematics(shape, qpos[:, :3], qpos[:, 3:7], qpos[:, 7:].reshape(-1, 16, 4))
    pos = np.asarray(pos)
    # y up: (X, Y, Z) = (y, z, x) of our z-up world, written out by hand
    return np.stack([pos[..., 1], pos[..., 2], pos[..., 0]], -1)


@pytest.mark.parametrize("source", ["physics", "kinematics"])
def test_bvhio_forward_kinematics_matches_ours(tmp_path, source):
    r = make_result(n_frames=20)
    files = export_bvh(r, tmp_path / "m.bvh", source=source)
    assert files == [tmp_path / "m.bvh"]
    q = r.qpos_frames if source == "physics" else r.kin_qpos_frames
    got = _bvh_world_positions(files[0], r.n_frames)
    ref = _fk_yup(r.body, q)
    assert np.max(np.linalg.norm(got - ref, axis=-1)) < 1e-3


def test_bvh_header_frames_and_channels(tmp_path):
    r = make_result(n_frames=12)
    (path,) = EXPORTERS["bvh"](r, tmp_path / "m.bvh")
    bvh = bvhio.readAsBvh(str(path))
    assert bvh.FrameCount == 12
    assert bvh.FrameTime == pytest.approx(1 / 30, abs=1e-7)
    layout = bvh.Root.layout()
    assert sorted(j.Name for j, _, _ in layout) == sorted(skeleton.BODIES)
    assert bvh.Root.Channels == ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    text = path.read_text()
    assert text.count("End Site") == 5  # head, two hands, two feet
    # root rest offset: the standing pelvis height, in metres, on the Y (up) axis
    assert (bvh.Root.Offset.x, bvh.Root.Offset.z) == (0, 0)
    assert bvh.Root.Offset.y == pytest.approx(r.body.standing_root_height_m, abs=1e-6)


def test_bvh_resampled_fps_slerps_between_frames(tmp_path):
    r = make_result(n_frames=10, fps=30.0)
    (path,) = export_bvh(r, tmp_path / "m60.bvh", fps=60.0)
    bvh = bvhio.readAsBvh(str(path))
    assert bvh.FrameCount == 19  # 0 .. 9/30 s in 1/60 s steps
    assert bvh.FrameTime == pytest.approx(1 / 60, abs=1e-7)
    got = _bvh_world_positions(path, 19)
    # reference: scipy's Slerp on each rotation, linear root translation, then our FK
    t_in = np.arange(10) / 30.0
    t_out = np.arange(19) / 60.0
    q = r.qpos_frames
    rots = []
    for k in range(17):
        wxyz = q[:, 3 + 4 * k: 7 + 4 * k]
        s = Slerp(t_in, Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]))
        rots.append(s(t_out).as_quat()[:, [3, 0, 1, 2]])
    pos = np.stack([np.interp(t_out, t_in, q[:, d]) for d in range(3)], -1)
    q_ref = np.concatenate([pos] + rots, -1)
    ref = _fk_yup(r.body, q_ref)
    assert np.max(np.linalg.norm(got - ref, axis=-1)) < 1e-3


def test_bvh_bad_source_and_fps_are_input_errors(tmp_path):
    r = make_result(n_frames=5)
    with pytest.raises(InputError, match="source"):
        export_bvh(r, tmp_path / "x.bvh", source="mocap")
    with pytest.raises(InputError, match="frame rate"):
        export_bvh(r, tmp_path / "x.bvh", fps=-3)
