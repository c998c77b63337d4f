"""`diffphy bench accuracy --mocap FILE.bvh --protocol clean|noisy ...`: accuracy on motion capture.

The mocap's landmarks, resampled to VIDEO_FPS (or `--fps`), are seen by a virtual static camera
(importers.bvh.mocap_to_estimates): that gives clean 3D (camera frame) and 2D estimates. Protocol
`clean` reconstructs from them directly (the paper's "mocap as input" experiment); `noisy` first
corrupts them with the error model synth.error_model.corrupt (seeded). Either way the clean estimates are the
reference for the 3D errors and their 2D keypoints for MPJPE-2d (the true image positions, not the
corrupted ones). The ground is estimated by the pipeline (eq. 1) as for a video; its angle to the
mocap's true vertical is reported as ground_angle_deg.

Also holds the helpers the pose2sim benchmark shares: settings flags, machine string, JSON out.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import basin, ground, metrics
from ..errors import DiffPhyError, InputError

if TYPE_CHECKING:
    from ..estimates import KinematicEstimates
    from ..optimize import Settings
    from ..scene import Scene

#: estimates are made at a video's frame rate, whatever the mocap's
VIDEO_FPS = 30.0


# ---------------------------------------------------------------- shared helpers
def add_settings_args(p: argparse.ArgumentParser) -> None:
    """Reconstruction settings of a benchmark (commands/settings_args: the same flags as
    `diffphy reconstruct`), plus the benches' output flags."""
    from ..commands import settings_args

    settings_args.add(p)
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--result", type=Path, default=None,
                   help="also write the reconstruction here (result.npz: open it with `diffphy evaluate` or export it)")
    p.add_argument("--kinematics-only", action="store_true",
                   help="stop before the physics (body, ground and retargeted input only; fast)")


