"""The benchmark's peers (learn/peers.py): SEDS is stable by its constraints, the GMR regresses,
CLF-DM's correction makes V decrease; and the per-shape comparison counts wins correctly."""

import numpy as np
import pytest

from learn.bench import compare_with_peers
from learn.peers import fit_clfdm, fit_gmm, fit_seds, gmr


def _arcs(n_demos: int = 3, n: int = 120):
    """Curved demos ending at the origin (normalised units) and their velocities."""
    xs, ys = [], []
    for i in range(n_demos):
        s = np.linspace(0, 1, n)
        r, ang = (1 - s) ** 1.5, np.pi * (0.8 + 0.2 * i) * (1 - s) + 0.4
        z = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        z -= z[-1]
        xs.append(z)
        ys.append(np.gradient(z, np.linspace(0, 2, n), axis=0))
    return np.concatenate(xs), np.concatenate(ys)


def test_gmr_fits_a_linear_field_exactly():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 2))
    A = np.array([[-1.0, 2.0], [-0.5, -1.5]])
    f = gmr(fit_gmm(np.hstack([X, X @ A.T]), K=2, seed=0), 2)
    np.testing.assert_allclose(f(X[:20]), X[:20] @ A.T, atol=1e-4)


def test_seds_is_globally_stable_and_fits():
    pytest.importorskip("torch")
    X, Y = _arcs()
    f = fit_seds(X, Y, K=3, iterations=100)
    z = np.random.default_rng(1).uniform(-3, 3, (2000, 2))
    assert ((z * f(z)).sum(1) < 0).all()                    # V = |x|² decreases: A_k + A_kᵀ ≺ 0
    err = np.linalg.norm(f(X) - Y, axis=1).mean() / np.linalg.norm(Y, axis=1).mean()
    assert err < 0.5


def test_clfdm_lyapunov_function_is_learned_and_the_correction_enforces_its_decrease():
    pytest.importorskip("torch")
    X, Y = _arcs()
    X, Y = 40 * X, 40 * Y                                    # mm, the units of CLF-DM's ρ₀ and κ₀
    f = fit_clfdm(X, Y, K=3, L=2)
    V, g = f.V.value_grad(X)
    assert np.mean((g * Y).sum(1) > 0) < 0.05                # the demos descend the learned V
    assert (V[np.linalg.norm(X, axis=1) > 1] > 0).all()
    x = np.random.default_rng(2).uniform(-60, 60, (2000, 2))
    g = f.V.value_grad(x)[1]
    rho = f.rho0 * (1 - np.exp(-f.kappa0 * (x * x).sum(1))) * np.linalg.norm(g, axis=1)
    assert ((g * f(x)).sum(1) <= -rho + 1e-9 * (1 + rho)).all()   # V̇ ≤ −ρ everywhere


def test_compare_with_peers_counts_shapes_won():
    rows = {"A": {"sea": 8, "vrmse": 5, "dtwd": 1}, "B": {"sea": 30, "vrmse": 1, "dtwd": 3}}
    peers = {"shapes": {s: {"DMP": {"sea": 20, "vrmse": 2, "dtwd": 2, "convergence": 1.0},
                            "SEDS": {"sea": 25, "vrmse": 3, "dtwd": 0.5, "convergence": 1.0}} for s in "AB"}}
    c = compare_with_peers(rows, peers)
    assert c["wins"] == {"sea": 1, "vrmse": 1, "dtwd": 0}
    assert c["best"]["A"] == {"sea": 20, "vrmse": 2, "dtwd": 0.5}
    assert c["vs_dmp"] == {"sea": True, "vrmse": False, "dtwd": False}   # means 19 vs 20, 3 vs 2, 2 vs 2
