"""npz + CSV export: read back with numpy and the csv module; kinetics checked against box
averages over each frame's simulation steps computed by hand here."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from test_export_synth import GROUPS, make_result

from diffphy_core import skeleton
from diffphy_core.export import EXPORTERS, export_npz

K = 10  # simulation steps per video frame in the synthetic result


def _window(i: int, S: int) -> slice:
    # frame i at t = i/30 s; steps (1/300 s) starting in [t - 1/60, t + 1/60): 10i-5 .. 10i+4
    return slice(max(0, K * i - K // 2), min(S, K * i + K // 2))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    r = make_result(n_frames=18, steps_per_frame=K)
    files = export_npz(r, tmp_path_factory.mktemp("npz") / "walk.npz")
    return r, files


def test_npz_track_body_and_camera(exported):
    r, (npz, _) = exported
    z = np.load(npz)
    q = r.qpos_frames
    assert np.allclose(z["root_translation_m"], q[:, :3])
    # quaternions may differ in sign only (continuity); compare rotations
    assert np.allclose(np.abs(np.sum(z["root_quat_wxyz"] * q[:, 3:7], -1)), 1, atol=1e-9)
    jq = q[:, 7:].reshape(-1, 16, 4)
    assert z["joint_quats_wxyz"].shape == (18, 16, 4)
    assert np.allclose(np.abs(np.sum(z["joint_quats_wxyz"] * jq, -1)), 1, atol=1e-9)
    assert np.max(np.abs(z["landmarks_m"] - r.landmarks_world)) < 1e-9
    assert list(z["landmark_names"]) == list(skeleton.LANDMARKS)
    assert list(z["joint_names"]) == list(skeleton.JOINTS)
    assert float(z["fps"]) == 30.0 and np.allclose(z["times_s"], np.arange(18) / 30)
    assert float(z["height_m"]) == 1.68 and float(z["mass_kg"]) == 63.0
    assert np.allclose(z["body_offsets_m"], r.body.offsets_m)
    assert z["segment_mass_kg"].sum() == pytest.approx(63.0)
    assert np.allclose(z["world_from_camera"], r.scene.world_from_camera)
    assert np.array_equal(z["bad_frames"], r.bad_frames)
    units = json.loads(str(z["units_json"]))
    assert "N" in units["contact_force_n"] and "m" in units["landmarks_m"]


def test_npz_kinetics_are_frame_averages_of_steps(exported):
    r, (npz, _) = exported
    z = np.load(npz)
    S = r.joint_torques_nm.shape[0]
    mg = 63.0 * 9.81
    assert list(z["contact_groups"]) == list(GROUPS)
    assert z["dof_names"][0] == "spine1_x" and len(z["dof_names"]) == 48
    for i in range(18):
        w = _window(i, S)
        assert np.allclose(z["joint_torques_nm"][i], r.joint_torques_nm[w].mean(0))
        assert np.allclose(z["contact_force_n"][i], r.contact_force_n[w].mean(0))
        for c in range(len(GROUPS)):
            fz = r.contact_force_n[w, c, 2]
            cop = r.contact_cop_m[w, c]
            on = fz > 0
            if not on.any():
                assert np.all(np.isnan(z["contact_cop_m"][i, c]))
            else:
                ref = (cop[on] * fz[on, None]).sum(0) / fz[on].sum()
                assert np.allclose(z["contact_cop_m"][i, c], ref)
    assert np.allclose(z["contact_force_bw"], z["contact_force_n"] / mg)
    assert np.allclose(z["joint_torques_nm_per_kg"], z["joint_torques_nm"] / 63.0)
    # the right foot carries about 0.6 body weights throughout
    assert np.allclose(z["contact_force_bw"][:, 1, 2], 0.6, atol=0.13)


def test_csv_columns_match_npz(exported):
    r, (npz, csv_path) = exported
    assert csv_path.name == "walk_frames.csv"
    z = np.load(npz)
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 18
    assert "box_chair_fz_n" in rows[0]
    mg = 63.0 * 9.81
    for i, row in enumerate(rows):
        assert int(row["frame"]) == i
        assert float(row["time_s"]) == pytest.approx(i / 30, abs=1e-6)
        assert int(row["bad_frame"]) == int(r.bad_frames[i])
        assert [float(row[f"root_{a}_m"]) for a in "xyz"] == pytest.approx(r.qpos_frames[i, :3], abs=1e-6)
        for c, g in enumerate(("l_foot", "r_foot")):
            fz = z["contact_force_n"][i, c, 2]
            assert float(row[f"{g}_fz_n"]) == pytest.approx(fz, rel=1e-5, abs=1e-6)
            assert float(row[f"{g}_fz_bw"]) == pytest.approx(fz / mg, rel=1e-5, abs=1e-6)
            cop = z["contact_cop_m"][i, c]
            cells = [row[f"{g}_cop_{a}_m"] for a in "xyz"]
            if np.isnan(cop).all():
                assert cells == ["", "", ""]
            else:
                assert [float(v) for v in cells] == pytest.approx(cop, abs=1e-6)
        assert float(row["total_fz_n"]) == pytest.approx(z["contact_force_n"][i, :, 2].sum(), rel=1e-5)
    # left foot lifts off after 60 % of the clip: its CoP cells become empty at the end
    assert rows[-1]["l_foot_cop_x_m"] == "" and float(rows[-1]["l_foot_fz_n"]) == 0.0


def test_kinematics_source_has_no_kinetics(tmp_path):
    r = make_result(n_frames=6)
    npz, csv_path = EXPORTERS["npz"](r, tmp_path / "k.npz", source="kinematics")
    z = np.load(npz)
    assert str(z["source"]) == "kinematics"
    assert "contact_force_n" not in z.files and "joint_torques_nm" not in z.files
    assert np.allclose(z["root_translation_m"], r.kin_qpos_frames[:, :3])
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header == ["frame", "time_s", "bad_frame", "root_x_m", "root_y_m", "root_z_m"]


def test_resampled_kinetics_use_the_new_frame_period(tmp_path):
    r = make_result(n_frames=12, steps_per_frame=K)
    npz, _ = export_npz(r, tmp_path / "r.npz", fps=15.0)
    z = np.load(npz)
    assert np.allclose(z["times_s"], np.arange(6) / 15)
    S = r.joint_torques_nm.shape[0]
    for i in range(6):
        # frame at i/15 s, window +-1/30 s = 10 steps either side of step 20 i
        w = slice(max(0, 20 * i - 10), min(S, 20 * i + 10))
        assert np.allclose(z["joint_torques_nm"][i], r.joint_torques_nm[w].mean(0))


def test_frames_past_a_cancelled_simulation_have_no_kinetics(tmp_path):
    r = make_result(n_frames=10, steps_per_frame=K)
    S = 5 * K  # the simulation stopped after 5 frames
    r.joint_torques_nm = r.joint_torques_nm[:S]
    r.contact_force_n = r.contact_force_n[:S]
    r.contact_cop_m = r.contact_cop_m[:S]
    npz, csv_path = export_npz(r, tmp_path / "c.npz")
    z = np.load(npz)
    assert np.all(np.isfinite(z["joint_torques_nm"][:5]))
    assert np.all(np.isnan(z["joint_torques_nm"][6:])) and np.all(np.isnan(z["contact_force_n"][6:]))
    # frame 5 (t = 5/30 s) has only the half window before it: steps 45..49
    assert np.allclose(z["joint_torques_nm"][5], r.joint_torques_nm[45:50].mean(0))
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[9]["r_foot_fz_n"] == "" and rows[9]["root_x_m"] != ""


def test_output_rate_above_simulation_rate_takes_the_covering_step(tmp_path):
    r = make_result(n_frames=4, steps_per_frame=2)  # 60 Hz simulation, steps at 4k/240 s
    npz, _ = export_npz(r, tmp_path / "hi.npz", fps=240.0)
    z = np.load(npz)
    assert len(z["times_s"]) == 25  # 0 .. 3/30 s at 240 fps
    for i in range(25):
        # output frame i (t = i/240 s) lies in the step that started at or before it: step i // 4
        assert np.allclose(z["joint_torques_nm"][i], r.joint_torques_nm[i // 4])
