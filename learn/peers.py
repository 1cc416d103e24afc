"""Peer methods for the LASA benchmark (bench only; the engine never imports this module).

Every peer works in the coordinates the engine uses (target at the origin, divided by the data's
largest radius, time unscaled) and is scored by the same ``learn.metrics`` code.

**DMP** — the ``movement_primitives`` package (dfki-ric, optional extra ``bench``): one discrete
DMP per shape, ``τ ÿ = α(β(g − y) − τ ẏ) + f(s)`` with 10 weights per dimension, the weights the
mean of those imitated from each training demo, executed for the demos' mean duration from each
demo's start to the common goal. A DMP is time-indexed, not a field: its Vrmse compares the demo's
velocity at step k with the DMP's at the same time of its reproduction; convergence runs the DMP
from each grid start for 5 mean durations.

**SEDS** (Khansari-Zadeh & Billard, "Learning stable nonlinear dynamical systems with Gaussian
mixture models", IEEE T-RO 2011), the MSE variant::

    ẋ = Σ_k h_k(x) A_k x,   h_k = π_k N(x | μ_k, Σ_k) / Σ_j π_j N(x | μ_j, Σ_j)      (b_k = −A_k x* = 0)
    subject to  A_k + A_kᵀ ≺ 0,  Σ_k ≻ 0

with ``A_k = −(L_k L_kᵀ + εI) + (S_k − S_kᵀ)`` (exactly the matrices with negative-definite
symmetric part), Σ_k by Cholesky factors; initialised by EM on (x, ẋ) and optimised by L-BFGS on
the mean squared velocity error. Globally asymptotically stable with V = |x|².

**CLF-DM** (Khansari-Zadeh & Billard, "Learning control Lyapunov function to ensure stability of
dynamical system-based robot reaching motions", RAS 2014), in the demos' own units (LASA: mm) with
the target at the origin, as the authors' code runs it: an unconstrained GMR f̂ on (x, ẋ) (K = 10,
EM), a WSAQF control Lyapunov function learned from the demos::

    V(x) = π₀ xᵀP₀x + Σ_{l=1..L} π_l [xᵀ P_l (x − μ_l)]₊²      (L = 2, π on the simplex)
    P_l = S_l + skew,  eig(S_l) ≥ 0.1,  tr S_l = 1              (the constraints, by construction)

by minimising ``J = Σ_{V̇>0} ψ² − w Σ_{V̇<0} ψ²``, ``ψ = ∇V·ẋ / (|∇V||ẋ| + w)`` (w = 1e-4; L-BFGS,
best of three seeded starts), and the online correction (the GMR is not shifted: f̂(0) ≠ 0)::

    ẋ = f̂ + u,   u = −(∇V·f̂ + ρ) ∇V/|∇V|²  where ∇V·f̂ + ρ ≥ 0, else 0
    ρ(x) = ρ₀ (1 − exp(−κ₀|x|²)) |∇V|,   ρ₀ = 1 mm/s, κ₀ = 0.1 mm⁻²

so V̇ ≤ −ρ: the speed along −∇V is at least ρ₀(1 − e^(−κ₀|x|²)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# ---------------------------------------------------------------- GMM / GMR (numpy EM)


@dataclass
class GMM:
    pi: np.ndarray      # (K,)
    mu: np.ndarray      # (K, D)
    cov: np.ndarray     # (K, D, D)


def _log_gauss(X: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(X | mu_k, cov_k), (N, K)."""
    L = np.linalg.cholesky(cov)                                        # (K, D, D)
    diff = X[:, None, :] - mu[None]                                    # (N, K, D)
    sol = np.linalg.solve(L[None], diff[..., None])[..., 0]            # L⁻¹ (x − μ)
    logdet = 2 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    return -0.5 * ((sol ** 2).sum(-1) + logdet + X.shape[1] * math.log(2 * math.pi))


