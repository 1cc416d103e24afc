"""The periodic DS: stability by construction (random and trained networks), the numpy twin equals the
torch model, the learned cycle matches the demos and attracts random starts."""

import json

import numpy as np
import pytest
import torch

from learn.cycles import cycle_size, make_cycle_demos, reference_cycle
from learn.demos import DemoError
from learn.periodic import CONTRACTION_FORMS, PeriodicConfig, PeriodicDS, PeriodicField, fit_periodic
from learn.rollout import rk4_final
from learn.train import preset


def _random_model(dim: int, contraction: str, seed: int = 0, direction: int = 1) -> PeriodicDS:
    rng = np.random.default_rng(seed)
    cfg = PeriodicConfig(dim=dim, harmonics=6, hidden=16, surface_hidden=8, centre=(0.1, -0.2),
                         direction=direction, contraction=contraction, varsigma=0.5)
    torch.manual_seed(seed)
    model = PeriodicDS(cfg, coef=np.r_[np.log(0.6), rng.normal(0.0, 0.06, 12)]).double()
    with torch.no_grad():
        model.raw_b.fill_(0.2)
        for p in (model.W1, model.W2, model.W3):
            p.mul_(2.0)                                              # a field that turns and varies strongly
    return model


def _tangent_speed(field: PeriodicField, pts: np.ndarray) -> np.ndarray:
    """σ-signed speed around the centre (positive = the configured direction of travel)."""
    y = pts[:, :2] - np.array(field.settings.centre)
    v = field.velocity(pts)[:, :2]
    return field.settings.direction * (y[:, 0] * v[:, 1] - y[:, 1] * v[:, 0]) / np.linalg.norm(y, axis=1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("contraction", CONTRACTION_FORMS)
def test_numpy_twin_equals_torch(dim, contraction):
    model = _random_model(dim, contraction)
    field = model.to_field()
    z = np.random.default_rng(1).uniform(-1.5, 1.5, (400, dim))
    zt = torch.tensor(z, requires_grad=True)
    v_torch = model(zt).detach().numpy()
    V_torch = model.lyapunov(zt)
    grad_torch = torch.autograd.grad(V_torch.sum(), zt)[0].numpy()
    for ours, ref in ((field.velocity(z), v_torch), (field.lyapunov(z), V_torch.detach().numpy()),
                      (field.lyapunov_grad(z), grad_torch)):
        assert np.max(np.abs(ours - ref)) <= 1e-6 * np.max(np.abs(ref))
    if contraction == "smooth":                                       # the switch really depends on J
        idx = field.contraction_index(z)
        assert (idx > 0.5).any() and (idx < 0.5).any()


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("contraction", CONTRACTION_FORMS)
@pytest.mark.parametrize("direction", [1, -1])
def test_random_networks_are_stable_and_circulate_on_the_cycle(dim, contraction, direction):
    field = _random_model(dim, contraction, seed=2, direction=direction).to_field()
    z = np.random.default_rng(3).uniform(-3, 3, (20000, dim))
    vdot = (field.lyapunov_grad(z) * field.velocity(z)).sum(1)
    assert vdot.max() <= 1e-12
    cyc = field.cycle(500)
    assert cyc.shape == (500, dim)
    assert np.max(np.abs(field.lyapunov(cyc))) < 1e-8                  # the cycle is V = 0
    speed = _tangent_speed(field, cyc)
    v_min = field.settings.v_min * (1 - field.settings.xi if contraction != "off" else 1.0)
    assert speed.min() >= 0.99 * v_min > 0                           # never stops, keeps its direction
    # cycle() is ordered along the flow
    step = np.roll(cyc, -1, 0) - cyc
    assert (np.sum(step * field.velocity(cyc), 1) > 0).all()
    assert field.period() > 0


def test_speed_is_bounded_far_from_the_cycle():
    model = _random_model(2, "off", seed=6)
    field = model.to_field()
    a, c = field.arrays, field.settings
    f_max = np.abs(a["W3"]).sum(1).max() * np.sqrt(2) + np.abs(a["b3"]).max() * np.sqrt(2)   # |f| bound (tanh ≤ 1)
    bound = (c.v_min + np.logaddexp(0, f_max)) + (c.alpha * f_max ** 2 + np.logaddexp(0, float(a["raw_b"])))
    rng = np.random.default_rng(7)
    u = rng.normal(size=(2000, 2))
    for radius in (0.1, 1.0, 10.0, 1e4):
        z = radius * u / np.linalg.norm(u, axis=1, keepdims=True)
        speed = np.linalg.norm(field.velocity(z), axis=1)
        assert np.isfinite(speed).all() and speed.max() <= bound
    assert np.isfinite(field.velocity(np.array([c.centre]))).all()     # the centre itself: no NaN


def test_random_network_off_cycle_starts_reach_the_cycle():
    field = _random_model(3, "off", seed=4).to_field()
    x0 = np.random.default_rng(5).uniform(-2, 2, (40, 3))
    xf = rk4_final(field.velocity, x0, 0.02, int(8 * field.period() / 0.02))
    assert np.max(np.abs(field.lyapunov(xf))) < 1e-4


def test_field_round_trips_through_config_and_arrays():
    field = _random_model(3, "smooth").to_field()
    config = json.loads(json.dumps(field.config))
    again = PeriodicField.from_arrays(config, {k: v.copy() for k, v in field.arrays.items()})
    z = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    np.testing.assert_array_equal(again.velocity(z), field.velocity(z))
    with pytest.raises(ValueError, match="missing arrays"):
        PeriodicField.from_arrays(config, {k: v for k, v in field.arrays.items() if k != "W2"})
    with pytest.raises(ValueError, match="shape"):
        PeriodicField.from_arrays(config, {**field.arrays, "coef": np.zeros(3)})
    with pytest.raises(ValueError, match="NaN"):
        PeriodicField.from_arrays(config, {**field.arrays, "b1": np.full(8 * 2, np.nan)})
    with pytest.raises(ValueError, match="unknown config keys"):
        PeriodicField.from_arrays({**config, "colour": 1}, field.arrays)
    with pytest.raises(ValueError, match="contraction"):
        PeriodicField.from_arrays({**config, "contraction": "hard"}, field.arrays)
    with pytest.raises(ValueError, match="expected positions"):
        field.velocity(np.zeros((4, 2)))


# ------------------------------------------------------------------ a trained model
def _normalise(demos):
    X = np.concatenate(demos.x)
    centre = X.mean(0)
    scale = np.abs(X - centre).max()
    return [(x - centre) / scale for x in demos.x], centre, scale


@pytest.fixture(scope="module")
def trained():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        demos = make_cycle_demos("bean", n_demos=3, seed=0)
        z, centre, scale = _normalise(demos)
        field, info = fit_periodic(z, demos.t, preset("fast", iterations=100), progress=False)
    finally:
        torch.set_default_dtype(previous)      # process-wide state: never leak it into other tests
    return field, info, demos, centre, scale


def test_trained_cycle_matches_the_demonstrated_one(trained):
    field, info, demos, centre, scale = trained
    size = cycle_size("bean")
    learned = centre + scale * field.cycle(600)
    ref = reference_cycle("bean", 600)
    dist = np.linalg.norm(learned[:, None] - ref[None], axis=2)
    mean_distance = 0.5 * (dist.min(0).mean() + dist.min(1).mean())
    assert mean_distance < 0.02 * size
    assert abs(field.period() - info["demo_period"]) < 0.05 * info["demo_period"]
    assert field.settings.direction == 1                             # the demos go counter-clockwise
    assert _tangent_speed(field, field.cycle(400)).min() > 0


def test_trained_model_is_stable_and_random_starts_reach_the_cycle(trained):
    field, _, demos, centre, scale = trained
    z = np.random.default_rng(0).uniform(-5, 5, (20000, 2))
    assert ((field.lyapunov_grad(z) * field.velocity(z)).sum(1)).max() <= 1e-12
    X = np.concatenate(demos.x)
    lo, hi = X.min(0), X.max(0)
    x0 = np.random.default_rng(1).uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (100, 2))
    xf = rk4_final(lambda x: scale * field.velocity((x - centre) / scale), x0, 0.02, int(6 * field.period() / 0.02))
    learned = centre + scale * field.cycle(2000)
    gap = np.linalg.norm(xf[:, None] - learned[None], axis=2).min(1)
    assert gap.max() < 0.01 * cycle_size("bean")


