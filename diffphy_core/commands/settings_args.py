"""Reconstruction settings on the command line, shared by `diffphy reconstruct` and the benches:
a preset (optimize.PRESETS, default optimize.DEFAULT_PRESET) with any field overridden."""
from __future__ import annotations

import argparse
import dataclasses
from typing import TYPE_CHECKING

from ..errors import InputError

if TYPE_CHECKING:
    from ..optimize import Settings

#: flag -> Settings field, for the numeric overrides that must be positive
POSITIVE = {"window_steps": "window-steps", "basin_steps": "basin-steps", "iterations": "iterations",
            "sim_dt_s": "sim-dt", "kp": "kp", "kd": "kd", "solver_iterations": "solver-iterations"}
#: the optimiser's batching (>= 0; 0 = auto)
BATCHING = {"basin_candidates": "basin-candidates", "line_search_trials": "line-search-trials"}
#: the fall guard and the PD targets' low-pass (>= 0; 0 = off)
OFF_AT_ZERO = {"guard_root_m": "guard-root-m", "guard_rounds": "guard-rounds", "target_lowpass": "target-lowpass"}
#: loss weights (>= 0)
WEIGHTS = {"w_root": "w-root", "w_joint": "w-joint", "w_image": "w-image", "w_limit": "w-limit",
           "w_slide": "w-slide", "w_smooth": "w-smooth", "w_jerk": "w-jerk",
           "w_root_vel": "w-root-vel", "w_landmark": "w-landmark"}


def add(p: argparse.ArgumentParser) -> None:
    from ..optimize import DEFAULT_PRESET, PRESETS
    from ..placement import PLACEMENTS

    paper = PRESETS["paper"]
    p.add_argument("--preset", choices=tuple(PRESETS), default=DEFAULT_PRESET,
                   help=f"(default {DEFAULT_PRESET}) fast: 5 ms steps, ~0.5 s windows, 2 basins x 15 BFGS steps, "
                        "kp 1000 / kd 20; paper: 1 ms steps, 960-step windows, 5 x 50, kp 200 / kd 5 (hours on a CPU)")
    p.add_argument("--window-steps", type=int, help=f"simulation steps per window (paper {paper.window_steps})")
    p.add_argument("--basin-steps", type=int, help=f"local searches per window (paper {paper.basin_steps})")
    p.add_argument("--basin-candidates", type=int,
                   help="local searches run together in one batched call (default 0, auto: all basins at once on "
                        "a GPU, where K cost about one; 1 on a CPU)")
    p.add_argument("--line-search-trials", type=int,
                   help="step lengths of each line search evaluated per batched call (default 0, auto: 2 on a "
                        "GPU, 1 on a CPU)")
    p.add_argument("--iterations", type=int, help=f"BFGS iterations per local search (paper {paper.iterations})")
    p.add_argument("--sim-dt", dest="sim_dt_s", type=float, help=f"simulation step, seconds (paper {paper.sim_dt_s})")
    p.add_argument("--solver-iterations", type=int,
                   help=f"Newton iterations of the contact solver per step, at most (default {paper.solver_iterations}; "
                        "the gradient through it is exact once it converges)")
    p.add_argument("--kp", type=float, help=f"PD stiffness, N m / rad (paper {paper.kp:g})")
    p.add_argument("--kd", type=float, help=f"PD damping, N m s / rad (paper {paper.kd:g})")
    for field, flag in WEIGHTS.items():
        p.add_argument(f"--{flag}", dest=field, type=float,
                       help=f"weight of the {field[2:]} loss (paper {getattr(paper, field):g})")
    p.add_argument("--target-lowpass", dest="target_lowpass", type=int,
                   help="passes of a [1, 2, 1] / 4 low-pass over frames on the PD targets (0 = off)")
    p.add_argument("--seed", type=int, help="random seed of basin hopping (default 0)")
    p.add_argument("--mode", choices=("auto", "sequential", "parallel"),
                   help="windows in order (auto, the default: one continuous simulation) or all at once (parallel: batched, soft joins that jump)")
    p.add_argument("--contact", choices=("all", "lower", "feet"),
                   help="capsules that collide with ground and boxes (fewer is faster)")
    p.add_argument("--join", choices=("continuous", "soft"),
                   help="sequential windows: continuous (each starts at its predecessor's simulated state) or "
                        "soft (its start may move off it, at a penalty: corrects drift, small jumps at joins)")
    p.add_argument("--first-guess", choices=("contact", "kinematic"),
                   help="where each window's PD targets start: contact (default; kinematic targets plus the offsets "
                        "of a contact-aware inverse dynamics) or kinematic (the kinematic targets alone)")
    p.add_argument("--warm-start", choices=("on", "off"),
                   help="start a window's PD targets on the frames it shares with the previous window from that "
                        "window's solution (default on)")
    p.add_argument("--lookahead-s", dest="lookahead_s", type=float,
                   help="seconds each window looks ahead past the next window's start (sequential; default 0.133: "
                        "4 frames at 30 fps, 8 at 60)")
    p.add_argument("--guard-root-m", type=float,
                   help="fall guard: search a window again when its simulated root leaves the kinematic root by "
                        "more than this (m; 0 = off)")
    p.add_argument("--guard-rounds", type=int,
                   help="fall guard: at most this many more local searches per window, each from its best point (0 = off)")
    p.add_argument("--placement", choices=PLACEMENTS,
                   help="where the 3D joints sit in the camera frame: keypoints (default; the translation their "
                        "2D keypoints imply, its depth smoothed over 0.6 s) or estimator (the estimates' own)")
    p.add_argument("--dtype", choices=("float64", "float32"),
                   help="precision of the simulation (float32: faster on a GPU)")
    p.add_argument("--max-contacts", type=int,
                   help="deepest contact points the simulation keeps per step (0: all)")


