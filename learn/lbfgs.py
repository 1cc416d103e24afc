"""L-BFGS: unconstrained minimisation of a smooth f with its gradient, in numpy.

    x_{k+1} = x_k + α_k d_k,    d_k = −H_k ∇f(x_k)

H_k is the inverse-Hessian estimate from the last ``memory`` steps s_i = x_{i+1} − x_i, y_i = ∇f_{i+1} − ∇f_i,
applied by the two-loop recursion from H⁰ = (sᵀy / yᵀy) I. The step α_k meets the strong Wolfe conditions

    f(x + αd) ≤ f(x) + c₁ α ∇f(x)ᵀd,    |∇f(x + αd)ᵀd| ≤ c₂ |∇f(x)ᵀd|

(Nocedal & Wright, *Numerical Optimization*, Algorithms 7.4, 3.5 and 3.6), which gives sᵀy > 0, so every
H_k is positive definite and every d_k a descent direction. It stops at ``max_iter`` iterations, when
max |∇f| ≤ ``gtol``, when an iteration lowers f by at most ``ftol`` max(|f_k|, |f_{k+1}|, 1) (L-BFGS-B's
relative test), or when no step along d_k lowers f any more (the line search fails: f is at its floating-point
floor or not smooth there). A non-finite f counts as too large a step: the line search shrinks it.

One file and no scipy: ``learn fit`` needs one unconstrained minimiser, and ``scipy.optimize`` took 0.37 s to
import, an eighth of the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

Objective = Callable[[np.ndarray], "tuple[float, np.ndarray]"]   # x -> (f(x), ∇f(x))

C1, C2 = 1e-4, 0.9          # the Wolfe constants (sufficient decrease, curvature) usual for quasi-Newton steps
MAX_EVALS = 20              # function evaluations of one line search
EXPAND = 4.0                # bracketing phase: each trial step this many times the last


@dataclass(frozen=True)
class LbfgsResult:
    x: np.ndarray
    fun: float
    nit: int                # iterations (accepted steps)
    nfev: int               # evaluations of f and ∇f
    reason: str             # why it stopped: "max_iter", "gtol", "ftol" or "line search"


def minimize(fun: Objective, x0: np.ndarray, max_iter: int = 200, memory: int = 10, gtol: float = 1e-9,
             ftol: float = 1e-12) -> LbfgsResult:
    """The minimiser's end point from ``x0`` (see the module docstring); ``fun(x)`` returns (f, ∇f)."""
    x = np.array(x0, dtype=np.float64)
    f, g = fun(x)
    if not (math.isfinite(f) and np.isfinite(g).all()):
        raise ValueError("lbfgs.minimize: f or its gradient is not finite at the start")
    nfev = 1
    S: list[np.ndarray] = []
    Y: list[np.ndarray] = []
    rho: list[float] = []
    for k in range(max_iter):
        if not np.abs(g).max(initial=0.0) > gtol:
            return LbfgsResult(x, f, k, nfev, "gtol")
        d = -_two_loop(g, S, Y, rho)
        dg = float(g @ d)
        if not dg < 0:                                       # rounding left no descent: restart from −∇f
            S.clear(), Y.clear(), rho.clear()
            d, dg = -g, -float(g @ g)
        # the first step has no curvature to scale it: a step of length at most 1 (min(1, 1/|∇f|) along −∇f)
        alpha = min(1.0, 1.0 / math.sqrt(-dg)) if not S else 1.0
        step = _wolfe_step(fun, x, f, g, d, alpha)
        nfev += step[3]
        if step[0] is None:
            return LbfgsResult(x, f, k, nfev, "line search")
        a, f_new, g_new = step[0], step[1], step[2]
        s, y = a * d, g_new - g
        sy = float(s @ y)
        if sy > 1e-12 * math.sqrt(float(s @ s) * float(y @ y)):
            S.append(s), Y.append(y), rho.append(1.0 / sy)
            if len(S) > memory:
                S.pop(0), Y.pop(0), rho.pop(0)
        small = f - f_new <= ftol * max(abs(f), abs(f_new), 1.0)
        x, f, g = x + s, f_new, g_new
        if small:
            return LbfgsResult(x, f, k + 1, nfev, "ftol")
    return LbfgsResult(x, f, max_iter, nfev, "max_iter")


