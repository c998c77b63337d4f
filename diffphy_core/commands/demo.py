"""`diffphy demo --out DIR [--seed S] [--seconds S]`: write a synthetic clip with known ground truth."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="write a synthetic demo: video.mp4, estimates.npz (with estimator-like errors), ground_truth.npz",
        description="Render a procedural motion (squat, weight shift, side step, wave) of the capsule body "
                    "filmed by a static virtual camera, and write the kinematic estimates an estimator would give "
                    "(error model of diffphy_core.synth.error_model.ErrorParams) beside the exact ground truth.")
    p.add_argument("--out", required=True, type=Path, help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the error model (default 0); same seed, same files")
    p.add_argument("--seconds", type=float, default=None, help="clip length in seconds (default: the whole motion, 3 s)")
    p.add_argument("--motion", type=Path, default=None, help="motion description JSON (default static/demo_motion.json)")
    p.add_argument("--convention", default="blazepose33", choices=("blazepose33", "coco17"),
                   help="keypoint convention of estimates.npz (default blazepose33)")
    p.add_argument("--no-video", action="store_true", help="skip rendering video.mp4")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import synth

    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "exists and is not a folder.", "pass a folder for --out.", "--out")
    paths = synth.demo.make_demo(args.out, seed=args.seed, seconds=args.seconds, motion_path=args.motion,
                            convention=args.convention, video=not args.no_video)
    for key, p in paths.items():
        print(f"{key:13s} {p}")
    return 0
