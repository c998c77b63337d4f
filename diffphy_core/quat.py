"""Quaternion helpers, w-x-y-z, for numpy and JAX arrays alike (shape (..., 4)).

Each function uses the array module of its first argument, so the same code serves importers
(numpy) and jitted physics losses (jax.numpy). Norms are 'safe' (epsilon inside the square root)
so gradients stay finite at the identity rotation.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import jax
    from jax.typing import ArrayLike
    from numpy.typing import DTypeLike

_EPS = 1e-12


def _xp(a):
    if type(a).__module__.startswith("jax") or "jax" in type(a).__module__:
        import jax.numpy as jnp

        return jnp
    return np


def safe_norm(v: ArrayLike, axis: int | tuple[int, ...] = -1) -> np.ndarray | jax.Array:
    xp = _xp(v)
    return xp.sqrt(xp.sum(v * v, axis=axis) + _EPS)


def mul(a: ArrayLike, b: ArrayLike) -> np.ndarray | jax.Array:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    xp = _xp(a) if _xp(a) is not np else _xp(b)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def conj(q: ArrayLike) -> np.ndarray | jax.Array:
    xp = _xp(q)
    return q * xp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def normalize(q: ArrayLike) -> np.ndarray | jax.Array:
    return q / safe_norm(q)[..., None]


def exp(v: ArrayLike) -> np.ndarray | jax.Array:
    """Rotation vector (radians, (..., 3)) -> unit quaternion."""
    xp = _xp(v)
    th = safe_norm(v)
    return xp.concatenate([xp.cos(th / 2)[..., None], (xp.sin(th / 2) / th)[..., None] * v], -1)


def log(q: ArrayLike) -> np.ndarray | jax.Array:
    """Unit quaternion -> rotation vector of the shortest rotation (radians, (..., 3))."""
    xp = _xp(q)
    q = q * xp.where(q[..., :1] < 0, -1.0, 1.0)
    s = safe_norm(q[..., 1:])
    ang = 2 * xp.arctan2(s, q[..., 0])
    return (ang / s)[..., None] * q[..., 1:]


def geodesic(q1: ArrayLike, q2: ArrayLike) -> np.ndarray | jax.Array:
    """Angle between two rotations in radians, in [0, pi]; smooth except at pi."""
    xp = _xp(q1) if _xp(q1) is not np else _xp(q2)
    r = mul(conj(q1), q2)
    s = safe_norm(r[..., 1:])
    return 2 * xp.arctan2(s, xp.abs(r[..., 0]))


def rotate(q: ArrayLike, v: ArrayLike) -> np.ndarray | jax.Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    xp = _xp(q) if _xp(q) is not np else _xp(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def to_matrix(q: ArrayLike) -> np.ndarray | jax.Array:
    """(..., 4) -> (..., 3, 3) rotation matrices."""
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def from_matrix(m: ArrayLike) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0 (numpy only)."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(m, dtype=np.float64)
    xyzw = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(m.shape[:-2] + (4,))


def identity(shape: tuple[int, ...] = (), dtype: DTypeLike = np.float64) -> np.ndarray:
    q = np.zeros(tuple(shape) + (4,), dtype=dtype)
    q[..., 0] = 1.0
    return q


def continuous(q: ArrayLike) -> np.ndarray:
    """Flip signs along axis 0 so consecutive quaternions lie in the same hemisphere (numpy)."""
    q = np.array(q, dtype=np.float64, copy=True)
    for t in range(1, q.shape[0]):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    return q