def test_fit_with_contraction_calibrates_varsigma_off_the_data():
    demos = make_cycle_demos("ellipse", n_demos=2, seed=1)
    z, _, _ = _normalise(demos)
    field, info = fit_periodic(z, demos.t, preset("fast", iterations=40), progress=False,
                               config=PeriodicConfig(contraction="smooth", harmonics=8))
    assert field.settings.contraction == "smooth" and info["varsigma"] == field.settings.varsigma
    assert (field.contraction_index(np.concatenate(z)) < field.settings.varsigma).all()
    z_all = np.random.default_rng(0).uniform(-3, 3, (5000, 2))
    assert ((field.lyapunov_grad(z_all) * field.velocity(z_all)).sum(1)).max() <= 1e-12


def test_fit_lifted_demos_learns_the_surface():
    demos = make_cycle_demos("ellipse", n_demos=2, seed=2, lifted=True)
    z, centre, scale = _normalise(demos)
    field, _ = fit_periodic(z, demos.t, preset("fast", iterations=80), progress=False,
                            config=PeriodicConfig(harmonics=8))
    learned = centre + scale * field.cycle(300)
    ref = reference_cycle("ellipse", 300, lifted=True)
    dist = np.linalg.norm(learned[:, None] - ref[None], axis=2)
    assert dist.min(1).mean() < 0.02 * cycle_size("ellipse")
    off = np.concatenate([z[0][:5, :2], z[0][:5, 2:] + 0.3], 1)      # above the surface → pulled back
    assert (field.velocity(off)[:, 2] < 0).all()


