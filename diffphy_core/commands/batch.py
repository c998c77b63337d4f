"""`diffphy batch INPUT_DIR_OR_LIST --out DIR [--workers N] [--address RAY_ADDRESS] [settings flags]`"""
from __future__ import annotations

import argparse
import sys

from . import settings_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch", help="reconstruct every clip of a folder or list (result.npz + metrics.json each, summary.csv)",
        description="Reconstruct many clips with one set of settings. A clip is an estimates .npz; its video "
                    "(<stem>.mp4, or video.mp4 beside the only estimates of a folder) checks the frame count and "
                    "a reference (<stem>.ground_truth.npz, or ground_truth.npz likewise) adds MPJPE metrics. "
                    "A rerun skips clips already done with the same inputs, settings and version.")
    p.add_argument("input", help="a folder (searched recursively for .npz estimates), a list file (one path per "
                                 "line) or one estimates .npz")
    p.add_argument("--out", required=True, help="output folder: OUT/<clip>/result.npz, metrics.json; OUT/summary.csv")
    p.add_argument("--workers", type=int,
                   help="clips at a time: 1 (the default) runs them one by one in this process; N > 1 starts a "
                        "local Ray with N workers (needs the cluster extra). With --address: at most N at a time")
    p.add_argument("--address",
                   help="join a running Ray cluster (`ray start --head` on one machine, `ray start "
                        "--address=HEAD:6379` on the others; 'auto' finds the local one): one clip per CPU, or per "
                        "GPU where the cluster has GPUs")
    p.add_argument("--compile-turn", choices=("on", "off"), default="on",
                   help="on (default): on a cold compile cache the Ray workers of a machine compile one at a time, "
                        "the first fills the cache and the others load from it (one compile instead of N); off: "
                        "each compiles at once (sooner on a machine with cores to spare)")
    settings_args.add(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import batch
    from ..errors import InputError

    if args.workers is not None and args.workers < 1:
        raise InputError("<command line>", f"--workers must be 1 or more, found {args.workers}.",
                         "pass the number of clips to run at a time.", "--workers")
    settings = settings_args.settings_from(args)
    rows = batch.run_batch(args.input, args.out, settings, workers=args.workers, address=args.address,
                           compile_turn=args.compile_turn == "on")
    n = {s: sum(r["status"] == s for r in rows) for s in batch.STATUSES}
    for r in rows:
        if r["status"] == "failed":
            print(f"failed: {r['clip']}: {r.get('error')}", file=sys.stderr)
    print(f"{n['done']} done, {n['failed']} failed, {n['skipped']} skipped; wrote {args.out}/summary.csv "
          f"and summary.json")
    return 1 if n["failed"] else 0
