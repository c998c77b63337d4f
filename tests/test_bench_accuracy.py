"""Accuracy benchmark: mocap resampling, argument checks, and (slow) the harness end to end."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from diffphy_core.bench import accuracy
from diffphy_core.cli import main
from diffphy_core.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
WALK = DATA / "mocap" / "cmu_02_01_walk.bvh"


def test_resample_cuts_and_interpolates_linearly_in_time():
    T = 121  # 1 s at 120 fps; every coordinate = the source frame index
    lm = np.repeat(np.arange(T, dtype=float)[:, None, None], 3, 2).repeat(22, 1)
    out = accuracy.resample_landmarks(lm, 120.0, start_s=0.1, seconds=0.5)
    # frame i at 0.1 + i/30 s = source frame 12 + 4 i; 0.5 s at 30 fps = 16 frames
    assert out.shape == (16, 22, 3)
    np.testing.assert_allclose(out[:, 0, 0], 12 + 4 * np.arange(16))
    # a quadratic sampled at 10 fps, read between samples: linear interpolation of its neighbours
    q = (np.arange(11, dtype=float) ** 2)[:, None, None] * np.ones((1, 22, 3))
    out = accuracy.resample_landmarks(q, 10.0, start_s=0.05, seconds=0.3)
    # x = 10 t at t = 0.05, 0.0833, 0.1167, 0.15 s: x = 0.5, 5/6, 7/6, 1.5
    # -> 0 + 0.5 * 1, 0 + 5/6 * 1, 1 + 1/6 * (4 - 1), 1 + 0.5 * (4 - 1)
    np.testing.assert_allclose(out[:4, 0, 0], [0.5, 5 / 6, 1.5, 2.5])
    # the clip end clamps the length; NaN (unmapped) landmarks stay NaN
    lm[:, 3] = np.nan
    out = accuracy.resample_landmarks(lm, 120.0, start_s=0.9, seconds=5.0)
    assert out.shape[0] == 4 and np.isnan(out[:, 3]).all()


def test_resample_rejects_clips_outside_the_motion():
    lm = np.zeros((121, 22, 3))
    with pytest.raises(InputError, match="start"):
        accuracy.resample_landmarks(lm, 120.0, start_s=2.0, seconds=0.5)
    with pytest.raises(InputError, match="seconds"):
        accuracy.resample_landmarks(lm, 120.0, start_s=0.0, seconds=0.05)


def test_bad_settings_are_user_errors(capsys):
    rc = main(["bench", "accuracy", "--mocap", "x.bvh", "--window-steps", "0"])
    assert rc == 2
    assert "--window-steps" in capsys.readouterr().err


def _pipeline_ready() -> str | None:
    for mod in ("diffphy_core.pipeline", "diffphy_core.ground", "diffphy_core.importers.bvh"):
        if importlib.util.find_spec(mod) is None:
            return f"{mod} is not in this checkout yet"
    if not WALK.exists():
        return f"mocap not found at {WALK} (shared data)"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_pipeline_ready() is not None, reason=str(_pipeline_ready()))
def test_clean_mocap_harness_end_to_end(tmp_path):
    out_path = tmp_path / "acc.json"
    rc = main(["bench", "accuracy", "--mocap", str(WALK), "--protocol", "clean", "--seconds", "0.3",
               "--window-steps", "40", "--basin-steps", "1", "--iterations", "2", "--quiet", "--json", str(out_path)])
    assert rc == 0
    out = json.loads(out_path.read_text())
    for row in ("kinematics", "physics"):
        assert set(out[row]) >= {"mpjpe_g", "mpjpe", "mpjpe_pa", "mpjpe_2d", "tv", "foot_skate_pct", "penetration_mm"}
        assert all(v is not None for v in out[row].values())
    # clean input: the retargeted kinematics sit on the mocap within the body model's fit error
    assert out["kinematics"]["mpjpe_pa"] < 60.0
    assert out["kinematics"]["mpjpe_g"] < 120.0
    assert out["kinematics"]["mpjpe_2d"] < 30.0
    # 10 frames are one stance: too few for the ground fit to be judged here (3 s of walk: ~2 deg)
    assert 0.0 <= out["ground_angle_deg"] <= 180.0
    assert out["frames"] == 10 and out["wall_s"] > 0 and "jax" in out["machine"]


@pytest.mark.skipif(not WALK.exists(), reason=f"mocap not found at {WALK} (shared data)")
def test_protocol_inputs_clean_is_the_reference_noisy_is_seeded_corruption():
    from diffphy_core import metrics

    est, ref, wfc = accuracy.make_inputs(WALK, "clean", 1.0, 0.5, seed=0)
    assert est is ref and est.fps == accuracy.VIDEO_FPS and est.n_frames == 31
    lm3, _, _ = ref.landmarks()
    # the virtual camera's world is the mocap's: z up, the feet near z = 0
    from diffphy_core.camera import transform_points

    feet = transform_points(wfc, lm3)[:, [7, 8, 9, 10], 2]
    assert -0.05 < np.nanmin(feet) < 0.1
    noisy, ref2, _ = accuracy.make_inputs(WALK, "noisy", 1.0, 0.5, seed=3)
    again, _, _ = accuracy.make_inputs(WALK, "noisy", 1.0, 0.5, seed=3)
    other, _, _ = accuracy.make_inputs(WALK, "noisy", 1.0, 0.5, seed=4)
    n3, _, _ = noisy.landmarks()
    assert metrics.mpjpe_g(n3, lm3) > 5.0  # corrupted by tens of mm, not a copy
    np.testing.assert_array_equal(np.nan_to_num(noisy.joints_3d), np.nan_to_num(again.joints_3d))
    assert not np.allclose(np.nan_to_num(noisy.joints_3d), np.nan_to_num(other.joints_3d))
    np.testing.assert_array_equal(ref2.joints_3d, ref.joints_3d)  # reference stays clean
