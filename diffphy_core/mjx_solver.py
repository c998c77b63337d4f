"""Make MJX's constraint solver reverse-differentiable with more than one iteration.

mujoco-mjx 3.17 (`mujoco/mjx/_src/solver.py::solve`) runs its outer Newton/CG loop in
`jax.lax.while_loop` whenever `opt.iterations > 1`, and `jax.grad` cannot differentiate a
while_loop. One iteration is differentiable but unstable for a human body (DESIGN.md: chattering
ankles, exploding gradients). So we give `solve` a `jax` whose `lax.while_loop` is MJX's own
fixed-trip `_while_loop_scan` (a scan that turns into no-ops once the convergence test passes):
the forward result is the stock one, and reverse mode works. This touches private MJX code, which
is why pyproject pins mujoco-mjx.

`loop="select"` replaces those scans' `lax.cond` (and the line search's, which calls
`_while_loop_scan` itself) by computing every trip and keeping the old value with `jnp.where` once
the loop has converged. Same result; no conditional. On a GPU each `lax.cond` waits for its
predicate on the host, and a step of our body runs 20 of them (4 solver trips, 4 line-search trips
each). On one H100 "select" made a 203-step window's loss + gradient 1.24x faster (README, Speed);
the rest of the per-step time is the step's many small kernels. On the 2-core CPU one run gave
0.91 s (cond) and 0.80 s (select), within that machine's noise, so MJX's own "cond" stays the CPU
default until a longer measurement says otherwise.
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

_state = {"iterations": 4, "installed": False, "loop": "cond"}
_STOCK_SCAN = _solver._while_loop_scan
LOOPS = ("cond", "select")


def _select_while_loop_scan(cond_fun, body_fun, init_val, max_iter):
    """`_while_loop_scan` without a branch: every trip runs body_fun, and jnp.where keeps the old
    value once cond_fun has turned false (so the result equals the stock loop's)."""
    import jax.numpy as jnp

    def trip(carry, _):
        val, active = carry
        nxt = body_fun(val)
        val = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), nxt, val)
        return (val, active & cond_fun(val)), None

    return jax.lax.scan(trip, (init_val, cond_fun(init_val)), None, length=max_iter)[0][0]


def _loop_scan(cond_fun, body_fun, init_val, max_iter):
    impl = _select_while_loop_scan if _state["loop"] == "select" else _STOCK_SCAN
    return impl(cond_fun, body_fun, init_val, max_iter)


def _fixed_trip_while_loop(cond_fun, body_fun, init_val):
    return _loop_scan(cond_fun, body_fun, init_val, _state["iterations"])


class _LaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _JaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax, name)


def install(iterations: int, loop: str = "cond") -> None:
    """Route solve's while_loop through a fixed-trip scan of `iterations` trips, and both that
    scan and the line search's through `loop` ("cond": MJX's own; "select": branch-free).

    Call before tracing a function that steps MJX (both are read at trace time).
    """
    if loop not in LOOPS:
        raise ValueError(f"solver loop {loop!r} is not one of {LOOPS}")
    _state["iterations"] = int(iterations)
    _state["loop"] = loop
    if not _state["installed"]:
        _solver.jax = _JaxShim(lax=_LaxShim(while_loop=_fixed_trip_while_loop))
        _solver._while_loop_scan = _loop_scan
        _state["installed"] = True


def uninstall() -> None:
    _solver.jax = jax
    _solver._while_loop_scan = _STOCK_SCAN
    _state["installed"] = False
