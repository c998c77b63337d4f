"""`diffphy bench pose2sim [DIR] --camera cam01`: a monocular reconstruction scored against a
multi-view pseudo ground truth (the way AIST++ made theirs).

DIR (default ../shared/data) holds video/pose2sim_singleperson_Calib.qca.txt, the four
video/pose2sim_singleperson_camNN.mp4 and keypoints/pose2sim_singleperson_camNN_mediapipe_pose.npz.
Input: MediaPipe Pose of one camera (the stored npz, or MediaPipe run on the video with
--run-mediapipe) with that camera's calibrated intrinsics. Reference: the BlazePose keypoints of all
four views, DLT-triangulated with confidence weights (triangulate.py) and expressed in the input
camera's frame (a 'blazepose33' KinematicEstimates). MPJPE-2d is against the input's own 2D.

ground_angle_deg: angle between the estimated ground's normal (result.scene) and the
calibration's vertical, both in the camera frame (target <= 3 deg). The ground's tilt comes from
the camera's video, as `diffphy reconstruct --video` takes it (its vertical lines,
image_vertical.py), or with --ground-from feet from the feet alone; ground_from says which.
ground_height_m: height of the estimated ground in the calibration world, assuming the two planes are parallel (the subject
stands on a raised platform, so about the triangulated feet's height is right, not 0).
reference_floor_tilt_deg: tilt of a plane through the lowest triangulated foot keypoints (about
1 deg on the Pose2Sim clip: the platform is level, so the calibration's vertical is the truth).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import metrics, skeleton, triangulate
from ..errors import InputError
from ..estimates import KinematicEstimates
from .accuracy import (
    add_settings_args,
    machine_string,
    make_settings,
    reconstruct_and_score,
    up_angle_deg,
    write_and_print,
)

if TYPE_CHECKING:
    from ..optimize import Settings

CALIB = "video/pose2sim_singleperson_Calib.qca.txt"
KEYPOINTS = "keypoints/pose2sim_singleperson_{cam}_mediapipe_pose.npz"
VIDEO = "video/pose2sim_singleperson_{cam}.mp4"
FOOT_KEYPOINTS = ("left_heel", "right_heel", "left_foot_index", "right_foot_index")


def default_data_dir() -> Path:
    """../shared/data next to the working directory, else next to this checkout."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        d = base.parent / "shared" / "data"
        if d.is_dir():
            return d
    return Path.cwd().parent / "shared" / "data"


def view_estimates(data_dir: Path, cams: dict, run_mediapipe: bool = False, quiet: bool = True) -> dict:
    """{camera: KinematicEstimates} of every calibrated view, with the calibration's intrinsics."""
    from ..importers import mediapipe_video

    out = {}
    for name, cam in cams.items():
        if run_mediapipe:
            src = data_dir / VIDEO.format(cam=name)
            out[name] = mediapipe_video.estimate_video(src, intrinsics=cam.intrinsics)
        else:
            src = data_dir / KEYPOINTS.format(cam=name)
            if not src.exists():
                raise InputError(src, f"MediaPipe keypoints of {name} not found.",
                                 "pass the data folder that holds keypoints/ and video/, or --run-mediapipe.")
            out[name] = mediapipe_video.load_mediapipe_npz(src, intrinsics=cam.intrinsics)
    n = {k: v.n_frames for k, v in out.items()}
    if len(set(n.values())) != 1:
        raise InputError(data_dir, f"the views have different frame counts {n}.",
                         "use keypoints of the same synchronised clip for every camera.")
    return out


def reference_estimates(points_w: np.ndarray, n_views: np.ndarray, cam: triangulate.CalibratedCamera,
                        fps: float, image_size: tuple[int, int]) -> KinematicEstimates:
    """Triangulated BlazePose points (T, 33, 3) world -> 'blazepose33' estimates in cam's frame.

    Points seen by fewer than 2 views are NaN with confidence 0; the 2D are the reference's own
    projection into cam.
    """
    pts_c = triangulate.to_camera(points_w, cam)
    ok = (n_views >= 2) & np.isfinite(pts_c).all(-1)
    pts_c = np.where(ok[..., None], pts_c, np.nan)
    from .. import camera

    uv = np.where(ok[..., None], camera.project(np.nan_to_num(pts_c, nan=1.0), cam.intrinsics), np.nan)
    return KinematicEstimates(fps=float(fps), image_size=tuple(image_size), intrinsics=cam.intrinsics,
                              convention="blazepose33", keypoints_2d=uv, confidence_2d=ok.astype(float),
                              joints_3d=pts_c)


def floor_tilt_deg(foot_points_w: np.ndarray, lowest_fraction: float = 0.3) -> float | None:
    """Tilt (degrees) from the calibration's horizontal of the least-squares plane through the
    lowest `lowest_fraction` of the triangulated foot keypoints (N, 3) world: checks that the floor
    the subject stands on is parallel to the calibration's z = 0 (a raised platform, but level)."""
    p = foot_points_w[np.isfinite(foot_points_w).all(-1)]
    if p.shape[0] < 10:
        return None
    low = p[p[:, 2] <= np.quantile(p[:, 2], lowest_fraction)]
    n = np.linalg.svd(low - low.mean(0))[2][-1]
    return float(np.degrees(np.arccos(min(1.0, abs(n[2])))))


