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
    assert "wrote" in capsys.readouterr().out


def test_reconstruct_bad_file_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "est.npz"
    bad.write_bytes(b"not an npz")
    assert cli.main(["reconstruct", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "est.npz" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
