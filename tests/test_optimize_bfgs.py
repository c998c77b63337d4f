"""Our BFGS (backtracking line search) against problems whose minimum is known by hand."""
import numpy as np

from diffphy_core.optimize import bfgs_armijo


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