def settings_from(args: argparse.Namespace) -> Settings:
    """optimize.Settings from parsed arguments; a non-positive number is refused naming its flag."""
    from ..optimize import PRESETS

    given = {k: getattr(args, k, None) for k in POSITIVE}
    for name, v in given.items():
        if v is not None and v <= 0:
            raise InputError("<command line>", f"--{POSITIVE[name]} must be positive, found {v}.",
                             "pass a positive number.", name)
    weights = {k: getattr(args, k, None) for k in WEIGHTS}
    for name, v in weights.items():
        if v is not None and v < 0:
            raise InputError("<command line>", f"--{WEIGHTS[name]} must be 0 or more, found {v}.",
                             "pass a non-negative weight.", name)
    given.update({k: v for k, v in weights.items() if v is not None})
    for flags, zero in ((BATCHING, "auto"), (OFF_AT_ZERO, "off")):
        for name, flag in flags.items():
            v = getattr(args, name, None)
            if v is not None and v < 0:
                raise InputError("<command line>", f"--{flag} must be 0 ({zero}) or more, found {v}.",
                                 f"pass 0 ({zero}) or a positive value.", name)
            if v is not None:
                given[name] = v
    if (getattr(args, "max_contacts", None) or 0) < 0:
        raise InputError("<command line>", f"--max-contacts must be 0 or more, found {args.max_contacts}.",
                         "pass 0 (keep every contact) or a positive cap.", "max_contacts")
    # only what was given: a flag left out keeps the preset's value
    fixed = {k: getattr(args, k) for k in ("seed", "mode", "contact", "join", "dtype", "max_contacts", "first_guess",
                                         "placement")
             if getattr(args, k, None) is not None}
    if getattr(args, "warm_start", None) is not None:
        fixed["warm_start"] = args.warm_start == "on"
    ahead_s = getattr(args, "lookahead_s", None)
    if ahead_s is not None:
        if ahead_s < 0:
            raise InputError("<command line>", f"--lookahead-s must be 0 or more, found {ahead_s}.",
                             "pass 0 (no look-ahead) or a positive number of seconds.", "lookahead_s")
        fixed["lookahead_s"] = ahead_s
    return dataclasses.replace(PRESETS[args.preset], **fixed, **{k: v for k, v in given.items() if v is not None})
