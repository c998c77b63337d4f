"""BFGS with a backtracking (Armijo) line search, for K independent problems at once.

The K searches run in lockstep: each round takes one BFGS step of every unfinished search, and the
trial step lengths of all line searches go to the objective together, `trials` per search per
call. On a GPU a batch of rows costs about as much as one row (docs/ARCHITECTURE.md: latency-bound), so K
basin-hopping candidates with several trial points each take about as long as one search with one.

Each search follows exactly the path it would take alone with one trial per call: its trial steps
1, shrink, shrink^2, ... are accepted at the first that meets the Armijo condition, whichever
call evaluated it (tests/test_optimize_bfgs.py checks this against a plain sequential search).
Extra trials past the accepted one only cost evaluations.

Why our own search rather than scipy's BFGS: its Wolfe line search also asks for a curvature
condition that the contact objective's kinks rarely meet, and on 1 s of mocap it spent 20
evaluations on one step without accepting any (2-core CPU, about 5 minutes).
"""
from __future__ import annotations

from typing import Callable

import numpy as np


def direction(g: np.ndarray, S: list, Y: list, first_step: float) -> np.ndarray | None:
    """Search direction of BFGS in the limited-memory two-loop form with every pair of the search
    kept (so it is BFGS with H0 = (s.y / y.y) I, at O(n k) memory). Without pairs, the gradient
    scaled so its largest entry moves by first_step; None when the gradient is 0 or not finite."""
    if not S:
        gmax = float(np.max(np.abs(g)))
        if not np.isfinite(gmax) or gmax == 0.0:
            return None
        return -g * (first_step / gmax)
    q = g.copy()
    alphas = []
    for s_, y_ in zip(reversed(S), reversed(Y)):
        a = (s_ @ q) / (y_ @ s_)
        alphas.append(a)
        q -= a * y_
    q *= (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1])
    for (s_, y_), a in zip(zip(S, Y), reversed(alphas)):
        q += (a - (y_ @ q) / (y_ @ s_)) * s_
    return -q


def bfgs_batched(evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], X0: np.ndarray, max_iter: int,
                 trials: int = 1, callback: Callable[[int, np.ndarray, float], None] | None = None,
                 first_step: float = 0.05, shrink: float = 0.3, max_tries: int = 6, c1: float = 1e-4,
                 max_evals_without_step: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """K BFGS searches from the rows of X0 (K, n).

    evaluate(X (m, n)) -> (f (m,), g (m, n)) for any 1 <= m <= K * trials rows. The first step
    of a search moves its largest variable by first_step along -g; later steps try the
    quasi-Newton step 1 and shrink it until f falls by c1 * alpha * g.d. Pairs with s.y <= 0 (a
    contact kink) are not stored; a direction that does not descend drops all pairs (one
    iteration). A search ends after max_iter steps, when none of max_tries step lengths lowers f,
    or after max_evals_without_step evaluations without a step (0: no such limit).
    callback(k, x, f) follows every accepted step of search k.

    Returns (X (K, n), f (K,)): for each search the lowest point it evaluated, which is its last
    accepted point unless a rejected trial happened to be lower."""
    X = np.array(X0, np.float64)
    K = X.shape[0]
    f0, g0 = evaluate(X)
    F, G = np.array(f0, np.float64), np.array(g0, np.float64)
    best_x, best_f = X.copy(), F.copy()
    S: list[list] = [[] for _ in range(K)]
    Y: list[list] = [[] for _ in range(K)]
    iters = np.zeros(K, int)
    since_step = np.ones(K, int)  # evaluations since the last accepted step (the start counts)
    active = np.ones(K, bool)
    steps = [1.0]
    for _ in range(max_tries - 1):
        steps.append(steps[-1] * shrink)
    trials = max(1, int(trials))
    while True:
        dirs: dict[int, tuple[np.ndarray, float]] = {}
        for k in range(K):
            while active[k]:
                if iters[k] >= max_iter:
                    active[k] = False
                    break
                d = direction(G[k], S[k], Y[k], first_step)
                if d is None:
                    active[k] = False
                    break
                gd = float(G[k] @ d)
                if gd < 0:
                    dirs[k] = (d, gd)
                    break
                S[k], Y[k] = [], []  # not a descent direction: forget the pairs, go down the gradient
                iters[k] += 1
        if not dirs:
            break
        next_try = {k: 0 for k in dirs}
        while next_try:
            rows, owners = [], []
            for k, j0 in next_try.items():
                stop = min(j0 + trials, max_tries)
                if max_evals_without_step:
                    stop = min(stop, j0 + max(0, max_evals_without_step - int(since_step[k])))
                for j in range(j0, stop):
                    rows.append(X[k] + steps[j] * dirs[k][0])
                    owners.append((k, j))
                if stop == j0:  # out of evaluations without a step
                    active[k] = False
            next_try = {k: j for k, j in next_try.items() if active[k]}
            if not rows:
                break
            f_rows, g_rows = evaluate(np.stack(rows))
            f_rows, g_rows = np.asarray(f_rows, np.float64), np.asarray(g_rows, np.float64)
            accepted: dict[int, int] = {}
            last_j: dict[int, int] = {}
            for i, (k, j) in enumerate(owners):
                since_step[k] += 1
                last_j[k] = j
                if f_rows[i] < best_f[k]:
                    best_f[k], best_x[k] = f_rows[i], rows[i]
                if k not in accepted and f_rows[i] <= F[k] + c1 * steps[j] * dirs[k][1]:
                    accepted[k] = i
            for k in list(next_try):
                if k in accepted:
                    i = accepted[k]
                    s_, y_ = rows[i] - X[k], g_rows[i] - G[k]
                    if s_ @ y_ > 1e-12 * (np.linalg.norm(s_) * np.linalg.norm(y_) + 1e-300):
                        S[k].append(s_)
                        Y[k].append(y_)
                    X[k], F[k], G[k] = rows[i], f_rows[i], g_rows[i]
                    iters[k] += 1
                    since_step[k] = 0
                    del next_try[k]
                    if callback is not None:
                        callback(k, X[k], float(F[k]))
                elif last_j[k] + 1 >= max_tries:  # no step length lowered f: this search is done
                    active[k] = False
                    del next_try[k]
                else:
                    next_try[k] = last_j[k] + 1
    return best_x, best_f


def bfgs_armijo(fun: Callable[[np.ndarray], tuple[float, np.ndarray]], x0: np.ndarray, max_iter: int,
                callback: Callable[[np.ndarray], None] | None = None, **kw) -> tuple[np.ndarray, float]:
    """One search of `bfgs_batched` over fun(x) -> (f, g). Returns (x, f)."""
    def evaluate(X):
        out = [fun(x) for x in X]
        return np.array([o[0] for o in out], np.float64), np.stack([np.asarray(o[1], np.float64) for o in out])

    cb = None if callback is None else (lambda k, x, f: callback(x))
    X, F = bfgs_batched(evaluate, np.asarray(x0, np.float64)[None], max_iter, 1, cb, **kw)
    return X[0], float(F[0])
