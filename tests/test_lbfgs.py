"""learn.lbfgs: minima of known functions, the same end points as scipy's L-BFGS-B, its stops and guards."""

import math

import numpy as np
import pytest
import scipy.optimize

from learn import lbfgs


def rosenbrock(x: np.ndarray) -> tuple[float, np.ndarray]:
    return float(scipy.optimize.rosen(x)), scipy.optimize.rosen_der(x)


@pytest.mark.parametrize("n", [2, 10, 30])
def test_rosenbrock_minimum(n):
    res = lbfgs.minimize(rosenbrock, np.zeros(n), max_iter=1000)
    assert res.reason in ("ftol", "gtol")
    assert res.fun < 1e-10
    np.testing.assert_allclose(res.x, np.ones(n), atol=1e-4)


def test_quadratic_matches_scipy():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(20, 20))
    H = A @ A.T + 0.1 * np.eye(20)              # positive definite, condition number ~1e3
    b = rng.normal(size=20)

    def quad(x):
        return float(0.5 * x @ H @ x - b @ x), H @ x - b

    ours = lbfgs.minimize(quad, np.zeros(20), max_iter=500, gtol=1e-10)
    ref = scipy.optimize.minimize(quad, np.zeros(20), jac=True, method="L-BFGS-B",
                                  options={"maxiter": 500, "ftol": 1e-15, "gtol": 1e-10})
    exact = np.linalg.solve(H, b)
    np.testing.assert_allclose(ours.x, exact, atol=1e-4)
    assert ours.fun == pytest.approx(ref.fun, rel=1e-9)


def test_lyapunov_shape_objective_matches_scipy(monkeypatch):
    """The fit's own objective (learn.discrete._fit_shape, a squared hinge): scipy's L-BFGS-B and ours end at
    the same loss on a LASA shape."""
    from learn.data import load_lasa
    from learn.discrete import DiscreteConfig, _fit_shape, _velocity_samples

    demos = load_lasa("Angle")
    X, Y = _velocity_samples([x / 40.0 for x in demos.x], demos.t)       # what the fit gives _fit_shape
    X, Y = X[::4], Y[::4]
    cfg = DiscreteConfig()
    rng = np.random.default_rng(0)
    Om = rng.normal(size=(cfg.g_features, 2)) * 2.0
    b = rng.uniform(0, 2 * np.pi, cfg.g_features)
    calls = []
    real = lbfgs.minimize

    def recording(fun, x0, **kw):
        calls.append(fun)
        return real(fun, x0, **kw)

    monkeypatch.setattr(lbfgs, "minimize", recording)
    a, nit, loss = _fit_shape(X, Y, cfg, Om, b, 0.5, 200)
    ref = scipy.optimize.minimize(calls[0], np.zeros(len(Om)), jac=True, method="L-BFGS-B",
                                  options={"maxiter": 200, "ftol": 1e-12, "gtol": 1e-9})
    assert nit > 5
    assert loss == pytest.approx(ref.fun, rel=1e-4)


@pytest.mark.parametrize("seed", range(20))
def test_the_line_search_meets_the_strong_wolfe_conditions(seed):
    """From random points along −∇f and along random descent directions of Rosenbrock, the step taken lowers f
    by at least c₁ α ∇fᵀd and leaves a slope of at most c₂ |∇fᵀd|."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, 4)
    f0, g0 = rosenbrock(x)
    d = -g0 if seed % 2 else rng.normal(size=4)
    if g0 @ d > 0:
        d = -d
    alpha = 1.0 / np.linalg.norm(d)
    a, f, g, n = lbfgs._wolfe_step(rosenbrock, x, f0, g0, d, alpha)
    assert a is not None and a > 0 and n <= lbfgs.MAX_EVALS
    assert (f, g) == (rosenbrock(x + a * d)[0], pytest.approx(rosenbrock(x + a * d)[1]))
    assert f <= f0 + lbfgs.C1 * a * (g0 @ d)
    assert abs(g @ d) <= lbfgs.C2 * abs(g0 @ d)


def test_steps_into_non_finite_values_are_shrunk():
    """f is +inf (or NaN) past x = 2: a minimum at 1.5 is still reached from 0, the line search backs off."""
    def walled(x):
        if x[0] > 2.0:
            return math.nan, np.full_like(x, math.nan)
        return float((x[0] - 1.5) ** 2 + (x[1] + 1) ** 2), np.array([2 * (x[0] - 1.5), 2 * (x[1] + 1)])

    res = lbfgs.minimize(walled, np.array([0.0, 0.0]), max_iter=100)
    np.testing.assert_allclose(res.x, [1.5, -1.0], atol=1e-6)


def test_stops():
    res = lbfgs.minimize(rosenbrock, np.ones(3))                    # at the minimum: gradient zero
    assert (res.reason, res.nit) == ("gtol", 0)
    res = lbfgs.minimize(rosenbrock, np.zeros(10), max_iter=5)
    assert (res.reason, res.nit) == ("max_iter", 5)
    assert res.fun < rosenbrock(np.zeros(10))[0]


def test_a_start_where_f_is_not_finite_is_refused():
    with pytest.raises(ValueError, match="not finite at the start"):
        lbfgs.minimize(lambda x: (math.nan, np.zeros_like(x)), np.zeros(2))


def test_a_function_with_no_descent_stops_with_the_line_search():
    """A gradient that lies (points uphill): no step lowers f; the start is returned, not a worse point."""
    def lying(x):
        return float(x @ x), -2 * x
    x0 = np.array([1.0, -2.0])
    res = lbfgs.minimize(lying, x0)
    assert res.reason == "line search"
    np.testing.assert_array_equal(res.x, x0)
