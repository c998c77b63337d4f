"""Basin hopping over BFGS local searches (paper §3.6), one search at a time or several batched.

settings.basin_steps local searches in all. They run in rounds of settings.basin_candidates (0 is
auto: see `batching`). The first search starts from x0 unperturbed, every other from the current
basin perturbed, and a round's searches run together (`bfgs.bfgs_batched`, with
settings.line_search_trials step lengths per call).
The round's lowest result then meets the Metropolis rule. With one candidate this is classic
basin hopping, each search starting from the last accepted basin; with K candidates a round
explores K perturbations of one basin in the time of one search on a GPU (latency-bound), so
basin_steps = K takes one round.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping, Protocol

import numpy as np

from .bfgs import bfgs_batched


class Settings(Protocol):
    """What basin hopping reads of the reconstruction settings (optimize.Settings has it all)."""

    basin_steps: int  # local searches in all
    basin_candidates: int  # searches per batched round (0 = auto)
    line_search_trials: int  # trial step lengths per batched call (0 = auto)
    iterations: int  # BFGS steps per search
    max_line_search_evals: int  # evaluations without an accepted step that end a search
    basin_temperature: float  # Metropolis temperature, relative to the current loss


def metropolis_accept(f_new: float, f_cur: float, temperature: float, rng: np.random.Generator) -> bool:
    """Always take an improvement, a worse basin with probability exp(-(f_new - f_cur) / T), with
    T = temperature x |f_cur| (relative, so one setting fits losses of any scale)."""
    if f_new < f_cur or not np.isfinite(f_cur):
        return True
    T_b = temperature * max(abs(f_cur), 1e-9)
    return bool(rng.random() < math.exp(-(f_new - f_cur) / T_b))


def batching(settings: Settings) -> tuple[int, int]:
    """(candidates per round, trial step lengths per call) of these settings, 0 ("auto") decided for
    the default JAX backend: on a GPU all basins in one round and 2 trials (4 s of Bandai walk on
    an H100: 56.8 s against 66.1 s one at a time, same accuracy; README, GPU), on a CPU 1 and 1."""
    import jax

    gpu = jax.default_backend() == "gpu"
    K = settings.basin_candidates or (max(1, settings.basin_steps) if gpu else 1)
    L = settings.line_search_trials or (2 if gpu else 1)
    return max(1, K), max(1, L)


def batch_rows(settings: Settings) -> int:
    """Rows of the largest call a search of these settings makes: candidates x trial points."""
    K, L = batching(settings)
    return K * L


def basin_hopping(evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], x0: np.ndarray, settings: Settings,
                  rng: np.random.Generator, perturb: Callable[[np.ndarray, np.random.Generator], np.ndarray],
                  on_step: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, float]:
    """Run the rounds. evaluate(X (m, n)) -> (f (m,), g (m, n)), m <= batch_rows(settings);
    perturb(x, rng) -> a new start near x. on_step(first basin of the round, BFGS steps taken in
    the round over all its searches) follows every accepted step. Returns (x, f) of the basin
    accepted last."""
    K, L = batching(settings)
    total = max(1, settings.basin_steps)
    x_cur, f_cur = np.array(x0, np.float64), math.inf
    b = 0
    while b < total:
        k = min(K, total - b)
        starts = np.stack([x_cur.copy() if b + c == 0 else perturb(x_cur, rng) for c in range(k)])
        taken = [0]

        def step(*_, first=b, taken=taken):
            taken[0] += 1
            if on_step is not None:
                on_step(first, taken[0])

        X, F = bfgs_batched(evaluate, starts, settings.iterations, L, step,
                            max_evals_without_step=settings.max_line_search_evals)
        i = int(np.argmin(F))
        if metropolis_accept(float(F[i]), f_cur, settings.basin_temperature, rng):
            x_cur, f_cur = X[i], float(F[i])
        b += k
    return x_cur, f_cur


def _row(tree, i: int):
    """Row i of a tree of arrays with a leading row axis."""
    import jax

    return jax.tree_util.tree_map(lambda a: a[i], tree)


def search_work(counts: Mapping | None) -> str:
    """'N points evaluated in M calls' from a mapping with the Evaluator's counts under
    "evaluations" and "objective_calls" (a result's settings, a bench report); "" without calls.
    The one wording of the CLI, the benches and the studio."""
    calls = (counts or {}).get("objective_calls")
    return f"{counts['evaluations']} points evaluated in {calls} calls" if calls else ""


def window_work_line(counts: Mapping | None) -> str:
    """'windows: 12 in 3.9-5.6 s (median 4.6 s), 15-24 calls each (median 17); fall guard: windows
    4, 8 searched again' (numbered from 1, as the progress lines count them), from a mapping with
    "window_work" (rows of window, seconds, calls, as a result's settings keep them) and
    "guarded_windows"; "" without window rows. The one wording of the CLI, the benches and the
    studio."""
    rows = (counts or {}).get("window_work") or []
    if not rows:
        return ""
    s = np.array([r["seconds"] for r in rows], np.float64)
    c = np.array([r["calls"] for r in rows])
    line = (f"windows: {len(rows)} in {s.min():.1f}-{s.max():.1f} s (median {np.median(s):.1f} s), "
            f"{c.min()}-{c.max()} calls each (median {np.median(c):g})")
    guarded = (counts or {}).get("guarded_windows") or []
    if not guarded:
        return line + "; fall guard: none searched again"
    names = ", ".join(str(w + 1) for w in guarded)
    return f"{line}; fall guard: window{'s' if len(guarded) > 1 else ''} {names} searched again"


class Evaluator:
    """The objective as basin_hopping calls it.

    single(x) -> (f, g, frames, aux) serves calls of one row when M == 1; rows(X (M, n)) -> (f (M,),
    g (M, n), frames (M, ...)[, aux with a leading M axis]) serves the rest, padded to M rows so
    that the batched function compiles once. cancel() is asked before each call. A row whose f or
    g is not finite (a NaN rollout) comes back as f = 1e12, g = 0, so the line search backs off.
    grad_mask (n,) zeroes gradient entries of fixed variables. Keeps the lowest point seen (best_f,
    best_x, its frames, and its aux when the call that found it returned one) and calls
    on_best(self) on each new lowest. Counts the points evaluated (evaluations) and the calls made
    for them (calls: one per batch, whatever its rows): a GPU's time goes by calls, a CPU's by
    points."""

    def __init__(self, single, rows, M: int, cancel=None, on_best=None, grad_mask=None):
        self.single, self.rows, self.M = single, rows, M
        self.cancel, self.on_best, self.grad_mask = cancel, on_best, grad_mask
        self.evaluations = 0
        self.calls = 0
        self.best_f, self.best_x, self.best_frames, self.best_aux = math.inf, None, None, None

    def __call__(self, X: np.ndarray):
        from .errors import Cancelled

        if self.cancel is not None and self.cancel():
            raise Cancelled()
        m = len(X)
        aux_rows = None
        if self.M == 1 and m == 1:
            f, g, frames, aux = self.single(X[0])
            F, G, FR, AUX = np.array([f]), np.array(g)[None], [frames], [aux]
        else:
            pad = np.concatenate([X, np.repeat(X[-1:], self.M - m, 0)]) if m < self.M else X
            out = self.rows(pad)
            F, G, FR = out[:3]
            F, G = np.array(F[:m], np.float64), np.array(G[:m], np.float64)
            # rows(X) may also return the rollout aux of every row (a tree of arrays with a leading
            # row axis): then a new best row keeps its slice as best_aux, like a single call's
            aux_rows = out[3] if len(out) > 3 else None
            AUX = [None] * m
        self.evaluations += m
        self.calls += 1
        for i in range(m):
            if not (np.isfinite(F[i]) and np.all(np.isfinite(G[i]))):
                F[i], G[i] = 1e12, 0.0
                continue
            if self.grad_mask is not None:
                G[i] *= self.grad_mask
            if F[i] < self.best_f:
                self.best_f, self.best_x = float(F[i]), np.array(X[i])
                self.best_frames = np.asarray(FR[i])
                self.best_aux = AUX[i] if aux_rows is None else _row(aux_rows, i)
                if self.on_best is not None:
                    self.on_best(self)
        return F, G
