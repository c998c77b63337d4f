"""Helpers shared by the importers: reading array files safely, length-unit detection, intrinsics
(placing root-relative poses from their 2D keypoints is placement.smoothed_translations).

Units: metres for 3D, pixels for 2D; intrinsics are (fx, fy, cx, cy) in pixels.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .. import camera
from ..errors import InputError

#: length units an importer accepts (`--unit`), as metres per unit
UNIT_SCALE_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def require_file(path: Path | str) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found.", "check the path.")
    if not path.is_file():
        raise InputError(path, "is a folder, not a file.", "pass the file itself.")
    return path


def load_arrays(path: Path | str, allow_pickle: bool = False) -> dict[str, np.ndarray]:
    """Read a .npy (key 'arr_0') or .npz file into a dict of arrays, never unpickling.

    Raises InputError for unreadable files and for pickled content (object arrays).
    """
    path = require_file(path)
    try:
        obj = np.load(path, allow_pickle=allow_pickle)
        if isinstance(obj, np.lib.npyio.NpzFile):
            with obj as z:
                out = {k: z[k] for k in z.files}
        else:
            out = {"arr_0": np.asarray(obj)}
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise InputError(path, "contains pickled Python objects (an object array or a dict saved with np.save).",
                             "save plain numeric arrays (np.save / np.savez), or convert the dict to arrays first.") from None
        raise InputError(path, f"is not a readable .npy/.npz file ({e}).", "pass a NumPy .npy or .npz file.") from None
    except Exception as e:  # BadZipFile, OSError, EOFError, UnpicklingError...
        raise InputError(path, f"is not a readable .npy/.npz file ({type(e).__name__}: {e}).",
                         "pass a NumPy .npy or .npz file.") from None
    return out


def numeric(a: object, path: Path | str, field: str, ndim: int | None = None, last: tuple[int, ...] | None = None) -> np.ndarray:
    """Convert to float64, checking the dtype is numeric and the shape's rank/trailing dims."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise InputError(path, f"expected numbers, found dtype {arr.dtype}.", f"store '{field}' as a numeric array.", field)
    arr = arr.astype(np.float64)
    if ndim is not None and arr.ndim != ndim:
        raise InputError(path, f"expected a {ndim}-D array, found shape {arr.shape}.",
                         f"store '{field}' with {ndim} dimensions.", field)
    if last is not None and tuple(arr.shape[arr.ndim - len(last):]) != tuple(last):
        want = "(..., " + ", ".join(map(str, last)) + ")"
        raise InputError(path, f"expected shape {want}, found {arr.shape}.", f"store '{field}' as {want}.", field)
    if np.isinf(arr).any():
        raise InputError(path, "contains infinite values.", "mark missing values with NaN, not inf.", field)
    return arr


def body_extent(points: np.ndarray) -> float:
    """Median over frames of the largest distance of a joint from the frame's joint centroid x 2
    (roughly the body's height when standing), in the points' own unit; NaN if nothing finite."""
    p = np.asarray(points, np.float64)
    good = np.isfinite(p).all(-1)
    ext = []
    for t in range(p.shape[0]):
        q = p[t][good[t]]
        if len(q) >= 2:
            ext.append(2.0 * np.max(np.linalg.norm(q - q.mean(0), axis=-1)))
    return float(np.median(ext)) if ext else float("nan")


def length_scale(points: np.ndarray, path: Path | str, unit: str | None = None, field: str = "joints") -> tuple[float, str]:
    """Metres per unit of `points` (T, K, 3): from `unit` if given, else from the body's extent.

    Rule: extent E (about the body height) in [0.3, 3] -> metres, in [30, 300] -> centimetres,
    in [300, 3000] -> millimetres; anything else is ambiguous and raises InputError.
    Returns (scale, unit name).
    """
    if unit is not None:
        if unit not in UNIT_SCALE_M:
            raise InputError(path, f"unknown unit {unit!r}.", f"use one of {sorted(UNIT_SCALE_M)}.", "unit")
        return UNIT_SCALE_M[unit], unit
    E = body_extent(points)
    if not np.isfinite(E):
        raise InputError(path, "has no finite 3D joint.", "check the file holds 3D joint positions.", field)
    for name, lo, hi in (("m", 0.3, 3.0), ("cm", 30.0, 300.0), ("mm", 300.0, 3000.0)):
        if lo <= E < hi:
            return UNIT_SCALE_M[name], name
    raise InputError(path, f"cannot tell the length unit: the body spans {E:.3g} units (metres expect 0.3-3, "
                     "centimetres 30-300, millimetres 300-3000).", "pass --unit m, cm or mm.", field)


def resolve_intrinsics(intrinsics: Sequence[float] | np.ndarray | None, width: int, height: int,
                       path: Path | str = "<intrinsics>") -> np.ndarray:
    """(4,) fx, fy, cx, cy in pixels: the given ones (checked) or camera.default_intrinsics."""
    if intrinsics is None:
        return camera.default_intrinsics(width, height)
    k = np.asarray(intrinsics, np.float64).reshape(-1)
    if k.shape != (4,) or not np.all(np.isfinite(k)) or np.any(k[:2] <= 0):
        raise InputError(path, f"intrinsics must be 4 finite numbers fx fy cx cy with fx, fy > 0, found {k!r}.",
                         "pass --intrinsics fx fy cx cy in pixels.", "intrinsics")
    return k


def image_size(width: int | None, height: int | None, path: Path | str, hint: str = "pass --width W --height H") -> tuple[int, int]:
    if width is None or height is None:
        raise InputError(path, "the image size is not stored in this format.", f"{hint} (pixels).", "image_size")
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError):
        raise InputError(path, f"image size must be integers, found {width!r} x {height!r}.", hint, "image_size") from None
    if w <= 0 or h <= 0:
        raise InputError(path, f"image size must be positive, found {w} x {h}.", hint, "image_size")
    return w, h
