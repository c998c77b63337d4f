"""`diffphy export RESULT.npz --format bvh|glb|mjcf|npz --out FILE [--source physics|kinematics] [--fps N]`.

Writes the reconstructed motion for other tools: BVH (Blender, MotionBuilder), GLB (any glTF
viewer, Blender), MJCF + qpos (MuJoCo), npz + CSV (analysis). Prints the files written.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..export import EXPORTERS, SUFFIX
from ..export.frames import check_fps, output_times
from ..result import ReconstructionResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a result as BVH, GLB (glTF), MJCF + qpos, or npz + CSV")
    p.add_argument("result", type=Path, help="result.npz written by `diffphy reconstruct`")
    p.add_argument("--format", choices=sorted(EXPORTERS), default=None,
                   help="output format (default: from the --out file ending: .bvh .glb .xml .npz)")
    p.add_argument("--out", type=Path, required=True, help="output file (companion files are written beside it)")
    p.add_argument("--source", choices=("physics", "kinematics"), default="physics",
                   help="the simulated motion (default) or the kinematic input track")
    p.add_argument("--fps", type=float, default=None, help="resample to this frame rate (default: the video's)")
    p.set_defaults(func=run)


def resolve_format(fmt: str | None, out: Path) -> tuple[str, Path]:
    """Pick the format from --format or the file ending, and give the output its proper ending."""
    by_suffix = {s: f for f, s in SUFFIX.items()}
    suffix = out.suffix.lower()
    if fmt is None:
        if suffix not in by_suffix:
            raise InputError(out, f"the format cannot be told from the file ending '{out.suffix}'.",
                             f"pass --format ({', '.join(sorted(EXPORTERS))}) or end the name in "
                             f"{', '.join(sorted(by_suffix))}.", "--out")
        return by_suffix[suffix], out
    if suffix == "":
        return fmt, out.with_suffix(SUFFIX[fmt])
    if suffix != SUFFIX[fmt]:
        raise InputError(out, f"ends in '{out.suffix}' but --format {fmt} writes a '{SUFFIX[fmt]}' file.",
                         f"name the output {out.stem}{SUFFIX[fmt]}, or pick the format that matches.", "--out")
    return fmt, out


def run(args: argparse.Namespace) -> int:
    fmt, out = resolve_format(args.format, Path(args.out))
    fps = check_fps(args.fps, "--fps")
    res = ReconstructionResult.load(args.result)
    try:
        files = EXPORTERS[fmt](res, out, source=args.source, fps=fps)
    except OSError as e:
        raise InputError(out, f"cannot be written ({e.strerror or e}).",
                         "choose a folder you can write to, with free space.", "--out") from None
    n_out = len(output_times(res.n_frames, res.fps, fps))
    print(f"exported the {args.source} track ({n_out} frames at {fps or res.fps:g} fps) as {fmt}:")
    for f in files:
        print(f"  {f}")
    return 0