def _two_loop(g: np.ndarray, S: list[np.ndarray], Y: list[np.ndarray], rho: list[float]) -> np.ndarray:
    """H g for the inverse-Hessian estimate of the stored pairs (H⁰ = sᵀy / yᵀy I of the newest pair)."""
    q = g.copy()
    alphas = []
    for s, y, r in zip(reversed(S), reversed(Y), reversed(rho)):
        a = r * float(s @ q)
        q -= a * y
        alphas.append(a)
    if S:
        q *= 1.0 / (rho[-1] * float(Y[-1] @ Y[-1]))
    for s, y, r, a in zip(S, Y, rho, reversed(alphas)):
        q += (a - r * float(y @ q)) * s
    return q


def _wolfe_step(fun: Objective, x: np.ndarray, f0: float, g0: np.ndarray, d: np.ndarray,
                alpha: float) -> tuple[float | None, float, np.ndarray, int]:
    """(α, f(x + αd), ∇f(x + αd), evaluations) for a step meeting the strong Wolfe conditions; α None if
    ``MAX_EVALS`` evaluations found none. Brackets a step (Algorithm 3.5), then zooms into the bracket."""
    dg0 = float(g0 @ d)
    prev = (0.0, f0, dg0, g0)
    a = alpha
    for n in range(1, MAX_EVALS + 1):
        f, g = fun(x + a * d)
        f = float(f) if math.isfinite(f) else math.inf
        dg = float(g @ d) if math.isfinite(f) else math.nan
        trial = (a, f, dg, g)
        if f > f0 + C1 * a * dg0 or (n > 1 and f >= prev[1]):
            return _zoom(fun, x, f0, dg0, d, prev, trial, n)
        if abs(dg) <= -C2 * dg0:
            return a, f, g, n
        if dg >= 0:
            return _zoom(fun, x, f0, dg0, d, trial, prev, n)
        prev, a = trial, a * EXPAND
    return None, f0, g0, MAX_EVALS


def _zoom(fun: Objective, x: np.ndarray, f0: float, dg0: float, d: np.ndarray, lo: tuple, hi: tuple,
          n: int) -> tuple[float | None, float, np.ndarray, int]:
    """Algorithm 3.6: shrink the bracket [lo, hi] (lo: the lower f that meets sufficient decrease) by
    safeguarded cubic interpolation until a step meets the curvature condition."""
    while n < MAX_EVALS:
        a = _cubic_min(lo, hi)
        f, g = fun(x + a * d)
        n += 1
        f = float(f) if math.isfinite(f) else math.inf
        dg = float(g @ d) if math.isfinite(f) else math.nan
        if f > f0 + C1 * a * dg0 or f >= lo[1]:
            hi = (a, f, dg, g)
            continue
        if abs(dg) <= -C2 * dg0:
            return a, f, g, n
        if dg * (hi[0] - lo[0]) >= 0:
            hi = lo
        lo = (a, f, dg, g)
    # no step met the curvature condition: the best one found still lowers f, so it is taken
    return (lo[0], lo[1], lo[3], n) if lo[0] > 0 else (None, f0, lo[3], n)


def _cubic_min(lo: tuple, hi: tuple) -> float:
    """The minimiser of the cubic through f and f' at both ends, kept inside the middle 80 % of the bracket
    (the midpoint where the cubic has none, or an end's f is not finite)."""
    (a, fa, da, _), (b, fb, db, _) = lo, hi
    left, right = min(a, b), max(a, b)
    guard = 0.1 * (right - left)
    mid = 0.5 * (a + b)
    if not (math.isfinite(fb) and math.isfinite(db)):
        return mid
    d1 = da + db - 3.0 * (fa - fb) / (a - b)
    disc = d1 * d1 - da * db
    if disc < 0:
        return mid
    d2 = math.copysign(math.sqrt(disc), b - a)
    denom = db - da + 2.0 * d2
    if denom == 0:
        return mid
    t = b - (b - a) * (db + d2 - d1) / denom
    return min(max(t, left + guard), right - guard) if math.isfinite(t) else mid


__all__ = ["LbfgsResult", "minimize"]
