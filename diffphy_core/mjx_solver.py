"""Make MJX's constraint solver reverse-differentiable with more than one iteration.

mujoco-mjx 3.17 (`mujoco/mjx/_src/solver.py::solve`) runs its outer Newton/CG loop in
`jax.lax.while_loop` whenever `opt.iterations > 1`, and `jax.grad` cannot differentiate a
while_loop. One iteration is differentiable but unstable for a human body (DESIGN.md: chattering
ankles, exploding gradients). So we give `solve` a `jax` whose `lax.while_loop` is MJX's own
fixed-trip `_while_loop_scan` (a scan that turns into no-ops once the convergence test passes):
the forward result is the stock one, and reverse mode works. This touches private MJX code, which
is why pyproject pins mujoco-mjx.
"""
from __future__ import annotations

import contextlib
import io
import types

import jax

# mujoco.mjx prints "Failed to import warp" when the optional MJWarp backend is absent; we never use it
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
    from mujoco.mjx._src import solver as _solver

_state = {"iterations": 4, "installed": False}


def _fixed_trip_while_loop(cond_fun, body_fun, init_val):
    return _solver._while_loop_scan(cond_fun, body_fun, init_val, _state["iterations"])


class _LaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _JaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax, name)


def install(iterations: int) -> None:
    """Route solve's while_loop through a fixed-trip scan of `iterations` trips.

    Call before tracing a function that steps MJX (the trip count is read at trace time).
    """
    _state["iterations"] = int(iterations)
    if not _state["installed"]:
        _solver.jax = _JaxShim(lax=_LaxShim(while_loop=_fixed_trip_while_loop))
        _state["installed"] = True


def uninstall() -> None:
    _solver.jax = jax
    _state["installed"] = False
