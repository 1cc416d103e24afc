"""The point-to-point model: stability by construction (random and trained weights), closed-form
∇V against finite differences, the one-point serving path against the batch, and a real (small)
fit that converges from random starts."""

import numpy as np
import pytest

from learn.discrete import DiscreteConfig, DiscreteField, fit_discrete
from learn.train import TrainSettings


def _random_field(dim: int, seed: int, scale: float = 1.0) -> DiscreteField:
    """Deliberately wild weights: large proposal weights and a strongly varying Lyapunov shape."""
    rng = np.random.default_rng(seed)
    D, Dg = 40, 16
    cfg = DiscreteConfig(dim=dim, k=0.3)
    arrays = {"C": rng.normal(size=(D, dim)), "S": rng.uniform(0.05, 0.5, D), "W": scale * 5 * rng.normal(size=(D, dim)),
              "Om": 3 * rng.normal(size=(Dg, dim)), "b": rng.uniform(0, 2 * np.pi, Dg),
              "a": scale * 2 * rng.normal(size=Dg)}
    return DiscreteField(cfg, arrays)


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
    assert np.array_equal(field.velocity(np.zeros((1, field.dim))), np.zeros((1, field.dim)))  # one point
    assert np.array_equal(field.velocity(np.zeros((3, field.dim))), np.zeros((3, field.dim)))  # batch


@pytest.mark.parametrize("dim,seed", [(2, 0), (2, 1), (3, 2), (5, 3)])
def test_random_weights_are_stable(dim, seed):
    _assert_stable(_random_field(dim, seed, scale=2.0), _points(dim, 20000, seed))


def test_velocity_is_continuous_at_the_target():
    field = _random_field(2, 4, scale=2.0)
    for r in (1e-2, 1e-4, 1e-6):
        z = _points(2, 200, 5)
        z = z / np.linalg.norm(z, axis=1, keepdims=True) * r
        assert np.abs(field.velocity(z)).max() < 1e3 * r   # |ż| = O(|z|): no 1/|z| blow-up