def fit_gmm(X: np.ndarray, K: int, seed: int = 0, iterations: int = 100, reg: float = 1e-5) -> GMM:
    """EM for a full-covariance GMM, initialised by k-means++-seeded k-means."""
    rng = np.random.default_rng(seed)
    N, D = X.shape
    mu = X[[rng.integers(N)]]
    for _ in range(1, K):
        d2 = ((X[:, None] - mu[None]) ** 2).sum(-1).min(1)
        mu = np.vstack([mu, X[rng.choice(N, p=d2 / d2.sum())]])
    for _ in range(20):
        lab = ((X[:, None] - mu[None]) ** 2).sum(-1).argmin(1)
        mu = np.stack([X[lab == k].mean(0) if np.any(lab == k) else mu[k] for k in range(K)])
    cov = np.stack([np.cov(X.T) / K ** 2 + reg * np.eye(D)] * K)
    pi = np.full(K, 1.0 / K)
    for _ in range(iterations):
        lp = _log_gauss(X, mu, cov) + np.log(pi)
        R = np.exp(lp - lp.max(1, keepdims=True))
        R /= R.sum(1, keepdims=True)
        Nk = R.sum(0) + 1e-12
        pi, mu = Nk / N, (R.T @ X) / Nk[:, None]
        diff = X[:, None] - mu[None]
        cov = np.einsum("nk,nki,nkj->kij", R, diff, diff) / Nk[:, None, None] + reg * np.eye(D)
    return GMM(pi, mu, cov)


