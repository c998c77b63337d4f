"""`diffphy bench {speed,accuracy,pose2sim}`: each benchmark lives in diffphy_core/bench/<name>.py."""
from __future__ import annotations

import importlib

BENCHES = ("speed", "accuracy", "pose2sim")


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (speed, accuracy, pose2sim); JSON out, table on stdout")
    bsub = p.add_subparsers(dest="bench", required=True)
    for name in BENCHES:
        importlib.import_module(f"diffphy_core.bench.{name}").register(bsub)