@pytest.mark.parametrize("dim", [2, 3])
def test_closed_form_gradient_and_one_point_path(dim):
    field = _random_field(dim, 6)
    z = _points(dim, 300, 7).clip(-20, 20)
    z = z[np.linalg.norm(z, axis=1) > 1e-3]
    h = 1e-6
    num = np.stack([(field.lyapunov(z + h * e) - field.lyapunov(z - h * e)) / (2 * h) for e in np.eye(dim)], 1)
    np.testing.assert_allclose(field.lyapunov_grad(z), num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    batch = field.velocity(z)
    one = np.stack([field.velocity(p[None])[0] for p in z])
    np.testing.assert_allclose(one, batch, rtol=1e-10, atol=1e-12 * np.abs(batch).max())


def test_from_arrays_round_trip_and_bad_arrays():
    field = _random_field(2, 8)
    again = DiscreteField.from_arrays(field.config, {k: v.copy() for k, v in field.arrays.items()})
    z = _points(2, 50, 9)
    np.testing.assert_array_equal(again.velocity(z), field.velocity(z))
    broken = dict(field.arrays)
    del broken["a"]
    with pytest.raises(ValueError, match="missing array 'a'"):
        DiscreteField.from_arrays(field.config, broken)
    with pytest.raises(ValueError, match="'W' has shape"):
        DiscreteField.from_arrays(field.config, dict(field.arrays, W=np.zeros((3, 3))))
    with pytest.raises(ValueError, match="NaN/inf"):
        DiscreteField.from_arrays(field.config, dict(field.arrays, b=np.full(16, np.nan)))
    with pytest.raises(ValueError, match="unknown keys"):
        DiscreteField.from_arrays({**field.config, "hidden_f": [64]}, field.arrays)
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        field.velocity(np.zeros((4, 3)))


def _arc_demos(n_demos: int = 3, n: int = 200) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Curved point-to-point demos ending at the origin (normalised units), ~2 s each."""
    zs, ts = [], []
    for i in range(n_demos):
        s = np.linspace(0, 1, n)
        r = (1 - s) ** 1.5
        ang = np.pi * (0.9 + 0.2 * i) * (1 - s) + 0.5
        zs.append(np.stack([r * np.cos(ang), r * np.sin(ang)], 1))
        zs[-1] -= zs[-1][-1]
        ts.append(np.linspace(0, 2.0, n))
    return zs, ts


@pytest.fixture(scope="module")
def trained():
    zs, ts = _arc_demos()
    field, info = fit_discrete(zs, ts, TrainSettings(seed=0), progress=False)
    return field, info, zs, ts


def test_trained_model_fits_is_stable_and_converges(trained):
    field, info, zs, ts = trained
    assert info["iterations"] > 0 and info["violations"] < 0.05
    _assert_stable(field, _points(2, 20000, 10))
    # it learned something: velocity error well below the demos' own speed
    err = [np.linalg.norm(field.velocity(z) - np.gradient(z, t, axis=0), axis=1).mean() for z, t in zip(zs, ts)]
    speed = [np.linalg.norm(np.gradient(z, t, axis=0), axis=1).mean() for z, t in zip(zs, ts)]
    assert np.mean(err) < 0.1 * np.mean(speed)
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


def test_polish_brings_the_reproductions_closer_to_the_demos(trained):
    field, info, zs, ts = trained
    unpolished, info0 = fit_discrete(zs, ts, TrainSettings(seed=0), progress=False, config=DiscreteConfig(polish=0))
    np.testing.assert_array_equal(unpolished.arrays["Om"], field.arrays["Om"])     # same V: only W moved
    assert not np.array_equal(unpolished.arrays["W"], field.arrays["W"])
    assert info["reproduction_rms"] < info0["reproduction_rms"], (info["reproduction_rms"], info0["reproduction_rms"])


def test_fit_is_reproducible_with_a_seed(trained):
    field, _, zs, ts = trained
    again, _ = fit_discrete(zs, ts, TrainSettings(seed=0), progress=False)
    for k in field.arrays:
        np.testing.assert_array_equal(again.arrays[k], field.arrays[k])
    other, _ = fit_discrete(zs, ts, TrainSettings(seed=1), progress=False)
    assert not np.array_equal(other.arrays["Om"], field.arrays["Om"])


@pytest.mark.parametrize("z,t,message", [
    ([], [], "no demonstrations"),
    ([np.zeros((1, 2))], [np.zeros(1)], "demo 0 needs >= 2 samples"),
    ([np.full((5, 2), np.nan)], [np.arange(5.0)], "demo 0 contains NaN"),
    ([np.zeros((5, 2)), np.zeros((5, 3))], [np.arange(5.0)] * 2, r"demo 1 has shape \(5, 3\)"),
    ([np.zeros((5, 2))], [np.zeros(5)], "not strictly increasing"),
    ([np.zeros((5, 2))], [np.arange(5.0)], "do not move"),
])
def test_fit_rejects_bad_demos(z, t, message):
    with pytest.raises(ValueError, match=message):
        fit_discrete(z, t, TrainSettings(), progress=False)


def test_ridge_normal_equations_summed_in_blocks_equal_the_whole_product(trained):
    from learn.discrete import _ridge_normal_equations

    field = trained[0]
    rng = np.random.default_rng(3)
    x, y = rng.normal(scale=0.5, size=(50, 2)), rng.normal(size=(50, 2))
    P = field._units(x) - np.exp(-(x * x).sum(1) / (2 * field.cfg.offset_width ** 2))[:, None] * field._phi0
    sat = 1.0 / np.sqrt(1.0 + (x * x).sum(1) / field.cfg.R ** 2)
    PtP, PtY = _ridge_normal_equations(field, x, y, block=7)
    np.testing.assert_allclose(PtP, P.T @ P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(PtY, P.T @ (y + (field.cfg.k * sat)[:, None] * x), rtol=1e-12, atol=1e-12)


def test_rollout_sensitivity_gives_the_gradient_of_the_rollout_error(trained):
    """Σ Sᵀr, summed block by block on the worker thread, is half the gradient of Σ|x̂ − target|² along a random
    direction of W (central differences of the RK4 rollouts themselves), and Σ SᵀS is symmetric."""
    from concurrent.futures import ThreadPoolExecutor

    from learn.discrete import _BLOCK_STEPS, _masked_error, _rollout_sensitivity

    field, _, zs, ts = trained
    steps = 3 * _BLOCK_STEPS + 5                       # several blocks and a short last one
    idx = np.linspace(0, len(ts[0]) - 1, steps + 1).round().astype(int)
    starts = np.stack([z[0] for z in zs])
    h = np.stack([np.diff(t[idx]) for t in ts], axis=1)
    targets = np.stack([z[idx[1:]] for z in zs], axis=1)
    mask = np.ones(h.shape)
    mask[::3, 0] = 0.0                                 # masked samples leave both sums
    with ThreadPoolExecutor(1) as pool:
        err, H, g = _rollout_sensitivity(field, starts, h, targets, mask, pool)
    assert err == pytest.approx(_masked_error(field, starts, h, targets, mask), rel=1e-12)
    np.testing.assert_allclose(H, H.T, rtol=1e-12, atol=1e-9)
    dW = np.random.default_rng(0).normal(size=field.arrays["W"].shape)
    eps = 1e-4

    def error_at(W):
        return _masked_error(DiscreteField(field.cfg, {**field.arrays, "W": W}), starts, h, targets, mask)

    W = field.arrays["W"]
    slope = (error_at(W + eps * dW) - error_at(W - eps * dW)) / (2 * eps)
    assert 2 * g @ dW.reshape(-1) == pytest.approx(slope, rel=0.1)     # Euler-linearised S: 4 % off here


def test_the_offset_is_local_to_the_target_and_older_model_files_keep_it_everywhere():
    """f̃ = Wᵀ(φ − ψ φ(0)) − k S z: f̃(0) = 0 either way; far from the units and the target the proposal is the
    linear prior alone, unless the config predates the key (absent or None: ψ ≡ 1, the offset everywhere, as
    written). A width that is not > 0 is refused."""
    field = _random_field(2, 5)
    assert field.cfg.offset_width == 0.2
    far = np.array([[40.0, -30.0]])          # no unit within reach, ψ = exp(−2500 / 0.08) = 0
    sat = 1.0 / np.sqrt(1.0 + (far * far).sum() / field.cfg.R ** 2)
    np.testing.assert_allclose(field.proposal(far), -field.cfg.k * sat * far, rtol=1e-12)
    np.testing.assert_array_equal(field.proposal(np.zeros((1, 2))), np.zeros((1, 2)))
    for old in ({k: v for k, v in field.config.items() if k != "offset_width"}, {**field.config, "offset_width": None}):
        everywhere = DiscreteField.from_arrays(old, field.arrays)
        assert everywhere.cfg.offset_width == np.inf and everywhere.config["offset_width"] is None
        np.testing.assert_allclose(everywhere.proposal(far), -field.cfg.k * sat * far - field._phi0 @ field.arrays["W"],
                                   rtol=1e-12)
        np.testing.assert_allclose(everywhere.proposal(np.zeros((1, 2))), np.zeros((1, 2)), atol=1e-12)
        point = far[0].tolist()
        assert everywhere.velocity_point(point) == pytest.approx(everywhere.velocity_point_numpy(point))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="offset_width must be > 0"):
            DiscreteField.from_arrays({**field.config, "offset_width": bad}, field.arrays)


def test_a_config_written_with_one_margin_reads_as_that_candidate():
    """Model files written before the Lyapunov shape had margin candidates carry ``g_margin``; they load unchanged."""
    field = _random_field(2, 11)
    old = {k: v for k, v in field.config.items() if k != "g_margins"} | {"g_margin": 0.5}
    again = DiscreteField.from_arrays(old, field.arrays)
    assert again.cfg.g_margins == (0.5,)
    z = _points(2, 200, 12)
    np.testing.assert_array_equal(again.velocity(z), field.velocity(z))
