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

_state = {"iterations": 4, "unroll": False, "installed": False}
_stock_while_loop_scan = _solver._while_loop_scan


def _unrolled_while_loop(cond_fun, body_fun, init_val, max_iter):
    """The same fixed-trip loop as MJX's `_while_loop_scan` (trips after convergence are no-ops via
    lax.cond), written out in Python: no XLA while op, so XLA can fuse across trips. On the CPU a
    while op costs a buffer round trip per trip, which dominates a 54-dof step."""

    def _iter(val):
        nxt = body_fun(val)
        return nxt, cond_fun(nxt)

    tup = (init_val, cond_fun(init_val))
    for _ in range(int(max_iter)):
        tup = jax.lax.cond(tup[1], _iter, lambda v: (v, False), tup[0])
    return tup[0]


def _while_loop_scan(cond_fun, body_fun, init_val, max_iter):
    if _state["unroll"]:
        return _unrolled_while_loop(cond_fun, body_fun, init_val, max_iter)
    return _stock_while_loop_scan(cond_fun, body_fun, init_val, max_iter)


def _fixed_trip_while_loop(cond_fun, body_fun, init_val):
    return _while_loop_scan(cond_fun, body_fun, init_val, _state["iterations"])


class _LaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _JaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax, name)


def install(iterations: int, unroll: bool = False) -> None:
    """Route solve's while_loop through a fixed-trip scan of `iterations` trips; unroll=True writes
    that loop and the line search's loop out in Python instead of as XLA while ops (same result).

    Call before tracing a function that steps MJX (trip count and unroll are read at trace time).
    """
    _state["iterations"] = int(iterations)
    _state["unroll"] = bool(unroll)
    if not _state["installed"]:
        _solver.jax = _JaxShim(lax=_LaxShim(while_loop=_fixed_trip_while_loop))
        _solver._while_loop_scan = _while_loop_scan  # the line search calls it by module global
        _state["installed"] = True


def uninstall() -> None:
    _solver.jax = jax
    _solver._while_loop_scan = _stock_while_loop_scan
    _state["installed"] = False
