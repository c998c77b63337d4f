"""`diffphy reconstruct` end to end through the CLI: files, metric keys, one-line errors."""
import json

import numpy as np

from diffphy_core import cli
from diffphy_core.result import ReconstructionResult

KEYS = {"tv", "foot_skate_pct", "penetration_mm", "mpjpe_2d", "mpjpe_g", "mpjpe", "mpjpe_pa"}


def test_reconstruct_writes_result_and_metrics(demo_dir, tmp_path, tiny_objective, capsys):
    out = tmp_path / "run"
    rc = cli.main(["reconstruct", str(demo_dir / "estimates.npz"), "--video", str(demo_dir / "video.mp4"),
                   "--reference", str(demo_dir / "ground_truth.npz"), "--out", str(out), "--seconds", "0.5",
                   "--preset", "fast", "--window-steps", "42", "--basin-steps", "1", "--iterations", "2",
                   "--mode", "sequential"])
    assert rc == 0
    rep = json.loads((out / "metrics.json").read_text())
    for row in ("kinematics", "physics"):
        assert KEYS <= set(rep[row])
        assert all(v is None or np.isfinite(v) for v in rep[row].values())
    res = ReconstructionResult.load(out / "result.npz")
    assert res.qpos_frames.shape == (16, 71)
    assert res.settings["window_frames"] == 6 and res.settings["basin_steps"] == 1
    printed = capsys.readouterr()
    assert "wrote" in printed.out
    # the search's work, as the result stores it (a call evaluates one point or more)
    n, calls = res.settings["evaluations"], res.settings["objective_calls"]
    assert 0 < calls <= n
    assert f"{n} points evaluated in {calls} calls" in printed.out
    # and window by window: every window's calls, summing to the search's
    work = res.settings["window_work"]
    assert [r["window"] for r in work] == list(range(len(res.settings["window_starts"])))
    assert sum(r["calls"] for r in work) == calls
    assert f"windows: {len(work)} in " in printed.out
    # the demo's rendered video has no vertical lines: the feet set the ground, and both say so
    assert rep["ground_from"] == "feet" and "ground: tilt and height from the feet" in printed.err


def test_reconstruct_bad_file_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "est.npz"
    bad.write_bytes(b"not an npz")
    assert cli.main(["reconstruct", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "est.npz" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_settings_flags_default_to_the_default_preset_and_override_fields():
    """reconstruct and the benches parse the same flags (commands/settings_args)."""
    import argparse
    import dataclasses

    import pytest

    from diffphy_core import optimize
    from diffphy_core.commands import settings_args
    from diffphy_core.errors import InputError

    p = argparse.ArgumentParser()
    settings_args.add(p)
    assert settings_args.settings_from(p.parse_args([])) == optimize.PRESETS[optimize.DEFAULT_PRESET]
    s = settings_args.settings_from(p.parse_args(["--preset", "paper", "--kp", "300", "--sim-dt", "0.002",
                                                  "--dtype", "float32", "--max-contacts", "8", "--mode", "parallel"]))
    assert s == dataclasses.replace(optimize.PRESETS["paper"], kp=300.0, sim_dt_s=0.002, dtype="float32",
                                    max_contacts=8, mode="parallel")
    # a flag left out keeps the preset's value (fast joins windows softly, paper continuously)
    assert settings_args.settings_from(p.parse_args(["--w-root", "30"])) == dataclasses.replace(
        optimize.PRESETS["fast"], w_root=30.0)
    assert settings_args.settings_from(p.parse_args(["--join", "continuous"])).join == "continuous"
    assert settings_args.settings_from(p.parse_args(["--preset", "paper"])).join == "continuous"
    with pytest.raises(InputError, match="--w-image must be 0 or more"):
        settings_args.settings_from(p.parse_args(["--w-image", "-1"]))
    with pytest.raises(InputError, match="--sim-dt must be positive"):
        settings_args.settings_from(p.parse_args(["--sim-dt", "0"]))
    s = settings_args.settings_from(p.parse_args(["--basin-candidates", "4", "--line-search-trials", "3"]))
    assert (s.basin_candidates, s.line_search_trials) == (4, 3)
    with pytest.raises(InputError, match="--basin-candidates must be 0"):
        settings_args.settings_from(p.parse_args(["--basin-candidates", "-1"]))
    with pytest.raises(InputError, match="--max-contacts"):
        settings_args.settings_from(p.parse_args(["--max-contacts", "-1"]))
    assert settings_args.settings_from(p.parse_args(["--solver-iterations", "4"])).solver_iterations == 4
    with pytest.raises(InputError, match="--solver-iterations must be positive"):
        settings_args.settings_from(p.parse_args(["--solver-iterations", "0"]))


def test_settings_reach_the_simulation_options(demo_setup):
    """dtype and max_contacts are simulation options: the compiled objective must use them."""
    from diffphy_core import optimize

    s = optimize.settings_with({"dtype": "float32", "max_contacts": 6, "window_steps": 42, "sim_dt_s": 0.005})
    plan = optimize.plan_windows(demo_setup.n_frames, demo_setup.fps, s)
    obj = optimize.WindowObjective(demo_setup, s, plan)
    assert obj.options.dtype == "float32" and obj.options.max_contacts == 6
    assert obj.kernel.rollout.options.dtype == "float32"
