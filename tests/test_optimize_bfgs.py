"""Our BFGS (backtracking line search) against problems whose minimum is known by hand, and the
batched lockstep search against a plain one-point-at-a-time search written here."""
import numpy as np
import pytest

from diffphy_core.bfgs import bfgs_armijo, bfgs_batched


def test_quadratic_reaches_the_analytic_minimum():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 20))
    Q = A @ A.T + 0.5 * np.eye(20)
    b = rng.normal(size=20)
    x_star = np.linalg.solve(Q, b)  # minimiser of 0.5 x'Qx - b'x

    def fun(x):
        return 0.5 * x @ Q @ x - b @ x, Q @ x - b

    x, f = bfgs_armijo(fun, np.zeros(20), max_iter=200)
    np.testing.assert_allclose(x, x_star, atol=1e-5)
    assert abs(f - (-0.5 * b @ x_star)) < 1e-8


def test_rosenbrock_reaches_ones():
    def fun(x):
        f = np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
        g = np.zeros_like(x)
        g[:-1] = -400 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2 * (1 - x[:-1])
        g[1:] += 200 * (x[1:] - x[:-1] ** 2)
        return f, g

    x, f = bfgs_armijo(fun, np.full(6, -1.2), max_iter=2000, first_step=0.1)
    np.testing.assert_allclose(x, np.ones(6), atol=1e-4)


def test_kinked_objective_descends_every_step_and_rejected_points_are_not_taken():
    """f = |x1| + (x2 - 3)^2 has a kink at x1 = 0 (as contact makes): every accepted step lowers f
    and the search ends near (0, 3); a point whose evaluation failed (inf) is never accepted."""
    seen = []

    def fun(x):
        if x[1] > 3.5:  # a region whose simulation "blew up"
            return 1e12, np.zeros(2)
        f = abs(x[0]) + (x[1] - 3) ** 2
        return f, np.array([np.sign(x[0]), 2 * (x[1] - 3)])

    accepted = []
    x, f = bfgs_armijo(lambda x: (seen.append(x.copy()), fun(x))[1], np.array([1.0, 0.0]), max_iter=60,
                       callback=lambda x: accepted.append(fun(x)[0]), first_step=0.5)
    assert all(b <= a for a, b in zip(accepted, accepted[1:]))
    assert f < 0.05 and abs(x[1] - 3) < 0.1
    assert f < 1e11


def _rosenbrock(x):
    f = np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2) + abs(x[0] - 0.5)  # with a kink
    g = np.zeros_like(x)
    g[:-1] = -400 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2 * (1 - x[:-1])
    g[1:] += 200 * (x[1:] - x[:-1] ** 2)
    g[0] += np.sign(x[0] - 0.5)
    return f, g


def _plain_search(fun, x, max_iter, first_step=0.05, shrink=0.3, max_tries=6, c1=1e-4):
    """Textbook sequential L-BFGS (all pairs kept, H0 = s.y / y.y) with backtracking: the accepted
    points in order."""
    f, g = fun(x)
    S, Y, path = [], [], []
    for _ in range(max_iter):
        if not S:
            d = -g * (first_step / np.max(np.abs(g)))
        else:
            q, al = g.copy(), []
            for s_, y_ in zip(S[::-1], Y[::-1]):
                al.append(s_ @ q / (y_ @ s_))
                q -= al[-1] * y_
            q *= S[-1] @ Y[-1] / (Y[-1] @ Y[-1])
            for s_, y_, a in zip(S, Y, al[::-1]):
                q += (a - y_ @ q / (y_ @ s_)) * s_
            d = -q
        if g @ d >= 0:
            S, Y = [], []
            continue
        t = 1.0
        for _ in range(max_tries):
            xn = x + t * d
            fn, gn = fun(xn)
            if fn <= f + c1 * t * (g @ d):
                break
            t *= shrink
        else:
            break
        s_, y_ = xn - x, gn - g
        if s_ @ y_ > 1e-12 * (np.linalg.norm(s_) * np.linalg.norm(y_)):
            S.append(s_)
            Y.append(y_)
        x, f, g = xn, fn, gn
        path.append(x.copy())
    return path


