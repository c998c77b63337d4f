"""BVH parser + FK against hand-computed positions and against bvhio; landmarks; virtual camera."""
from pathlib import Path

import numpy as np
import pytest

from diffphy_core import camera, estimates, skeleton
from diffphy_core.errors import InputError
from diffphy_core.importers import bvh

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
1 2 3 0 0 0 0 0 0
0 0 0 90 0 0 0 90 0
"""


def test_tiny_bvh_hand_computed(tmp_path):
    p = tmp_path / "tiny.bvh"
    p.write_text(TINY)
    m = bvh.load_bvh(p)
    assert m.names == ["Hips", "Chest", "EndSite(Chest)"] and list(m.parents) == [-1, 0, 1]
    assert m.fps == pytest.approx(25.0) and m.frames.shape == (2, 9)
    P = bvh.forward_kinematics(m)
    # frame 0: translation only
    assert np.allclose(P[0], [[1, 2, 3], [1, 12, 3], [1, 17, 3]])
    # frame 1: root Z +90 deg maps +y to -x: Chest at (-10, 0, 0). Chest then Z 0, X 90: local +y
    # -> +z, then the root's Z rotation keeps z: end site at chest + (0, 0, 5).
    assert np.allclose(P[1], [[0, 0, 0], [-10, 0, 0], [-10, 0, 5]], atol=1e-12)


def test_channel_order_matters(tmp_path):
    # Z then X vs X then Z on the same joint give different end positions (intrinsic order)
    zx = TINY.replace("Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation").replace(
        "0 0 0 90 0 0 0 90 0", "0 0 0 0 0 0 90 90 0")
    xz = zx.replace("Zrotation Xrotation Yrotation", "Xrotation Zrotation Yrotation")
    a = bvh.forward_kinematics(bvh.parse_bvh(zx))[1, 2] - [0, 10, 0]
    b = bvh.forward_kinematics(bvh.parse_bvh(xz))[1, 2] - [0, 10, 0]
    # Rz(90) Rx(90) (0,5,0) = Rz(90) (0,0,5) = (0,0,5); Rx(90) Rz(90) (0,5,0) = Rx(90) (-5,0,0) = (-5,0,0)
    assert np.allclose(a, [0, 0, 5]) and np.allclose(b, [-5, 0, 0])


def test_truncated_and_malformed(tmp_path):
    for bad in (TINY[:40], TINY[:-8], TINY.replace("CHANNELS 3", "CHANNELS 4"), "hello", "",
                TINY.replace("Frame Time: 0.04", "Frame Time: 0")):
        with pytest.raises(InputError):
            bvh.parse_bvh(bad)


def test_unknown_skeleton_lists_unmapped(tmp_path):
    m = bvh.parse_bvh(TINY)
    with pytest.raises(InputError, match="l_knee") as e:
        bvh.bvh_landmarks_world(m, unit="cm")
    assert "--bvh-map" in str(e.value) and "Chest" in str(e.value)
    with pytest.raises(InputError, match="mapping"):
        bvh.bvh_landmarks_world(m, unit="cm", mapping=bvh.parse_mapping("pelvis=Hips,l_hip=Nope"))


def test_unit_rule():
    m = bvh.parse_bvh(TINY)  # rest height 15 units: ambiguous
    with pytest.raises(InputError, match="--unit"):
        bvh.unit_scale(m)
    assert bvh.unit_scale(m, "cmu") == pytest.approx(0.056444)
    m.offsets *= 10.0  # 150 units tall -> centimetres
    assert bvh.unit_scale(m) == 0.01


def test_mocap_to_estimates_camera_geometry():
    lm = skeleton.rest_landmarks_default()
    T = 5
    world = np.stack([lm + [0.1 * t, 0.0, 0.0] for t in range(T)])
    est, W = bvh.mocap_to_estimates(world, 30.0)
    estimates.validate(est)
    assert est.convention == "diffphy22" and est.image_size == (1280, 720)
    assert np.allclose(est.intrinsics, [1000, 1000, 640, 360])
    # the camera frame maps back onto the world input, camera at 1.3 m height, 4.5 m away horizontally
    assert np.allclose(camera.transform_points(W, est.joints_3d), world, atol=1e-9)
    target = world.reshape(-1, 3).mean(0)
    assert W[2, 3] == pytest.approx(1.3)
    assert np.linalg.norm(W[:2, 3] - target[:2]) == pytest.approx(4.5)
    # rest body faces +x (x forward): the camera is in front of it, and its optical axis hits the target
    assert W[0, 3] > target[0]
    assert np.allclose(camera.project(camera.transform_points(camera.invert_transform(W), target), est.intrinsics), [640, 360])
    assert np.allclose(np.linalg.det(W[:3, :3]), 1.0) and W[2, 1] < 0  # image y points down in the world


def test_walk_towards_camera_moves_it_aside():
    lm = skeleton.rest_landmarks_default()
    world = np.stack([lm + [0.8 * t, 0, 0] for t in range(12)])  # walks 8.8 m along its facing
    est, W = bvh.mocap_to_estimates(world, 30.0)
    assert np.nanmin(est.joints_3d[..., 2]) >= 2.0


def _bvhio_positions(path, frames):
    bvhio = pytest.importorskip("bvhio")
    root = bvhio.readAsHierarchy(str(path))
    out = {}
    for fr in frames:
        root.loadPose(fr)
        out[fr] = {j.Name: np.array(list(j.PositionWorld)) for j, _, _ in root.layout()}
    return out


@pytest.mark.shared
@pytest.mark.parametrize("name", ["cmu_02_01_walk.bvh", "bandai1_walk_normal_001.bvh"])
def test_shared_bvh_matches_bvhio(name):
    p = SHARED / "mocap" / name
    if not p.exists():
        pytest.skip(f"shared data absent: {p}")
    m = bvh.load_bvh(p)
    P = bvh.forward_kinematics(m)
    ref = _bvhio_positions(p, [0, 57, m.n_frames - 1])
    for fr, joints in ref.items():
        for jn, q in joints.items():
            assert np.abs(P[fr, m.names.index(jn)] - q).max() < 1e-3, (fr, jn)
    lm, fps = bvh.bvh_landmarks_world(m)
    L = skeleton.LANDMARKS.index
    # a walking adult in metres, z up: feet near the floor, head 1.4-1.9 m, pelvis 0.8-1.1 m
    assert np.nanpercentile(lm[:, [L("l_toe"), L("r_toe"), L("l_heel"), L("r_heel")], 2], 5) < 0.12
    assert 0.75 < np.nanmedian(lm[:, L("pelvis"), 2]) < 1.15
    assert 1.3 < np.nanmax(lm[:, L("head"), 2]) < 1.95
    # heels lie behind the ankles (opposite the toes) and below them
    d_toe = lm[:, L("l_toe")] - lm[:, L("l_ankle")]
    d_heel = lm[:, L("l_heel")] - lm[:, L("l_ankle")]
    assert np.median(np.sum(d_toe * d_heel, -1)) < 0 and np.median(d_heel[:, 2]) < 0
    est, _ = bvh.mocap_to_estimates(lm, fps)
    estimates.validate(est)