def test_fit_rejects_bad_demos():
    demos = make_cycle_demos("ellipse", n_demos=2, seed=0)
    z, _, _ = _normalise(demos)
    s = preset("fast", iterations=5)
    bad = [z[0].copy(), z[1]]
    bad[0][7, 1] = np.nan
    with pytest.raises(DemoError, match="demo 0 holds NaN"):
        fit_periodic(bad, demos.t, s, progress=False)
    with pytest.raises(DemoError, match="demo 1 has shape"):
        fit_periodic([z[0], z[1][:, :1]], demos.t, s, progress=False)
    with pytest.raises(DemoError, match="no demonstrations"):
        fit_periodic([], [], s, progress=False)
    with pytest.raises(DemoError, match="go round"):                 # a straight line is not periodic
        line = np.linspace(-1, 1, 200)[:, None] * np.array([[1.0, 0.5]])
        fit_periodic([line], [np.linspace(0, 2, 200)], s, progress=False)
    with pytest.raises(DemoError, match="time not strictly increasing"):
        fit_periodic([z[0]], [demos.t[0][::-1]], s, progress=False)


def _warped_model(dim: int, seed: int = 0) -> PeriodicDS:
    """A random diffeomorphism Φ under a star-shaped g★: a non-star-shaped g = g★∘Φ."""
    rng = np.random.default_rng(seed)
    cfg = PeriodicConfig(dim=dim, harmonics=4, hidden=16, surface_hidden=8, centre=(0.1, -0.2), warp_layers=4,
                         warp_hidden=8)
    torch.manual_seed(seed)
    model = PeriodicDS(cfg, coef=np.r_[np.log(0.6), rng.normal(0.0, 0.05, 8)]).double()
    with torch.no_grad():
        model.vW2.copy_(torch.randn_like(model.vW2) * 0.3)
        model.vb2.copy_(torch.randn_like(model.vb2) * 0.3)
    return model


@pytest.mark.parametrize("dim", [2, 3])
def test_warped_g_numpy_twin_equals_torch_and_autograd(dim):
    model = _warped_model(dim)
    field = model.to_field()
    z = np.random.default_rng(1).uniform(-1.5, 1.5, (400, dim))
    zt = torch.tensor(z, requires_grad=True)
    V = model.lyapunov(zt)
    grad = torch.autograd.grad(V.sum(), zt)[0].numpy()
    for ours, ref in ((field.velocity(z), model(zt).detach().numpy()), (field.lyapunov(z), V.detach().numpy()),
                      (field.lyapunov_grad(z), grad)):
        assert np.max(np.abs(ours - ref)) <= 1e-6 * np.max(np.abs(ref))
    x, J = field.warp(z[:, :2] - field.settings.centre)
    np.testing.assert_allclose(field.unwarp(x), z[:, :2] - field.settings.centre, atol=1e-9)   # Φ⁻¹ ∘ Φ = id
    assert (np.linalg.det(J) > 0).all()                     # a diffeomorphism keeping orientation
    np.testing.assert_allclose(field.warp(np.zeros((1, 2)))[0], 0.0, atol=1e-15)   # Φ(c0) = 0


def test_warped_field_is_stable_with_one_cycle_and_the_centre_the_only_critical_point():
    field = _warped_model(2, seed=3).to_field()
    z = np.random.default_rng(4).uniform(-3, 3, (20000, 2))
    assert (field.lyapunov_grad(z) * field.velocity(z)).sum(1).max() <= 1e-12
    # ∇g = Jᵀ∇g★(Φ): nonzero wherever Φ(y) ≠ 0 — only the centre is an equilibrium off the cycle
    _, q, _ = field._g(z - field.settings.centre, False)
    assert np.linalg.norm(q, axis=1).min() > 0
    cyc = field.cycle(3000)
    assert np.max(np.abs(field.lyapunov(cyc))) < 1e-8
    step = np.roll(cyc, -1, 0) - cyc
    assert (np.sum(step * field.velocity(cyc), 1) > 0).all()       # circulates along the cycle
    xf = rk4_final(field.velocity, z[:40], 0.02, int(8 * field.period() / 0.02))
    assert np.max(np.abs(field.lyapunov(xf))) < 1e-4


def test_contraction_needs_the_star_shaped_g():
    with pytest.raises(ValueError, match="warp_layers"):
        PeriodicConfig(warp_layers=2, contraction="smooth", varsigma=0.5)


def test_warp_distortion_is_zero_for_the_identity_and_the_condition_number_otherwise():
    model = _warped_model(2, seed=5)
    y = torch.tensor(np.random.default_rng(6).uniform(-1.5, 1.5, (300, 2)))
    sv = np.linalg.svd(model.to_field().warp(y.numpy())[1], compute_uv=False)
    kappa = sv[:, 0] / sv[:, 1]
    with torch.no_grad():
        assert float(model.warp_distortion(y)) == pytest.approx(np.mean((kappa + 1 / kappa) / 2 - 1), rel=1e-9)
        assert kappa.max() > 1.1                                 # the random Φ is not conformal
        model.vW2.zero_()
        model.vb2.zero_()
        assert float(model.warp_distortion(y)) == pytest.approx(0.0, abs=1e-12)
