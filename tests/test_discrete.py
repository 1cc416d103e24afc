"""The point-to-point model: stability by construction (untrained and trained), the numpy twin,
and a real (small) fit that converges from random starts."""

import numpy as np
import pytest
import torch

from learn.discrete import DiscreteConfig, DiscreteDS, DiscreteField, FitOptions, _rk4_step, fit_discrete
from learn.train import TrainSettings, set_seed


def _random_model(dim: int, seed: int, scale: float = 1.0) -> DiscreteDS:
    """An untrained model with deliberately large random weights (wild V and f)."""
    set_seed(seed)
    m = DiscreteDS(DiscreteConfig(dim=dim, hidden_f=(16, 16), hidden_g=(8,)))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(scale * torch.randn_like(p))
    return m.double()


def _points(dim: int, n: int, seed: int) -> np.ndarray:
    """Random points at radii from 1e-6 to 1e3 (normalised units): near the target and very far."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 10 ** rng.uniform(-6, 3, size=(n, 1))


def _assert_stable(field: DiscreteField, z: np.ndarray) -> None:
    v, gV = field.velocity(z), field.lyapunov_grad(z)
    V = field.lyapunov(z)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(gV))
    assert np.all(V > 0)
    assert np.all(np.einsum("ij,ij->i", gV, v) < 0), "V-dot must be negative off the target"
    assert np.all(np.einsum("ij,ij->i", gV, z) > 0), "grad V . z > 0: no spurious critical point"
    c = field.cfg
    bound = 2 * c.speed_bound * np.sqrt(c.dim)
    assert np.all(np.linalg.norm(v, axis=1) <= bound + field.alpha * bound ** 2 + field.kappa * c.rho)
    assert np.array_equal(field.velocity(np.zeros((1, field.dim))), np.zeros((1, field.dim)))  # one point
    assert np.array_equal(field.velocity(np.zeros((3, field.dim))), np.zeros((3, field.dim)))  # batch


@pytest.mark.parametrize("dim,seed", [(2, 0), (2, 1), (3, 2), (5, 3)])
def test_untrained_random_networks_are_stable(dim, seed):
    field = _random_model(dim, seed, scale=2.0).to_field()
    _assert_stable(field, _points(dim, 20000, seed))


def test_velocity_is_continuous_at_the_target():
    field = _random_model(2, 4, scale=2.0).to_field()
    for r in (1e-2, 1e-4, 1e-6):
        z = _points(2, 200, 5)
        z = z / np.linalg.norm(z, axis=1, keepdims=True) * r
        assert np.abs(field.velocity(z)).max() < 50 * r   # |ż| = O(|z|): no 1/|z| blow-up


@pytest.mark.parametrize("dim", [2, 3])
def test_numpy_twin_equals_torch(dim):
    model = _random_model(dim, 6, scale=1.0)
    field = model.to_field()
    z = _points(dim, 500, 7)
    zt = torch.tensor(z, requires_grad=True)
    v_torch = model(zt).detach().numpy()
    V_torch = model.lyapunov(zt)
    (g_torch,) = torch.autograd.grad(V_torch.sum(), zt)   # autograd checks the hand-written backward
    np.testing.assert_allclose(field.velocity(z), v_torch, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(field.lyapunov(z), V_torch.detach().numpy(), rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(field.lyapunov_grad(z), g_torch.numpy(), rtol=1e-6, atol=1e-12)
    # one point (the serving path) gives the same as the batch
    np.testing.assert_allclose(field.velocity(z[:1]), v_torch[:1], rtol=1e-6, atol=1e-12)


def test_training_rk4_step_with_shared_constants_matches_the_numpy_field():
    """The rollout loss integrates with per-iteration constants (F(0), α, 2κρ²) and fused
    multiply-adds; it must be the same RK4 of the same field the numpy twin serves."""
    model = _random_model(2, 9, scale=1.0)
    field = model.to_field()
    z = _points(2, 50, 10).clip(-5, 5)
    dt = np.linspace(0.01, 0.3, len(z))[:, None]
    dtt = torch.tensor(dt)
    got = _rk4_step(model, torch.tensor(z), dtt, 0.5 * dtt, dtt / 6, model.constants()).detach().numpy()
    k1 = field.velocity(z)
    k2 = field.velocity(z + 0.5 * dt * k1)
    k3 = field.velocity(z + 0.5 * dt * k2)
    k4 = field.velocity(z + dt * k3)
    np.testing.assert_allclose(got, z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), rtol=1e-6, atol=1e-12)


def test_from_arrays_round_trip_and_bad_arrays():
    field = _random_model(2, 8).to_field()
    again = DiscreteField.from_arrays(field.config, {k: v.copy() for k, v in field.arrays.items()})
    z = _points(2, 50, 9)
    np.testing.assert_array_equal(again.velocity(z), field.velocity(z))
    broken = dict(field.arrays)
    del broken["g.W0"]
    with pytest.raises(ValueError, match="missing array 'g.W0'"):
        DiscreteField.from_arrays(field.config, broken)
    broken = dict(field.arrays, **{"f.W1": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="f.W1"):
        DiscreteField.from_arrays(field.config, broken)
    broken = dict(field.arrays, **{"f.b0": np.full(16, np.nan)})
    with pytest.raises(ValueError, match="not finite"):
        DiscreteField.from_arrays(field.config, broken)
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        field.velocity(np.zeros((4, 3)))


def _arc_demos(n_demos: int = 3, n: int = 200) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Curved point-to-point demos ending at the origin (normalised units), ~2 s each."""
    zs, ts = [], []
    for i in range(n_demos):
        s = np.linspace(0, 1, n)
        phase = 0.2 * i
        r = (1 - s) ** 1.5
        ang = np.pi * (0.9 + phase) * (1 - s) + 0.5
        zs.append(np.stack([r * np.cos(ang), r * np.sin(ang)], 1))
        zs[-1] -= zs[-1][-1]
        ts.append(np.linspace(0, 2.0, n))
    return zs, ts


