"""Make MJX's constraint solver reverse-differentiable with more than one iteration.

mujoco-mjx 3.17 (`mujoco/mjx/_src/solver.py::solve`) runs its outer Newton/CG loop in
`jax.lax.while_loop` whenever `opt.iterations > 1`, and `jax.grad` cannot differentiate a
while_loop. One iteration is differentiable but unstable for a human body (docs/ARCHITECTURE.md: chattering
ankles, exploding gradients). So we give `solve` a `jax` whose `lax.while_loop` is MJX's own
fixed-trip `_while_loop_scan` (a scan that turns into no-ops once the convergence test passes):
the forward result is the stock one. This touches private MJX code, which is why pyproject pins
mujoco-mjx.

Two ways through it in reverse mode (`install(gradient=...)`):
- "unrolled": back through every fixed trip (Newton steps and line-search trips).
- "implicit" (the default in sim.SimOptions): the solve runs without a tangent, and its result is
  differentiated through the optimality condition of the solver's convex problem (implicit
  function theorem): one Cholesky solve with the Hessian M + J^T D_active J at the solution. Exact
  for a converged solve; on one H200 the default window's loss + gradient took 0.256 s against
  0.480 s unrolled (4 iterations).

`loop="select"` replaces those scans' `lax.cond` (and the line search's, which calls
`_while_loop_scan` itself) by computing every trip and keeping the old value with `jnp.where` once
the loop has converged. Same result; no conditional. On a GPU each `lax.cond` waits for its
predicate on the host, and at 4 solver iterations a step of our body ran 20 of them (4 line-search
trips each). On one H100 "select" made a 203-step window's loss + gradient 1.24x faster (README, Speed);
the rest of the per-step time is the step's many small kernels. On the 2-core CPU one run gave
0.91 s (cond) and 0.80 s (select), within that machine's noise, so MJX's own "cond" stays the CPU
default until a longer measurement says otherwise.

`loop="while"` runs the forward-only solve of the implicit gradient in real `lax.while_loop`s, MJX's
stock loops: each Newton iteration and line search stops once converged, where "select" computes all
`iterations` x (1 + ls_iterations) trips of every step. Reverse mode never enters that solve (its
inputs are stop_gradient'ed), so nothing needs the loops to be differentiable there. Where reverse mode
does go through the solver (the unrolled gradient, or a problem outside the implicit closed form),
"while" falls back to "cond".
"""
from __future__ import annotations

import contextlib
import io
import types
from typing import Callable

import jax
from jax.ad_checkpoint import checkpoint_name

# mujoco.mjx prints "Failed to import warp" when the optional MJWarp backend is absent; we never use it
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
    from mujoco.mjx._src import solver as _solver

_state = {"iterations": 4, "installed": False, "loop": "cond", "gradient": "unrolled", "forward_only": False}
_STOCK_SCAN = _solver._while_loop_scan
_STOCK_SOLVE = _solver.solve
LOOPS = ("cond", "select", "while")
GRADIENTS = ("unrolled", "implicit")
#: name of the implicit solve's result (jax.ad_checkpoint.checkpoint_name): a jax.checkpoint with the
#: policy `keep_solution` saves it, so reverse mode re-runs the step around the solve but not the
#: solve itself, the costliest part of the step
SOLUTION_NAME = "diffphy_mjx_solver_qacc"


def keep_solution() -> Callable:
    """jax.checkpoint policy that saves the named solver results and recomputes the rest."""
    return jax.checkpoint_policies.save_only_these_names(SOLUTION_NAME)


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


def _while_loop_bounded(cond_fun, body_fun, init_val, max_iter):
    """lax.while_loop of body_fun while cond_fun holds, at most max_iter trips: the result of
    `_while_loop_scan`, without its trips after convergence. Not reverse-differentiable."""
    import jax.numpy as jnp

    def cond(carry):
        val, i = carry
        return (i < max_iter) & cond_fun(val)

    def body(carry):
        val, i = carry
        return body_fun(val), i + 1

    return jax.lax.while_loop(cond, body, (init_val, jnp.int32(0)))[0]


def _loop_scan(cond_fun, body_fun, init_val, max_iter):
    loop = _state["loop"]
    if loop == "while" and not _state["forward_only"]:
        loop = "cond"  # reverse mode goes through this solve: while_loop cannot be differentiated
    impl = {"select": _select_while_loop_scan, "while": _while_loop_bounded}.get(loop, _STOCK_SCAN)
    return impl(cond_fun, body_fun, init_val, max_iter)


def _fixed_trip_while_loop(cond_fun, body_fun, init_val):
    return _loop_scan(cond_fun, body_fun, init_val, _state["iterations"])


