"""The `diffphy demo` maker: writes video + estimates (with the error model's errors) + ground
truth of the synthetic motion, and keeps the built-in demo in its cache folder.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from .. import estimates
from ..errors import InputError
from ..estimates import KinematicEstimates
from .error_model import ErrorParams, corrupt
from .motion import DEFAULT_MOTION_PATH, clean_estimates, demo_body, demo_camera, load_motion, motion_qpos

#: bumped whenever the generator's output changes, so cached demos are regenerated
GENERATOR_VERSION = 1


def _save_with_extras(est: KinematicEstimates, path: Path, **extras) -> None:
    """estimates.save plus extra arrays (estimates.load ignores unknown keys), written atomically."""
    with _quiet_nan_means():
        estimates.validate(est, path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **est.to_npz_dict(), **{k: np.asarray(v) for k, v in extras.items()})
    os.replace(tmp, path)


@contextlib.contextmanager
def _quiet_nan_means():
    """Dropped frames are all-NaN on purpose; numpy's 'Mean of empty slice' warning about them
    during validation is noise."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Mean of empty slice", category=RuntimeWarning)
        yield


def _motion_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def make_demo(out_dir: Path | str, seed: int = 0, seconds: float | None = None, motion_path: Path | str | None = None,
              params: ErrorParams = ErrorParams(),  # noqa: B008 (a frozen dataclass: immutable)
              convention: str = "blazepose33", video: bool = True,
              progress: Callable[[int, int], None] | None = None) -> dict[str, Path]:
    """Write a synthetic demo into out_dir and return its paths:

    video.mp4 (the rendered clip), estimates.npz (what an estimator would output: `convention`
    keypoints with the error model applied, camera frame), ground_truth.npz (convention diffphy22,
    clean 3D in the camera frame and clean 2D, GT joint rotations, plus extra keys
    `world_from_camera` (4, 4) and `qpos_world` (T, 71)), demo.json (seed, seconds, camera, body).
    The motion comes from motion_path (default static/demo_motion.json) and does not depend on the
    seed; the seed drives the error model only. `progress(done, total)` is called per video frame.
    """
    spec = load_motion(motion_path)
    if seconds is not None and not (np.isfinite(seconds) and seconds * spec.fps >= 2):
        raise InputError(None, f"a demo needs at least 2 frames; {seconds} s at {spec.fps} fps is too short.",
                         f"pass --seconds >= {2 / spec.fps:.2f}.", "--seconds")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shape = demo_body(spec)
    qpos = motion_qpos(spec, shape, seconds)
    Twc, K, size = demo_camera(spec)
    paths = {"estimates": out / "estimates.npz", "ground_truth": out / "ground_truth.npz", "demo_json": out / "demo.json"}

    gt = clean_estimates(shape, qpos, Twc, K, size, spec.fps, "diffphy22", with_rotations=True)
    _save_with_extras(gt, paths["ground_truth"], world_from_camera=Twc, qpos_world=qpos)
    clean = clean_estimates(shape, qpos, Twc, K, size, spec.fps, convention)
    noisy = corrupt(clean, np.random.default_rng(int(seed)), params, Twc)
    with _quiet_nan_means():
        estimates.save(noisy, paths["estimates"])

    if video:
        from .. import render

        paths["video"] = out / "video.mp4"
        frames = render.render_frames(shape, qpos, Twc, K, size)

        def counted():
            for i, fr in enumerate(frames):
                if progress is not None:
                    progress(i + 1, len(qpos))
                yield fr

        render.write_video(paths["video"], counted(), spec.fps)
    info = {
        "generator_version": GENERATOR_VERSION, "seed": int(seed), "seconds": len(qpos) / spec.fps,
        "fps": spec.fps, "n_frames": int(len(qpos)), "convention": convention,
        "motion": {"source": spec.source, "sha256": _motion_digest(Path(spec.source))},
        "camera": {"world_from_camera": Twc.tolist(), "intrinsics_fx_fy_cx_cy_px": K.tolist(), "image_size_px": list(size),
                   "position_m": list(spec.camera["position_m"]), "look_at_m": list(spec.camera["look_at_m"])},
        "body": {"height_m": shape.height_m, "mass_kg": shape.mass_kg},
        "error_params": dataclasses.asdict(params),
        "files": {k: p.name for k, p in paths.items()},
    }
    tmp = paths["demo_json"].with_name("demo.json.tmp")
    tmp.write_text(json.dumps(info, indent=2))
    os.replace(tmp, paths["demo_json"])
    return paths


def default_cache_dir() -> Path:
    """Where the built-in demo lives: $DIFFPHY_CACHE/demo, else ~/.cache/diffphy/demo."""
    root = os.environ.get("DIFFPHY_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "diffphy") / "demo"


def _demo_is_current(d: Path) -> bool:
    try:
        info = json.loads((d / "demo.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return (info.get("generator_version") == GENERATOR_VERSION
            and info.get("motion", {}).get("sha256") == _motion_digest(DEFAULT_MOTION_PATH)
            and all((d / f).is_file() for f in ("video.mp4", "estimates.npz", "ground_truth.npz")))


def ensure_builtin_demo(cache_dir: Path | str | None = None) -> Path:
    """The built-in demo's folder (seed 0, full length), generated on first use and reused while
    the generator and static/demo_motion.json are unchanged. Built in a temporary folder and
    moved into place, so a concurrent or interrupted run never leaves a half-written demo."""
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if _demo_is_current(d):
        return d
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".demo-", dir=d.parent))
    try:
        make_demo(tmp, seed=0)
        if d.exists() and not _demo_is_current(d):
            shutil.rmtree(d, ignore_errors=True)
        try:
            os.replace(tmp, d)
        except OSError:
            if not _demo_is_current(d):  # someone else's demo won the race only if it is whole
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return d
