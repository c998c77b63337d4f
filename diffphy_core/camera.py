"""Pinhole camera: intrinsics, projection, defaults from the image size.

Camera frame is OpenCV's: x right, y down, z forward (metres); pixels have (0, 0) at the top-left
corner of the image.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import jax
    from jax.typing import ArrayLike

#: focal length in pixels when the estimator gave none: max(width, height), i.e. a horizontal
#: field of view of about 53 degrees for a landscape frame (a typical phone main camera).
DEFAULT_FOCAL_FACTOR = 1.0


def default_intrinsics(width_px: int, height_px: int) -> np.ndarray:
    """(4,) fx, fy, cx, cy in pixels."""
    f = DEFAULT_FOCAL_FACTOR * max(width_px, height_px)
    return np.array([f, f, width_px / 2.0, height_px / 2.0])


def project(points_cam: ArrayLike, intrinsics: ArrayLike) -> np.ndarray | jax.Array:
    """Project (..., 3) camera-frame points (m) to (..., 2) pixels. Works on numpy and JAX arrays.

    Points at or behind the camera get their depth clamped to 1 cm so the result stays finite.
    """
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    z = points_cam[..., 2]
    try:
        import jax.numpy as jnp

        xp = jnp if "jax" in type(points_cam).__module__ else np
    except ImportError:  # pragma: no cover
        xp = np
    z = xp.maximum(z, 0.01)
    u = fx * points_cam[..., 0] / z + cx
    v = fy * points_cam[..., 1] / z + cy
    return xp.stack([u, v], -1)


def transform_points(T_4x4: ArrayLike, points: ArrayLike) -> np.ndarray | jax.Array:
    """Apply a rigid 4x4 transform to (..., 3) points."""
    return points @ T_4x4[:3, :3].T + T_4x4[:3, 3]


def invert_transform(T_4x4: np.ndarray) -> np.ndarray:
    R, t = T_4x4[:3, :3], T_4x4[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out