def _residual(theta, qacc, active):
    """Optimality condition of the solver's convex problem (pyramidal cone, no friction loss):
    M qacc - qfrc_smooth + J^T (D active (J qacc - aref)) = 0 at the solution (nv,).
    M (nv, nv) dense, J (nefc, nv), D, aref, active (nefc,)."""
    M, qfrc_smooth, J, D, aref = theta
    return M @ qacc - qfrc_smooth + J.T @ (D * active * (J @ qacc - aref))


@jax.custom_vjp
def _at_solution(theta, qacc, active):
    return qacc


def _at_solution_fwd(theta, qacc, active):
    return qacc, (theta, qacc, active)


def _at_solution_bwd(res, qacc_bar):
    """Implicit function theorem: with H = dr/dqacc = M + J^T D_active J (symmetric positive
    definite), the inputs' cotangent is -(dr/dtheta)^T H^-1 qacc_bar. Exact for a converged solve
    whose active set does not change under the perturbation."""
    import jax.numpy as jnp

    theta, qacc, active = res
    M, _, J, D, _ = theta
    H = M + (J.T * (D * active)) @ J
    w = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(H), qacc_bar)
    _, vjp = jax.vjp(lambda th: _residual(th, qacc, active), theta)
    return vjp(-w)[0], jnp.zeros_like(qacc), jnp.zeros_like(active)


_at_solution.defvjp(_at_solution_fwd, _at_solution_bwd)


def _implicit_solve(m, d):
    """MJX's solve with its forward result and an implicit gradient: reverse mode does not trace
    back through the solver's trips (Newton iterations and line searches) but solves one linear
    system with the problem's Hessian at the solution. Problems outside the closed form (elliptic
    cones, friction loss) take the stock solve."""
    from mujoco.mjx._src import support
    from mujoco.mjx._src.types import ConeType

    impl, mi = d._impl, m._impl
    if m.opt.cone != ConeType.PYRAMIDAL or mi.dof_hasfrictionloss.any() or mi.tendon_hasfrictionloss.any():
        return _STOCK_SOLVE(m, d)
    _state["forward_only"] = True  # read while tracing: this solve is never differentiated
    try:
        sol = _STOCK_SOLVE(jax.lax.stop_gradient(m), jax.lax.stop_gradient(d))
    finally:
        _state["forward_only"] = False
    qacc = checkpoint_name(jax.lax.stop_gradient(sol.qacc), SOLUTION_NAME)
    J, D, aref = impl.efc_J, impl.efc_D, impl.efc_aref
    active = (J @ qacc - aref < 0).at[: impl.ne + impl.nf].set(True)
    active = jax.lax.stop_gradient(active.astype(qacc.dtype))
    theta = (support.full_m(m, d), d.qfrc_smooth, J, D, aref)
    qacc = _at_solution(theta, qacc, active)
    efc_force = -D * active * (J @ qacc - aref)
    return d.tree_replace({"qacc": qacc, "qfrc_constraint": J.T @ efc_force, "_impl.efc_force": efc_force})


def _solve(m, d):
    return _implicit_solve(m, d) if _state["gradient"] == "implicit" else _STOCK_SOLVE(m, d)


class _LaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _JaxShim(types.SimpleNamespace):
    def __getattr__(self, name):
        return getattr(jax, name)


def install(iterations: int, loop: str = "cond", gradient: str = "unrolled") -> None:
    """Route solve's while_loop through a fixed-trip scan of `iterations` trips, both that scan and
    the line search's through `loop` ("cond": MJX's own; "select": branch-free), and reverse mode
    through `gradient` ("unrolled" or "implicit"). "while" applies to the implicit gradient's
    forward-only solve; elsewhere it is "cond".

    Call before tracing a function that steps MJX (both are read at trace time).
    """
    if loop not in LOOPS:
        raise ValueError(f"solver loop {loop!r} is not one of {LOOPS}")
    if gradient not in GRADIENTS:
        raise ValueError(f"solver gradient {gradient!r} is not one of {GRADIENTS}")
    _state["iterations"] = int(iterations)
    _state["loop"] = loop
    _state["gradient"] = gradient
    if not _state["installed"]:
        _solver.jax = _JaxShim(lax=_LaxShim(while_loop=_fixed_trip_while_loop))
        _solver._while_loop_scan = _loop_scan
        _solver.solve = _solve
        _state["installed"] = True


def uninstall() -> None:
    _solver.jax = jax
    _solver._while_loop_scan = _STOCK_SCAN
    _solver.solve = _STOCK_SOLVE
    _state["installed"] = False
