"""`diffphy import FORMAT INPUT --out est.npz` and `diffphy estimate VIDEO --out est.npz`."""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from .. import estimates
from ..importers import registry


def _progress_printer(stream=None):
    # sys.stderr looked up now, not when the module was imported: a redirected stderr (pytest's
    # capture, a caller's) must receive the bar
    stream = stream or sys.stderr
    start = time.monotonic()

    def show(done: int, total: int) -> None:
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        el = time.monotonic() - start
        eta = el / frac - el if frac > 0 else 0.0
        stream.write(f"\r[{bar:<30}] {done}/{total} frames  {el:5.1f} s, {eta:5.1f} s left")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show


def _summary(est, out) -> str:
    detected = float(np.mean(est.confidence_2d.max(1) > 0))
    return (f"wrote {out}: {est.n_frames} frames at {est.fps:g} fps ({est.n_frames / est.fps:.2f} s), "
            f"{est.convention}, {est.image_size[0]}x{est.image_size[1]} px, person detected in {100 * detected:.0f}% of frames")


def _add_common(p, video_only=False):
    p.add_argument("--out", "-o", required=not video_only, help="output estimates .npz")
    p.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="camera intrinsics in pixels (default: f = max(width, height), image centre)")
    if video_only:
        return
    p.add_argument("--fps", type=float, help="frame rate, for formats that do not store it")
    p.add_argument("--width", type=int, help="image width in pixels, for formats that do not store it")
    p.add_argument("--height", type=int, help="image height in pixels")
    p.add_argument("--joints3d", metavar="FILE", help="openpose/coco17: 3D joints (T, K, 3) in camera metres (.npy) instead of lifting")
    p.add_argument("--keypoints2d", metavar="FILE", help="h36m17: 2D keypoints (T, 17, 2|3) in pixels (.npy)")
    p.add_argument("--allow-pickle", action="store_true", help="smpl-joints: allow .pkl/.pt files (they can run code: trusted files only)")
    p.add_argument("--unit", help="length unit of the 3D input: m, cm, mm (bvh also: in, ft, cmu, or metres per unit)")
    p.add_argument("--bvh-map", metavar="MAP", help="bvh: landmark=Joint[+Joint],... for a skeleton whose names are not "
                                                    "recognised (CMU, Mixamo, SFU, Truebones, Bandai, Rokoko, Xsens, Biped are)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="convert an estimator's output (or a video, or BVH mocap) to estimates .npz",
                       description="Formats: " + "; ".join(f"{k}: {v}" for k, v in registry.FORMATS.items()))
    p.add_argument("format", choices=list(registry.FORMATS))
    p.add_argument("inputs", nargs="+", metavar="INPUT")
    _add_common(p)
    p.set_defaults(func=run_import)
    from ..importers import mediapipe_env

    e = sub.add_parser("estimate", help="estimate poses in a video with MediaPipe (= import mediapipe)",
                       description=f"MediaPipe Pose {mediapipe_env.MEDIAPIPE_VERSION} runs in an environment of its "
                                   f"own (it needs numpy<2, jax needs numpy>=2): {mediapipe_env.ENV_VAR}, default "
                                   f"{mediapipe_env.default_dir()}. The first use creates it (about 250 MB from the "
                                   f"package index, 1 GB on disk); afterwards no network is needed.")
    e.add_argument("video", nargs="?")
    e.add_argument("--setup", action="store_true",
                   help="create (or repair) the MediaPipe environment now, then estimate VIDEO if given")
    e.add_argument("--max-frames", type=int, metavar="N", help="estimate only the first N frames (a quick try)")
    _add_common(e, video_only=True)
    e.set_defaults(func=run_estimate)


def _convert(fmt, inputs, args) -> int:
    from ..importers.bvh import parse_mapping

    opt = registry.ImportOptions(
        fps=getattr(args, "fps", None), width=getattr(args, "width", None), height=getattr(args, "height", None),
        intrinsics=tuple(args.intrinsics) if args.intrinsics else None,
        joints3d=getattr(args, "joints3d", None), keypoints2d=getattr(args, "keypoints2d", None),
        allow_pickle=getattr(args, "allow_pickle", False), unit=getattr(args, "unit", None),
        bvh_map=parse_mapping(args.bvh_map) if getattr(args, "bvh_map", None) else None,
        progress=_progress_printer() if fmt == "mediapipe" else None,
    )
    est = registry.import_estimates(fmt, inputs, opt)
    estimates.save(est, args.out)
    print(_summary(est, args.out))
    return 0


def run_import(args: argparse.Namespace) -> int:
    return _convert(args.format, args.inputs, args)


def run_estimate(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..importers import mediapipe_env, mediapipe_video

    if args.setup:
        mediapipe_env.ensure(repair=True)
        print(f"MediaPipe environment: {mediapipe_env.env_dir()}")
        if args.video is None:
            return 0
    if args.video is None or args.out is None:
        raise InputError(args.video or "<video>", "`diffphy estimate` needs a video and --out.",
                         "run `diffphy estimate VIDEO --out est.npz` (or `diffphy estimate --setup` to only "
                         "create the MediaPipe environment).", "video" if args.video is None else "--out")
    if args.max_frames is not None and args.max_frames < 2:
        raise InputError(args.video, f"--max-frames {args.max_frames} is too few.", "pass 2 or more.", "--max-frames")
    est = mediapipe_video.estimate_video(args.video, tuple(args.intrinsics) if args.intrinsics else None,
                                         progress=_progress_printer(), max_frames=args.max_frames)
    estimates.save(est, args.out)
    print(_summary(est, args.out))
    return 0
