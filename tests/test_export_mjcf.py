"""MJCF export: MuJoCo (C) loads the XML, replays the exported qpos with mj_kinematics, and its
landmark sites reproduce the result's landmarks; ground and boxes sit where the scene has them."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
from test_export_synth import make_result

from diffphy_core import body as body_mod
from diffphy_core import skeleton
from diffphy_core.export import EXPORTERS, export_mjcf


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    r = make_result(n_frames=15)
    files = export_mjcf(r, tmp_path_factory.mktemp("mjcf") / "walk.xml")
    return r, files


def test_mjcf_files_and_qpos_npz(exported):
    r, files = exported
    xml, qp = files
    assert xml.name == "walk.xml" and qp.name == "walk_qpos.npz"
    with np.load(qp) as z:
        assert z["qpos"].shape == (15, 71)
        assert float(z["fps"]) == 30.0
        assert np.allclose(z["times_s"], np.arange(15) / 30.0)
        assert list(z["joint_names"]) == ["root"] + list(skeleton.JOINTS)
        assert list(z["joint_qpos_adr"]) == [0] + [7 + 4 * i for i in range(16)]
        assert str(z["model_file"]) == "walk.xml"


def test_mujoco_replay_reproduces_landmarks(exported):
    r, (xml, qp) = exported
    m = mujoco.MjModel.from_xml_path(str(xml))
    d = mujoco.MjData(m)
    assert m.nq == 71
    sites = body_mod.landmark_site_ids(m)
    assert np.all(sites >= 0)
    qpos = np.load(qp)["qpos"]
    err = 0.0
    for f in range(qpos.shape[0]):
        d.qpos[:] = qpos[f]
        mujoco.mj_kinematics(m, d)
        err = max(err, float(np.max(np.linalg.norm(d.site_xpos[sites] - r.landmarks_world[f], axis=-1))))
    assert err < 1e-3
    # the saved keyframe is the first frame
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    assert np.max(np.linalg.norm(d.site_xpos[sites] - r.landmarks_world[0], axis=-1)) < 1e-3


def test_mjcf_units_axes_and_static_geoms(exported):
    r, (xml, _) = exported
    m = mujoco.MjModel.from_xml_path(str(xml))
    d = mujoco.MjData(m)
    assert np.allclose(m.opt.gravity, [0, 0, -9.81])  # z up, SI
    assert m.body_mass.sum() == pytest.approx(r.body.mass_kg, rel=1e-4)
    mujoco.mj_kinematics(m, d)
    for k, box in enumerate(r.scene.boxes):
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"box_{k}_{box.name}")
        assert np.allclose(d.geom_xpos[gid], box.center_m, atol=1e-6)
        assert np.allclose(m.geom_size[gid], box.half_size_m, atol=1e-6)
        assert m.geom_friction[gid, 0] == pytest.approx(r.scene.friction)
    # rest pose 2 cm too low: the feet (and only the feet) touch the ground plane
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    d.qpos[:] = 0
    d.qpos[3] = 1
    d.qpos[7::4] = 1
    d.qpos[2] = r.body.standing_root_height_m - 0.02
    mujoco.mj_forward(m, d)
    pairs = {(int(c.geom1), int(c.geom2)) for c in d.contact[:d.ncon]}
    assert pairs and all(ground in p for p in pairs)
    feet = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) for p in pairs for g in p if g != ground}
    assert feet == {"l_ankle", "r_ankle"}


def test_mjcf_kinematics_source_via_registry(tmp_path):
    r = make_result(n_frames=4, boxes=False)
    xml, qp = EXPORTERS["mjcf"](r, tmp_path / "k.xml", source="kinematics")
    with np.load(qp) as z:
        assert np.allclose(z["qpos"][:, :3], r.kin_qpos_frames[:, :3])
        assert str(z["source"]) == "kinematics"
    m = mujoco.MjModel.from_xml_path(str(xml))
    assert m.ngeom == len(r.body.capsule_radius_m) + 1  # capsules + ground, no boxes
