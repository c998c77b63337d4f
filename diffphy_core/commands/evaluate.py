"""`diffphy evaluate RESULT.npz --reference REF.npz [--estimates EST.npz] --json OUT.json`.

Scores the kinematic input and the physical reconstruction of a result against a reference (3D
joints in the camera frame, a KinematicEstimates .npz such as the demo's ground_truth.npz) and,
with the estimates, against their 2D keypoints. Prints a table, writes the metrics as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .. import estimates as estimates_mod
from .. import metrics
from ..errors import InputError
from ..result import ReconstructionResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="metrics of a reconstruction (MPJPE-G/MPJPE/PA/2d, TV, foot skate, penetration)")
    p.add_argument("result", type=Path, help="result.npz written by `diffphy reconstruct`")
    p.add_argument("--reference", type=Path, default=None,
                   help="ground-truth KinematicEstimates .npz (3D joints in the camera frame)")
    p.add_argument("--estimates", type=Path, default=None,
                   help="the estimates .npz the result was made from (for the 2D error)")
    p.add_argument("--json", type=Path, default=None, help="write the metrics here")
    p.set_defaults(func=run)


def write_json(path: Path, obj: dict) -> None:
    """Atomic JSON write; NaN is refused (metrics give None where nothing is measurable)."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _load_matching(path: Path | None, n_frames: int):
    """Load an estimates file that must cover exactly the result's frames."""
    if path is None:
        return None
    est = estimates_mod.load(path)
    if est.n_frames != n_frames:
        raise InputError(path, f"has {est.n_frames} frames but the result has {n_frames}.",
                         "pass the file of the clip that was reconstructed (same start and length).", "keypoints_2d")
    return est


def run(args: argparse.Namespace) -> int:
    res = ReconstructionResult.load(args.result)
    ref = _load_matching(args.reference, res.n_frames)
    est = _load_matching(args.estimates, res.n_frames)
    rep = metrics.report(res, estimates=est, reference=ref)
    out = {
        "result": str(args.result),
        "reference": str(args.reference) if args.reference else None,
        "estimates": str(args.estimates) if args.estimates else None,
        "frames": res.n_frames, "fps": res.fps, "bad_frames": int(res.bad_frames.sum()),
        **rep,
    }
    print(metrics.format_table(rep))
    if args.json is not None:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0