def gmr(g: GMM, d: int):
    """ẋ = E[ẋ | x] of a GMM on (x, ẋ): a velocity function of x (N, d)."""
    Sxx, Syx = g.cov[:, :d, :d], g.cov[:, d:, :d]
    A = Syx @ np.linalg.inv(Sxx)                                       # (K, d, d)
    mx, my = g.mu[:, :d], g.mu[:, d:]
    marg = GMM(g.pi, mx, Sxx)

    def f(x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(x)
        lp = _log_gauss(x, marg.mu, marg.cov) + np.log(marg.pi)
        h = np.exp(lp - lp.max(1, keepdims=True))
        h /= h.sum(1, keepdims=True)
        local = my[None] + np.einsum("kij,nkj->nki", A, x[:, None] - mx[None])
        return (h[..., None] * local).sum(1)
    return f


# ---------------------------------------------------------------- SEDS


def fit_seds(X: np.ndarray, Y: np.ndarray, K: int = 5, seed: int = 0, iterations: int = 300, eps: float = 1e-3):
    """SEDS (MSE objective) on normalised samples X (N, d) → velocities Y. Returns f(x)."""
    import torch

    d = X.shape[1]
    g = fit_gmm(np.hstack([X, Y]), K, seed)
    A0 = g.cov[:, d:, :d] @ np.linalg.inv(g.cov[:, :d, :d])
    f64 = torch.float64
    Xt, Yt = torch.tensor(X, dtype=f64), torch.tensor(Y, dtype=f64)
    sym = 0.5 * (A0 + A0.transpose(0, 2, 1))
    w, U = np.linalg.eigh(-sym)                                        # init: nearest admissible A
    P0 = np.einsum("kij,kj,klj->kil", U, np.maximum(w, 0.05), U)
    p = {"logpi": torch.tensor(np.log(g.pi), dtype=f64),
         "mu": torch.tensor(g.mu[:, :d], dtype=f64),
         "Lx": torch.tensor(np.linalg.cholesky(g.cov[:, :d, :d]), dtype=f64),
         "LA": torch.tensor(np.linalg.cholesky(P0 + 1e-9 * np.eye(d)), dtype=f64),
         "S": torch.tensor(0.25 * (A0 - A0.transpose(0, 2, 1)), dtype=f64)}
    for v in p.values():
        v.requires_grad_(True)
    eye = torch.eye(d, dtype=f64)

    def field(x, q):
        Lx = torch.tril(q["Lx"])
        diff = x[:, None] - q["mu"][None]
        sol = torch.linalg.solve_triangular(Lx[None], diff[..., None], upper=False)[..., 0]
        lp = -0.5 * (sol ** 2).sum(-1) - torch.log(torch.diagonal(Lx, dim1=1, dim2=2).abs()).sum(1) + q["logpi"]
        h = torch.softmax(lp, 1)
        LA = torch.tril(q["LA"])
        A = -(LA @ LA.transpose(1, 2) + eps * eye) + (q["S"] - q["S"].transpose(1, 2))
        return torch.einsum("nk,kij,nj->ni", h, A, x), A

    opt = torch.optim.LBFGS(list(p.values()), max_iter=iterations, line_search_fn="strong_wolfe")
    scale = float((Yt ** 2).sum(1).mean())

    def closure():
        opt.zero_grad()
        loss = ((field(Xt, p)[0] - Yt) ** 2).sum(1).mean() / scale
        loss.backward()
        return loss
    opt.step(closure)
    q = {k: v.detach() for k, v in p.items()}
    return lambda x: field(torch.tensor(np.atleast_2d(x), dtype=f64), q)[0].numpy()


# ---------------------------------------------------------------- CLF-DM


@dataclass
class WSAQF:
    """V(x) = π₀ xᵀP₀x + Σ_l π_l [xᵀP_l(x − μ_l)]₊² (μ₀ = 0): the CLF-DM Lyapunov candidate."""
    pi: np.ndarray      # (L+1,)
    mu: np.ndarray      # (L+1, d), mu[0] = 0
    P: np.ndarray       # (L+1, d, d)

    def value_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.atleast_2d(x)
        P0 = self.P[0]
        V = self.pi[0] * ((x @ P0) * x).sum(1)
        g = self.pi[0] * x @ (P0 + P0.T).T
        for pi, mu, P in zip(self.pi[1:], self.mu[1:], self.P[1:]):
            a = np.maximum(((x @ P) * (x - mu)).sum(1), 0.0)
            V = V + pi * a * a
            g = g + (2 * pi * a)[:, None] * ((x - mu) @ P.T + x @ P)
        return V, g


def _wsaqf_from(theta, d: int, L: int, eig_min: float = 0.1):
    """Unconstrained θ → (π, μ, P) satisfying the WSAQF constraints exactly (torch)."""
    import torch

    sizes = [L + 1, L * d, (L + 1) * d * d, (L + 1) * d * d]
    logpi, mu, M, K = torch.split(theta, sizes)
    M, K = M.reshape(L + 1, d, d), K.reshape(L + 1, d, d)
    eye = torch.eye(d, dtype=theta.dtype)
    MM = M @ M.transpose(1, 2) + 1e-9 * eye
    S = eig_min * eye + (1 - eig_min * d) * MM / torch.diagonal(MM, dim1=1, dim2=2).sum(1)[:, None, None]
    return (torch.softmax(logpi, 0), torch.cat([torch.zeros(1, d, dtype=theta.dtype), mu.reshape(L, d)]),
            S + (K - K.transpose(1, 2)))


def fit_wsaqf(X: np.ndarray, Y: np.ndarray, L: int = 2, seed: int = 0, w: float = 1e-4, starts: int = 3,
              iterations: int = 500) -> list[WSAQF]:
    """WSAQFs minimising CLF-DM's cost J on samples X → velocities Y, one per start (L-BFGS)."""
    import torch
    from scipy.optimize import minimize

    d = X.shape[1]
    f64 = torch.float64
    Xt, Yt = torch.tensor(X, dtype=f64), torch.tensor(Y, dtype=f64)
    speed = Yt.norm(dim=1)
    rng = np.random.default_rng(seed)

    def objective(th: np.ndarray) -> tuple[float, np.ndarray]:
        t = torch.tensor(th, dtype=f64, requires_grad=True)
        pi, mu, P = _wsaqf_from(t, d, L)
        g = pi[0] * Xt @ (P[0] + P[0].T).T
        for l in range(1, L + 1):
            a = torch.relu(((Xt @ P[l]) * (Xt - mu[l])).sum(1))
            g = g + (2 * pi[l] * a)[:, None] * ((Xt - mu[l]) @ P[l].T + Xt @ P[l])
        vdot = (g * Yt).sum(1)
        psi = vdot / (g.norm(dim=1) * speed + w)
        J = torch.where(vdot > 0, psi ** 2, -w * psi ** 2).sum()
        J.backward()
        return float(J.detach()), t.grad.numpy().copy()

    out = []
    for r in range(starts):       # the authors' start (π uniform, μ = 0, P = I), then random ones
        th0 = np.concatenate([np.zeros(L + 1), (rng.normal(size=(L, d)) * X.std(0) * (r > 0)).ravel(),
                              (np.eye(d) + 0.3 * (r > 0) * rng.normal(size=(L + 1, d, d))).ravel(),
                              np.zeros((L + 1) * d * d)])
        res = minimize(objective, th0, jac=True, method="L-BFGS-B", options={"maxiter": iterations})
        out.append(WSAQF(*(v.numpy() for v in _wsaqf_from(torch.tensor(res.x, dtype=f64), d, L))))
    return out


@dataclass
class CLFDM:
    """ẋ = f̂(x) + u(x): the GMR corrected by the learned control Lyapunov function (module doc)."""
    fhat: object
    V: WSAQF
    rho0: float = 1.0
    kappa0: float = 0.1

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(x)
        v = self.fhat(x)
        g = self.V.value_grad(x)[1]
        gg = (g * g).sum(1)
        c = (g * v).sum(1) + self.rho0 * (1 - np.exp(-self.kappa0 * (x * x).sum(1))) * np.sqrt(gg)
        return v - (np.where(c >= 0, c, 0.0) / (gg + 1e-300))[:, None] * g


def fit_clfdm(X: np.ndarray, Y: np.ndarray, K: int = 10, L: int = 2, seed: int = 0, rho0: float = 1.0,
              kappa0: float = 0.1, starts: int = 3, score=None) -> CLFDM:
    """CLF-DM on samples X (N, d) → velocities Y, target at the origin, in the units ρ₀ and κ₀ are for.

    ``score(field) → float``: of the WSAQFs from ``starts`` starts, keep the one whose corrected field
    scores lowest (the benchmark passes the training reproductions' error); default the lowest J."""
    fhat = gmr(fit_gmm(np.hstack([X, Y]), K, seed), X.shape[1])
    fields = [CLFDM(fhat, V, rho0, kappa0) for V in fit_wsaqf(X, Y, L, seed, starts=starts if score else 1)]
    return min(fields, key=score) if score else fields[0]


# ---------------------------------------------------------------- DMP (movement_primitives)


@dataclass
class DMPPeer:
    """One DMP for a shape (weights averaged over the training demos), in normalised coordinates."""
    weights: np.ndarray
    duration: float
    dt: float
    n_weights: int = 10

    def _dmp(self, start: np.ndarray):
        """A DMP from ``start`` (d,), or — dimensions being independent — one of dimension N·d that
        runs N starts (N, d) at once."""
        from movement_primitives.dmp import DMP

        start = np.asarray(start, dtype=np.float64)
        n = 1 if start.ndim == 1 else len(start)
        dmp = DMP(n_dims=start.size, execution_time=self.duration, dt=self.dt, n_weights_per_dim=self.n_weights,
                  int_dt=self.dt)
        dmp.set_weights(np.tile(self.weights.reshape(-1, self.n_weights), (n, 1)).ravel())
        dmp.configure(start_y=start.ravel(), goal_y=np.zeros(start.size))
        return dmp

    def reproduce(self, start: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at the times t (from t[0]) of a run from ``start``."""
        T, Y = self._dmp(start).open_loop(run_t=max(float(t[-1] - t[0]), self.duration))
        Yd = np.gradient(Y, T, axis=0)
        tt = t - t[0]
        return (np.stack([np.interp(tt, T, Y[:, j]) for j in range(Y.shape[1])], 1),
                np.stack([np.interp(tt, T, Yd[:, j]) for j in range(Y.shape[1])], 1))

    def end_points(self, starts: np.ndarray, run_time: float) -> np.ndarray:
        """Where runs from ``starts`` (N, d) are after ``run_time`` s."""
        return self._dmp(starts).open_loop(run_t=run_time)[1][-1].reshape(starts.shape)


def fit_dmp(zs: list[np.ndarray], ts: list[np.ndarray], n_weights: int = 10) -> DMPPeer:
    from movement_primitives.dmp import DMP

    duration = float(np.mean([t[-1] - t[0] for t in ts]))
    dt = float(np.mean([np.mean(np.diff(t)) for t in ts]))
    ws = []
    for z, t in zip(zs, ts):
        dmp = DMP(n_dims=z.shape[1], execution_time=float(t[-1] - t[0]), dt=dt, n_weights_per_dim=n_weights)
        dmp.imitate(t - t[0], z)
        ws.append(dmp.get_weights())
    return DMPPeer(np.mean(ws, 0), duration, dt, n_weights)


# ---------------------------------------------------------------- scoring on protocol lasa-v1

PEER_NAMES = ("DMP", "CLF-DM", "SEDS")


def score_peer(name: str, demos, train: list[int], test: list[int], seed: int = 0, stride: int = 4) -> dict:
    """Fit peer ``name`` on demos ``train`` of a LASA shape and score demos ``test`` (raw mm)."""
    from learn.metrics import dtwds, grid_starts, bbox, swept_error_area, discrete_metrics
    from learn.rollout import reproduce_all

    ends = np.stack([demos.x[i][-1] for i in train])
    origin = ends.mean(0)
    allx = np.concatenate([demos.x[i] for i in train])
    scale = float(np.max(np.linalg.norm(allx - origin, axis=1)))
    zs = [(demos.x[i] - origin) / scale for i in train]
    ts = [demos.t[i] for i in train]
    xs_test, ts_test = [demos.x[i] for i in test], [demos.t[i] for i in test]
    if name == "DMP":
        dmp = fit_dmp(zs, ts)
        sea, vr, xhs = [], [], []
        for x, t in zip(xs_test, ts_test):
            y, yd = dmp.reproduce((x[0] - origin) / scale, t)
            xh = origin + scale * y
            v = np.gradient(x, t, axis=0)
            sea.append(swept_error_area(x, xh))
            vr.append(float(np.sqrt(np.mean(((v - scale * yd) ** 2).sum(1)))))
            xhs.append(xh)
        dw = dtwds(xs_test, xhs)
        lo, hi = bbox(xs_test)
        duration = float(np.mean([t[-1] - t[0] for t in ts_test]))
        ends_ = origin + scale * dmp.end_points((grid_starts(lo, hi) - origin) / scale, 5 * duration)
        conv = float(np.mean(np.linalg.norm(ends_ - origin, axis=1) <= 1.0))
        return {"sea": float(np.mean(sea)), "vrmse": float(np.mean(vr)), "dtwd": float(np.mean(dw)),
                "convergence": conv}
    X = np.concatenate([z[::stride] for z in zs])
    Y = np.concatenate([np.gradient(z, t, axis=0)[::stride] for z, t in zip(zs, ts)])
    if name == "SEDS":
        f = fit_seds(X, Y, seed=seed)
        vel = lambda x: scale * f((np.asarray(x) - origin) / scale)   # noqa: E731
    else:       # CLF-DM in the demos' units (mm): its constants ρ₀, κ₀ are physical
        train_x, train_t = [demos.x[i] - origin for i in train], [demos.t[i] for i in train]

        def reproduction_error(f) -> float:
            sub = [np.r_[np.arange(0, len(t), 8), len(t) - 1] for t in train_t]
            with np.errstate(all="ignore"):
                rep = reproduce_all(f, [t[i] for t, i in zip(train_t, sub)], [x[0] for x in train_x])
            err = float(np.mean([((r - x[i]) ** 2).sum(1).mean() for r, x, i in zip(rep, train_x, sub)]))
            return err if math.isfinite(err) else math.inf
        f = fit_clfdm(scale * X, scale * Y, seed=seed, score=reproduction_error)
        vel = lambda x: f(np.asarray(x) - origin)   # noqa: E731
    m = discrete_metrics(vel, xs_test, ts_test, origin)
    return {"sea": m.sea, "vrmse": m.vrmse, "dtwd": m.dtwd, "convergence": m.convergence}


__all__ = ["GMM", "fit_gmm", "gmr", "fit_seds", "WSAQF", "fit_wsaqf", "CLFDM", "fit_clfdm", "DMPPeer", "fit_dmp", "PEER_NAMES", "score_peer"]