def ground_height_m(world_from_camera: np.ndarray, cam: triangulate.CalibratedCamera) -> float:
    """Height of the estimated ground in the calibration world (parallel planes assumed): the camera
    is world_from_camera[2, 3] above the estimated ground and center_m[2] above the calibration's."""
    return float(cam.center_m[2] - np.asarray(world_from_camera)[2, 3])


def run_pose2sim(data_dir: Path, camera_name: str, settings: Settings, frames: tuple[int, int] | None = None,
                 run_mediapipe: bool = False, quiet: bool = False, kinematics_only: bool = False,
                 result_path: Path | str | None = None, ground_from: str = "auto") -> dict:
    t0 = time.perf_counter()
    data_dir = Path(data_dir)
    cams = triangulate.load_qca(data_dir / CALIB)
    if camera_name not in cams:
        raise InputError(data_dir / CALIB, f"has no camera {camera_name!r}.", f"use one of {sorted(cams)}.", "camera")
    views = view_estimates(data_dir, cams, run_mediapipe)
    if frames is not None:
        views = {k: v.slice(*frames) for k, v in views.items()}
    names = list(cams)
    uv = np.stack([views[n].keypoints_2d for n in names])
    conf = np.stack([views[n].confidence_2d for n in names])
    pts_w, n_views, err = triangulate.triangulate(uv, conf, [cams[n] for n in names])
    cam = cams[camera_name]
    est = views[camera_name]
    ref = reference_estimates(pts_w, n_views, cam, est.fps, est.image_size)
    video = data_dir / VIDEO.format(cam=camera_name) if ground_from == "auto" else None
    if video is not None and not video.exists():
        raise InputError(video, f"the video of {camera_name} is missing (its vertical lines set the ground).",
                         "pass the data folder that holds video/, or --ground-from feet.", "video")
    rep, scene, rec_s = reconstruct_and_score(est, settings, est, ref, quiet, kinematics_only, result_path, video)
    feet = [skeleton.BLAZEPOSE33.index(k) for k in FOOT_KEYPOINTS]
    foot_z = np.nanmin(pts_w[:, feet, 2], axis=1)
    return {
        "benchmark": "pose2sim", "camera": camera_name, "data_dir": str(data_dir),
        "source": "mediapipe (run)" if run_mediapipe else "mediapipe npz",
        "fps": est.fps, "frames": est.n_frames, "frame_range": list(frames) if frames else None,
        "settings": dataclasses.asdict(settings),
        "input": metrics.estimates_metrics(est, ref),
        **rep,
        "kinematics_only": kinematics_only,
        "ground_angle_deg": up_angle_deg(scene.world_from_camera, cam.R[:, 2]),
        "ground_height_m": ground_height_m(scene.world_from_camera, cam),
        "foot_height_m": float(np.nanmedian(foot_z)) if np.isfinite(foot_z).any() else None,
        "reference_floor_tilt_deg": floor_tilt_deg(pts_w[:, feet].reshape(-1, 3)),
        "triangulation_median_px": float(np.nanmedian(err)) if np.isfinite(err).any() else None,
        "reconstruct_s": rec_s, "wall_s": time.perf_counter() - t0, "machine": machine_string(),
    }


def _frames(s: str | None):
    if s is None:
        return None
    try:
        a, b = (int(v) for v in s.split(":"))
    except ValueError:
        raise InputError("<command line>", f"--frames {s!r} is not START:STOP.", "write e.g. --frames 0:60.", "frames") from None
    if not 0 <= a < b - 1:
        raise InputError("<command line>", f"--frames {s!r} needs 0 <= START < STOP - 1.", "write e.g. --frames 0:60.", "frames")
    return a, b


def _m(v) -> str:
    return "–" if v is None else f"{v:.3f} m"


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("pose2sim", help="monocular reconstruction vs a 4-view triangulated pseudo ground truth")
    p.add_argument("data_dir", type=Path, nargs="?", default=None, help="folder with video/ and keypoints/ (default ../shared/data)")
    p.add_argument("--camera", default="cam01", help="the camera whose keypoints are the monocular input")
    p.add_argument("--frames", default=None, help="START:STOP frames of the clip (default all)")
    p.add_argument("--run-mediapipe", action="store_true", help="run MediaPipe on the videos instead of reading the npz files")
    p.add_argument("--ground-from", choices=("auto", "feet"), default="auto",
                   help="auto: the ground's tilt from the camera's video (its vertical lines), else the feet; "
                        "feet: from the feet's still contacts only (default: auto)")
    add_settings_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    settings = make_settings(args)
    data_dir = args.data_dir if args.data_dir is not None else default_data_dir()
    out = run_pose2sim(data_dir, args.camera, settings, _frames(args.frames), args.run_mediapipe, args.quiet,
                       args.kinematics_only, args.result, args.ground_from)
    write_and_print(out, args.json,
                    f"pose2sim: {out['camera']}, {out['frames']} frames @ {out['fps']:g} fps, ground "
                    f"{out['ground_angle_deg']:.2f} deg off the vertical (tilt from the {out['ground_from']}), at {_m(out['ground_height_m'])} "
                    f"(feet {_m(out['foot_height_m'])}), {out['wall_s']:.0f} s on {out['machine']}")
    return 0