@pytest.mark.parametrize("trials", [1, 2, 6])
def test_batched_searches_follow_each_search_alone_in_fewer_calls(trials):
    """Three searches in lockstep, `trials` step lengths per call: each accepts exactly the points
    the plain sequential search accepts from its start, and the calls number fewer than the plain
    searches' evaluations together."""
    rng = np.random.default_rng(1)
    starts = np.full((3, 5), -1.2) + rng.normal(0, 0.3, (3, 5))
    plain = [_plain_search(_rosenbrock, s.copy(), 40) for s in starts]
    plain_evals = []
    for s in starts:
        seen = []
        _plain_search(lambda x, seen=seen: (seen.append(1), _rosenbrock(x))[1], s.copy(), 40)
        plain_evals.append(len(seen))
    def counting(limit):
        calls = [0]

        def evaluate(X):
            calls[0] += 1
            assert len(X) <= limit
            out = [_rosenbrock(x) for x in X]
            return np.array([o[0] for o in out]), np.stack([o[1] for o in out])
        return evaluate, calls

    paths = [[], [], []]
    evaluate, calls = counting(3 * trials)
    X, F = bfgs_batched(evaluate, starts, 40, trials, lambda k, x, f: paths[k].append(x.copy()))
    for k in range(3):
        assert len(paths[k]) == len(plain[k]) > 5
        np.testing.assert_array_equal(np.array(paths[k]), np.array(plain[k]))
        assert F[k] <= _rosenbrock(plain[k][-1])[0]
    assert calls[0] < sum(plain_evals)
    evaluate1, calls1 = counting(3)
    bfgs_batched(evaluate1, starts, 40, 1)
    assert calls1[0] >= max(plain_evals)  # lockstep: at least the longest search's evaluations
    if trials > 1:
        assert calls[0] < calls1[0]


def test_search_stops_after_its_evaluation_budget_without_a_step():
    """max_evals_without_step ends a search whose line search finds nothing within the budget, at
    its lowest evaluated point (here every trial is worse: the start)."""
    def evaluate(X):
        return np.array([1.0 if np.all(x == 0) else 2.0 for x in X]), np.ones_like(X)

    calls = []
    X, F = bfgs_batched(lambda X: (calls.append(len(X)), evaluate(X))[1], np.zeros((2, 3)), 10, trials=2,
                        max_evals_without_step=4)
    assert F.tolist() == [1.0, 1.0] and np.all(X == 0)
    assert sum(calls) == 2 + 2 * 3  # the starts, then 3 trials each (the start counts as one)


def test_batched_evaluator_keeps_the_best_rows_own_rollout():
    """basin.Evaluator with M = 3 rows: the aux tree (tuple with a dict inside, a leading row axis)
    that rows() returns is cut to the lowest row's, as a one-row call's would be; padding rows never win."""
    from diffphy_core.basin import Evaluator

    def rows(X):
        f = np.sum((X - 1.0) ** 2, axis=1)
        aux = (X * 10.0, {"loss": f.copy()})
        return f, 2 * (X - 1.0), X[:, :1], aux

    ev = Evaluator(single=None, rows=rows, M=3)
    X = np.array([[3.0, 0.0], [1.0, 1.5]])  # two rows, padded with a copy of the last
    F, G = ev(X)
    np.testing.assert_allclose(F, [5.0, 0.25])
    assert ev.best_f == 0.25
    np.testing.assert_allclose(ev.best_aux[0], [10.0, 15.0])
    assert ev.best_aux[1]["loss"] == 0.25
    np.testing.assert_allclose(ev.best_frames, [1.0])
    ev(np.array([[1.0, 1.1]]))  # a lower point replaces it
    np.testing.assert_allclose(ev.best_aux[0], [10.0, 11.0])
    assert ev.evaluations == 3 and ev.calls == 2
