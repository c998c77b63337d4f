"""`diffphy bench {speed,accuracy,pose2sim,...}`: each core benchmark lives in diffphy_core/bench/<name>.py;
other packages add theirs through the `diffphy.bench` entry point (the studio's stream bench,
app/stream_bench.py), so the core never imports the app."""
from __future__ import annotations

import argparse
import importlib

BENCHES = ("speed", "accuracy", "pose2sim")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (speed, accuracy, pose2sim, studio); JSON out, table on stdout")
    bsub = p.add_subparsers(dest="bench", required=True)
    for name in BENCHES:
        importlib.import_module(f"diffphy_core.bench.{name}").register(bsub)
    from ..cli import register_plugins

    register_plugins("diffphy.bench", bsub)
