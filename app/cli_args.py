"""The studio's command-line options, shared by `diffphy studio` (app/cli.py) and `diffphy-studio`
(app/main.py). No viser here, so `diffphy --help` stays light."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--video", type=Path, help="video of the clip (optional: keypoints show on grey without it)")
    p.add_argument("--estimates", type=Path, help="kinematic estimates .npz (README 'Formats')")
    p.add_argument("--project", type=Path, help="project folder (created from --video/--estimates, or reopened)")
    p.add_argument("--reference", type=Path,
                   help="ground truth of the clip (KinematicEstimates .npz, 3D joints in the camera frame, same frames) "
                        "for the MPJPE rows of the metrics")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (the next free one is used if taken)")
    p.add_argument("--token", default=None, help="access token required from browsers (open URL?token=T once)")
    p.add_argument("--max-upload-mb", type=float, default=500.0, help="largest accepted upload, MB (default 500)")