@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    zs, ts = _arc_demos()
    settings = TrainSettings(lr=1e-2, iterations=150, rollout_iterations=15, rollout_horizon=5, seed=0)
    options = FitOptions(config=DiscreteConfig(hidden_f=(32, 32), hidden_g=(16,)), rollout_stride=20)
    field, info = fit_discrete(zs, ts, settings, progress=False, options=options)
    return field, info, zs, ts


def test_trained_model_fits_is_stable_and_converges(trained):
    field, info, zs, ts = trained
    assert info["iterations"] > 0 and np.isfinite(info["best_loss"])
    assert info["settings"]["iterations"] == 150
    _assert_stable(field, _points(2, 20000, 10))
    # it learned something: velocity error well below the demos' own speed
    err = [np.linalg.norm(field.velocity(z) - np.gradient(z, t, axis=0), axis=1).mean() for z, t in zip(zs, ts)]
    speed = [np.linalg.norm(np.gradient(z, t, axis=0), axis=1).mean() for z, t in zip(zs, ts)]
    assert np.mean(err) < 0.3 * np.mean(speed)
    # convergence from random starts inside and well outside the data (RK4, 20 s)
    rng = np.random.default_rng(11)
    x = rng.uniform(-3, 3, size=(200, 2))
    dt = 0.01
    for _ in range(2000):
        k1 = field.velocity(x)
        k2 = field.velocity(x + 0.5 * dt * k1)
        k3 = field.velocity(x + 0.5 * dt * k2)
        k4 = field.velocity(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.linalg.norm(x, axis=1).max() < 1e-2


def test_fit_is_reproducible_with_a_seed(trained):
    field, _, zs, ts = trained
    settings = TrainSettings(lr=1e-2, iterations=150, rollout_iterations=15, rollout_horizon=5, seed=0)
    options = FitOptions(config=DiscreteConfig(hidden_f=(32, 32), hidden_g=(16,)), rollout_stride=20)
    again, _ = fit_discrete(zs, ts, settings, progress=False, options=options)
    for k in field.arrays:
        np.testing.assert_array_equal(again.arrays[k], field.arrays[k])


@pytest.mark.parametrize("z,t,message", [
    ([], [], "no demonstrations"),
    ([np.zeros((1, 2))], [np.zeros(1)], "demo 0 needs >= 2 samples"),
    ([np.full((5, 2), np.nan)], [np.arange(5.0)], "demo 0 contains NaN"),
    ([np.zeros((5, 2)), np.zeros((5, 3))], [np.arange(5.0)] * 2, r"demo 1 has shape \(5, 3\)"),
    ([np.zeros((5, 2))], [np.zeros(5)], "not strictly increasing"),
])
def test_fit_rejects_bad_demos(z, t, message):
    with pytest.raises(ValueError, match=message):
        fit_discrete(z, t, TrainSettings(), progress=False)
