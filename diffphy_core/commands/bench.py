"""`diffphy bench {speed,accuracy,pose2sim,studio}`: each benchmark lives in diffphy_core/bench/<name>.py,
except the studio's stream bench, which drives the app (app/stream_bench.py) and is imported only
when asked for, so the core runs without the app's dependencies."""
from __future__ import annotations

import importlib

BENCHES = ("speed", "accuracy", "pose2sim")


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (speed, accuracy, pose2sim, studio); JSON out, table on stdout")
    bsub = p.add_subparsers(dest="bench", required=True)
    for name in BENCHES:
        importlib.import_module(f"diffphy_core.bench.{name}").register(bsub)
    try:
        from app import stream_bench
    except ImportError:  # the core installed without the studio
        return
    stream_bench.register(bsub)