def _require(module: str, why: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            raise DiffPhyError(f"{why} needs {module}, which is not in this installation.") from None
        raise


def make_settings(args: argparse.Namespace) -> Settings:
    _require("diffphy_core.optimize", "the benchmark")
    from ..commands import settings_args

    return settings_args.settings_from(args)


def machine_string() -> str:
    """Platform, CPU model and core count, and the JAX accelerator if any."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    parts = [platform.platform(), f"{cpu} x{os.cpu_count()}"]
    try:
        import jax

        dev = jax.devices()[0]
        parts.append(f"jax {jax.__version__} {dev.platform}" + ("" if dev.platform == "cpu" else f" {dev.device_kind}"))
    except Exception as e:  # no usable backend: say so instead of failing the benchmark
        parts.append(f"jax unavailable ({type(e).__name__})")
    return ", ".join(parts)


def reconstruct_and_score(est: KinematicEstimates, settings: Settings, estimates_2d: KinematicEstimates | None,
                          reference: KinematicEstimates | None, quiet: bool = False, kinematics_only: bool = False,
                          result_path: Path | str | None = None, video: Path | str | None = None,
                          ) -> tuple[dict, Scene, float]:
    """Run the lead's pipeline on est and score it: (report, scene, seconds).

    kinematics_only stops after pipeline.prepare (body, ground, retargeting: no physics), for quick
    checks of the ground and the kinematic input; the report's "physics" is then None.
    video: the clip's video, whose vertical lines set the ground's tilt (pipeline.prepare).
    """
    pipeline = _require("diffphy_core.pipeline", "the benchmark")

    seen = {"first_s": None}

    def progress(p):
        # compile time shows as the wait for the first evaluation; evaluations count points (rows)
        if seen["first_s"] is None:
            seen["first_s"] = p.elapsed_s
        if not quiet:
            print(f"\rwindow {p.window + 1}/{p.n_windows} basin {p.basin + 1} it {p.iteration} ev {p.evaluations} "
                  f"loss {p.best_loss:.4g} ({p.elapsed_s:.0f} s)   ", end="", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    setup = pipeline.prepare(est, placement=settings.placement, video=video)
    if kinematics_only:
        from ..side_swaps import as_read

        estimates_2d = as_read(estimates_2d, setup.swapped_frames)  # as metrics.report reads them
        rep = {"kinematics": metrics.track_metrics(setup.body, setup.kin_qpos_frames, setup.kin_landmarks_world,
                                                   setup.scene, estimates_2d, reference, setup.bad_frames),
               "physics": None, "ground_from": setup.ground_from,
               "swapped_frames": int(np.sum(setup.swapped_frames))}
        return rep, setup.scene, time.perf_counter() - t0
    res = pipeline.reconstruct(est, settings=settings, progress=progress, cancel=None, setup=setup)
    if not quiet:
        print(file=sys.stderr)
    if result_path is not None:
        res.save(result_path)
    rep = metrics.report(res, estimates=estimates_2d, reference=reference)
    rep["first_evaluation_s"] = seen["first_s"]
    # the search's work, in all and window by window (basin.search_work, basin.window_work_line)
    for key in ("evaluations", "objective_calls", "window_work", "guarded_windows"):
        rep[key] = res.settings.get(key)
    rep["ground_from"] = setup.ground_from
    rep["swapped_frames"] = int(np.sum(setup.swapped_frames))  # sides exchanged back (side_swaps)
    return rep, res.scene, time.perf_counter() - t0


def up_angle_deg(world_from_camera: np.ndarray, true_up_in_camera: np.ndarray) -> float:
    """Angle (degrees) between an estimated world's z axis, seen from the camera, and a true up vector
    given in the camera frame. world_from_camera maps camera points to the world, so its rotation's
    third row is the world z axis in camera coordinates."""
    up_est = ground.up_in_camera(world_from_camera)
    up_true = np.asarray(true_up_in_camera, np.float64)
    c = float(up_est @ up_true / (np.linalg.norm(up_est) * np.linalg.norm(up_true)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def write_and_print(out: dict, json_path: Path | str | None, title: str) -> None:
    from ..commands.evaluate import write_json

    print(title)
    print(metrics.format_table(out))
    work = basin.search_work(out)
    if work:
        print(f"search: {work}, the first done at {out.get('first_evaluation_s') or 0.0:.1f} s")
    windows = basin.window_work_line(out)
    if windows:
        print(windows)
    if json_path is not None:
        write_json(json_path, out)
        print(f"wrote {json_path}")


# ---------------------------------------------------------------- mocap input
def resample_landmarks(landmarks: np.ndarray, fps: float, start_s: float, seconds: float,
                       out_fps: float = VIDEO_FPS) -> np.ndarray:
    """Cut [start_s, start_s + seconds] out of (T, J, 3) landmarks at fps and resample it to out_fps
    by linear interpolation in time. Frame i of the output is at start_s + i / out_fps."""
    T = landmarks.shape[0]
    duration = (T - 1) / fps
    if start_s < 0 or start_s >= duration:
        raise InputError("<command line>", f"--start-s {start_s} is outside the motion (0 to {duration:.2f} s).",
                         "pick a start time inside the clip.", "start_s")
    n = int(np.floor(min(seconds, duration - start_s) * out_fps + 1e-9)) + 1
    if seconds <= 0 or n < 4:
        raise InputError("<command line>", f"--seconds {seconds} gives {n} frames at {out_fps:g} fps.",
                         f"ask for at least {4 / out_fps:.2f} s inside the clip.", "seconds")
    x = (start_s + np.arange(n) / out_fps) * fps
    i0 = np.minimum(np.floor(x).astype(int), T - 2)
    u = (x - i0)[:, None, None]
    return landmarks[i0] * (1 - u) + landmarks[i0 + 1] * u


def mocap_estimates(path: Path | str, start_s: float, seconds: float, fps: float = VIDEO_FPS,
                    ) -> tuple[KinematicEstimates, np.ndarray]:
    """(clean estimates in the virtual camera, its world_from_camera) of a BVH clip at fps (Hz)."""
    if not (np.isfinite(fps) and fps > 0):
        raise InputError("<command line>", f"--fps {fps} is not a frame rate.", "give a positive number of frames per second.",
                         "fps")
    bvh = _require("diffphy_core.importers.bvh", "the accuracy benchmark")
    motion = bvh.load_bvh(path)
    lm, mocap_fps = bvh.bvh_landmarks_world(motion)
    lm_out = resample_landmarks(np.asarray(lm, np.float64), float(mocap_fps), start_s, seconds, out_fps=fps)
    est, world_from_camera = bvh.mocap_to_estimates(lm_out, fps)
    return est, np.asarray(world_from_camera, np.float64)


def corrupt(clean: KinematicEstimates, seed: int, world_from_camera: np.ndarray) -> KinematicEstimates:
    """synth.error_model.corrupt with its default error model, in the mocap's world (its floor and up axis)."""
    error_model = _require("diffphy_core.synth.error_model", "the noisy protocol")
    return error_model.corrupt(clean, np.random.default_rng(seed), error_model.ErrorParams(),
                               world_from_camera=world_from_camera)


def make_inputs(mocap: Path, protocol: str, seconds: float, start_s: float, seed: int, fps: float = VIDEO_FPS,
                ) -> tuple[KinematicEstimates, KinematicEstimates, np.ndarray]:
    """(input estimates, clean reference estimates, the mocap's world_from_camera) of a protocol."""
    if protocol not in ("clean", "noisy"):
        raise InputError("<command line>", f"unknown protocol {protocol!r}.", "use clean or noisy.", "protocol")
    clean, world_from_camera = mocap_estimates(mocap, start_s, seconds, fps)
    est = clean if protocol == "clean" else corrupt(clean, seed, world_from_camera)
    return est, clean, world_from_camera


def run_accuracy(mocap: Path, protocol: str, seconds: float, start_s: float, settings: Settings, quiet: bool = False,
                 kinematics_only: bool = False, result_path: Path | str | None = None, fps: float = VIDEO_FPS) -> dict:
    t0 = time.perf_counter()
    est, clean, world_from_camera = make_inputs(mocap, protocol, seconds, start_s, settings.seed, fps)
    rep, scene, rec_s = reconstruct_and_score(est, settings, clean, clean, quiet, kinematics_only, result_path)
    true_up = ground.up_in_camera(world_from_camera)  # the mocap's z axis in the camera frame
    return {
        "benchmark": "accuracy", "protocol": protocol, "mocap": Path(mocap).name, "start_s": start_s,
        "seconds": seconds, "fps": fps, "frames": clean.n_frames,
        "settings": dataclasses.asdict(settings),
        "input": metrics.estimates_metrics(est, clean),
        **rep,
        "kinematics_only": kinematics_only,
        "ground_angle_deg": up_angle_deg(scene.world_from_camera, true_up),
        "reconstruct_s": rec_s, "wall_s": time.perf_counter() - t0, "machine": machine_string(),
    }


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("accuracy", help="accuracy on motion capture seen by a virtual camera (clean or noisy input)")
    p.add_argument("--mocap", type=Path, required=True, help="BVH motion capture file")
    p.add_argument("--protocol", choices=("clean", "noisy"), default="clean",
                   help="clean: the mocap's own 2D/3D as input; noisy: corrupted by synth.error_model.corrupt (--seed)")
    p.add_argument("--seconds", type=float, default=2.0, help="length of the clip to reconstruct (s)")
    p.add_argument("--start-s", type=float, default=1.0,
                   help="start of the clip in the mocap (s); the default skips the first second, where CMU files "
                        "often hold a glitch (cmu_02_01: the feet jump 6 cm between frames 0 and 1)")
    p.add_argument("--fps", type=float, default=VIDEO_FPS,
                   help=f"frame rate (Hz) the mocap is resampled to and filmed at (default {VIDEO_FPS:g}); the same "
                        "clip at two rates shows whether a reconstruction depends on the frame rate")
    add_settings_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    settings = make_settings(args)
    out = run_accuracy(args.mocap, args.protocol, args.seconds, args.start_s, settings, args.quiet,
                       args.kinematics_only, args.result, args.fps)
    write_and_print(out, args.json,
                    f"accuracy: {out['mocap']} {out['protocol']}, {out['frames']} frames @ {out['fps']:g} fps, "
                    f"ground {out['ground_angle_deg']:.2f} deg off, {out['wall_s']:.0f} s on {out['machine']}")
    return 0
