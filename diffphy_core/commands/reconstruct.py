"""`diffphy reconstruct ESTIMATES.npz [--video V] [--out DIR] [--reference GT.npz] ...`"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from . import settings_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="physics-based reconstruction of a clip (writes result.npz + metrics.json)")
    p.add_argument("estimates", help="KinematicEstimates .npz (see `diffphy import`)")
    p.add_argument("--video", help="the clip's video: checks the frame count, and its vertical lines (door and "
                   "window frames, walls) set the ground's tilt")
    p.add_argument("--ground-from", choices=("auto", "feet"), default="auto",
                   help="auto: the video's vertical lines where --video shows them, else the feet's still "
                        "contacts; feet: always the feet (default: auto)")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--reference", help="ground truth (KinematicEstimates .npz) for MPJPE-G/MPJPE/PA")
    settings_args.add(p)
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto", help="JAX device (gpu needs the gpu extra)")
    p.add_argument("--seconds", type=float, help="only the first S seconds of the clip")
    p.add_argument("--height", type=float, help="subject height, metres (overrides the estimate)")
    p.add_argument("--mass", type=float, help="subject mass, kg (overrides the estimate)")
    p.add_argument("--resume", action="store_true",
                   help="go on from OUT/checkpoint.npz, which a run writes after each finished window "
                        "(sequential mode), instead of starting from the first window")
    p.set_defaults(func=run)


class TerminalProgress:
    """One self-overwriting status line on stderr."""

    def __init__(self, iterations: int, basins: int, stream=None):
        self.iterations, self.basins = iterations, basins
        self._stream = stream
        self.last = 0.0

    def __call__(self, p) -> None:
        now = time.time()
        if now - self.last < 0.2 and p.iteration:
            return
        self.last = now
        frac = (p.window + min(1.0, (p.basin + p.iteration / max(1, self.iterations)) / max(1, self.basins))) / p.n_windows
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        stream = self._stream or sys.stderr  # looked up now: sys.stderr may have been replaced since import
        stream.write(f"\r[{bar}] window {p.window + 1}/{p.n_windows} basin {p.basin + 1} it {p.iteration:3d} "
                          f"loss {p.best_loss:.5g}  {p.elapsed_s:6.1f}s ")
        stream.flush()


def run(args: argparse.Namespace) -> int:
    from .. import basin, metrics, pipeline, placement, plausibility
    from .. import estimates as est_mod
    from ..body import body_from_estimates

    if args.device == "cpu":
        import jax

        jax.config.update("jax_platforms", "cpu")
    elif args.device == "gpu":
        import jax

        if jax.default_backend() != "gpu":
            from ..errors import DiffPhyError

            raise DiffPhyError("no GPU visible to JAX; install the extra: pip install -e '.[gpu]'")
    n_video = None
    if args.video:
        from .. import video

        n_video = video.probe(args.video).n_frames
    est = est_mod.load(args.estimates, n_video_frames=n_video)
    if args.seconds:
        est = est.slice(0, max(2, int(round(args.seconds * est.fps)) + 1))
    ref = None
    if args.reference:
        ref = est_mod.load(args.reference)
        if args.seconds:
            ref = ref.slice(0, est.n_frames)
    # before anything slow: implausible estimates stop here with the fix, doubtful frames are named
    for w in plausibility.check_estimates(est, args.estimates):
        print(f"warning: {w}", file=sys.stderr)
    settings = settings_args.settings_from(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    body = body_from_estimates(est, args.height, args.mass) if (args.height or args.mass) else None
    video_for_ground = args.video if args.ground_from == "auto" else None
    setup = pipeline.prepare(est, body=body, placement=settings.placement, video=video_for_ground)
    print(f"ground: {pipeline.ground_line(setup)}", file=sys.stderr)
    if settings.placement == "keypoints" and (moved := placement.correction_summary(est)):
        print(moved, file=sys.stderr)
    for w in plausibility.check_ground(setup, est, args.estimates) + plausibility.check_side_swaps(setup, est, args.estimates):
        print(f"warning: {w}", file=sys.stderr)
    bar = TerminalProgress(settings.iterations, settings.basin_steps)
    print(f"{est.n_frames} frames at {est.fps:g} fps; body {setup.body.height_m:.2f} m, {setup.body.mass_kg:.1f} kg; "
          f"prepared in {time.time() - t0:.1f}s", file=sys.stderr)
    ckpt = out / "checkpoint.npz"
    if args.resume and ckpt.exists():
        print(f"resuming from {ckpt}", file=sys.stderr)
    elif args.resume:
        print(f"no checkpoint at {ckpt}: starting from the first window", file=sys.stderr)
    res = pipeline.reconstruct(est, settings=settings, progress=bar, setup=setup, checkpoint_path=ckpt,
                               resume=args.resume)
    sys.stderr.write("\n")
    if res.settings.get("stopped"):
        print(f"warning: {res.settings['stopped']}", file=sys.stderr)
    jump = pipeline.continuity_warning(res)
    if jump:
        print(f"warning: {jump}", file=sys.stderr)
    res.save(out / "result.npz")
    ckpt.unlink(missing_ok=True)  # the result holds everything now; a stale checkpoint would mislead --resume
    rep = metrics.report(res, est, ref)
    rep["wall_s"] = time.time() - t0
    rep["ground_from"] = setup.ground_from
    rep["swapped_frames"] = res.settings.get("swapped_frames", [])
    (out / "metrics.json").write_text(json.dumps(rep, indent=2))
    print(metrics.format_table(rep) if hasattr(metrics, "format_table") else json.dumps(rep, indent=2))
    # the search's work in this process (a resumed run counts the windows it solved)
    work = basin.search_work(res.settings)
    windows = basin.window_work_line(res.settings)
    if windows:
        print(windows)
    print(f"wrote {out / 'result.npz'} and {out / 'metrics.json'} ({rep['wall_s']:.1f}s{'; ' + work if work else ''})")
    return 0
