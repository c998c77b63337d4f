"""The numbers the README quotes for the default settings are the code's: each phrase is read from
README.md and compared with optimize.PRESETS[DEFAULT_PRESET] (and the paper preset where quoted)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from diffphy_core import optimize

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
FAST = optimize.PRESETS[optimize.DEFAULT_PRESET]
PAPER = optimize.PRESETS["paper"]


def _one(pattern: str) -> re.Match:
    found = list(re.finditer(pattern, README, re.S))
    assert found, f"README no longer says {pattern!r}"
    return found[0]


def test_the_default_preset_is_the_one_the_readme_names():
    assert optimize.DEFAULT_PRESET == "fast"
    assert "`--preset fast`\n(the default" in README


@pytest.mark.parametrize("pattern, expected", [
    (r"(\d+) ms steps, ~0\.5 s windows", lambda m: float(m[1]) / 1000 == FAST.sim_dt_s),
    (r"(\d+) basins × (\d+) BFGS\s+iterations", lambda m: (int(m[1]), int(m[2])) == (FAST.basin_steps, FAST.iterations)),
    (r"PD gains kp (\d+) / kd (\d+)", lambda m: (float(m[1]), float(m[2])) == (FAST.kp, FAST.kd)),
    (r"root weight (\d+), joint weight (\d+)", lambda m: (float(m[1]), float(m[2])) == (FAST.w_root, FAST.w_joint)),
    (r"fall guard at (\d+) cm with (\d+)\s+more searches",
     lambda m: (float(m[1]) / 100, int(m[2])) == (FAST.guard_root_m, FAST.guard_rounds)),
    (r"`fast` weights ([\d.]+) / ([\d.]+) / ([\d.]+) / ([\d.]+), the paper's\s+([\d.]+) / ([\d.]+) / ([\d.]+) / ([\d.]+)",
     lambda m: [float(v) for v in m.groups()] == [FAST.w_root, FAST.w_joint, FAST.w_image, FAST.w_limit,
                                                  PAPER.w_root, PAPER.w_joint, PAPER.w_image, PAPER.w_limit]),
    (r"`fast`: kp (\d+), kd (\d+);\s+`paper`: (\d+) / (\d+)",
     lambda m: [float(v) for v in m.groups()] == [FAST.kp, FAST.kd, PAPER.kp, PAPER.kd]),
    (r"looks ([\d.]+) s past the next window's start", lambda m: float(m[1]) == round(FAST.lookahead_s, 3)),
    (r"`--w-landmark`, weight (\d+)", lambda m: float(m[1]) == FAST.w_landmark),
    (r"more than (\d+) cm at any of its frames is searched again, up to (\d+) more local",
     lambda m: (float(m[1]) / 100, int(m[2])) == (FAST.guard_root_m, FAST.guard_rounds)),
    (r"solver runs up to (\d+) iterations per step", lambda m: int(m[1]) == FAST.solver_iterations),
    (r"passes of \[1, 2, 1\] / 4 \((\d+) in `fast`, none in `paper`\)",
     lambda m: (int(m[1]), PAPER.target_lowpass) == (FAST.target_lowpass, 0)),
    (r"the paper's\s+1 ms steps, (\d+)-step windows, (\d+) × (\d+), kp (\d+) / kd (\d+)",
     lambda m: [float(v) for v in m.groups()] == [PAPER.window_steps, PAPER.basin_steps, PAPER.iterations,
                                                  PAPER.kp, PAPER.kd]),
])
def test_a_quoted_default_matches_the_code(pattern, expected):
    m = _one(pattern)
    assert expected(m), f"README says {m[0]!r}, which is not what optimize.PRESETS holds"
