"""The periodic DS: stability by construction (random fields, star-shaped and warped), closed forms
against finite differences, the serving path against the batch one, and fitted models whose cycle
matches the demos and attracts random starts."""

import json

import numpy as np
import pytest

from learn.cycles import cycle_size, make_cycle_demos, reference_cycle
from learn.demos import DemoError
from learn.periodic import CONTRACTION_FORMS, PeriodicConfig, PeriodicField, fit_periodic
from learn.rollout import rk4_final
from learn.train import preset
from learn.unbend import AngularMap, Unbending


def _random_field(dim: int, contraction: str = "off", seed: int = 0, direction: int = 1, maps: int = 0) -> PeriodicField:
    """Random numbers everywhere (a cycle that wobbles, a speed profile that varies, random maps):
    the guarantee must hold for any of them."""
    rng = np.random.default_rng(seed)
    K, S, D = 6, 8, 12
    phi = Unbending([AngularMap(rng.normal(0, 0.3, 2) + np.array([1.2, 0.0]), np.array([0.1, 0.4, 1.0, 3.0]),
                                rng.normal(0, 1.0, 9), float(rng.uniform(-1, 1))) for _ in range(maps)])
    cfg = PeriodicConfig(dim=dim, harmonics=K, speed_harmonics=S, units=D, star_centre=(0.1, -0.2),
                         direction=direction, contraction=contraction, varsigma=0.5, b=0.8, v_min=0.05,
                         maps=maps, map_harmonics=4)
    arrays = {"coef": np.r_[np.log(0.6), rng.normal(0.0, 0.06, 2 * K)], "speed": rng.normal(0.0, 1.0, 2 * S + 1),
              **phi.arrays()}
    if dim > 2:
        arrays.update(C=rng.uniform(-1, 1, (D, 2)), U=rng.normal(0, 0.3, (D, dim - 2)), c=rng.normal(0, 0.1, dim - 2))
    return PeriodicField(cfg, arrays)


def _tangent_speed(field: PeriodicField, pts: np.ndarray) -> np.ndarray:
    """σ-signed speed along the level set of g (positive = the configured direction of travel)."""
    q = field.g_grad(pts)
    t = q @ np.array([[0.0, 1.0], [-1.0, 0.0]]) / np.linalg.norm(q, axis=1, keepdims=True)   # J⊥ q / |q|
    return field.settings.direction * (field.velocity(pts)[:, :2] * t).sum(1)


CASES = [(dim, contraction, 0) for dim in (2, 3) for contraction in CONTRACTION_FORMS] + [(2, "off", 2), (3, "off", 1)]


@pytest.mark.parametrize("dim, contraction, maps", CASES)
@pytest.mark.parametrize("direction", [1, -1])
def test_random_fields_are_stable_and_circulate_on_the_cycle(dim, contraction, maps, direction):
    field = _random_field(dim, contraction, seed=2, direction=direction, maps=maps)
    z = np.random.default_rng(3).uniform(-3, 3, (20000, dim))
    vdot = (field.lyapunov_grad(z) * field.velocity(z)).sum(1)
    assert vdot.max() <= 1e-12
    cyc = field.cycle(500)
    assert cyc.shape == (500, dim)
    assert np.max(np.abs(field.lyapunov(cyc))) < 1e-6                  # the cycle is V = 0 (to the resampling)
    speed = _tangent_speed(field, cyc)
    v_min = field.settings.v_min * (1 - field.settings.xi if contraction != "off" else 1.0)
    assert speed.min() >= 0.98 * v_min > 0                           # never stops, keeps its direction
    step = np.roll(cyc, -1, 0) - cyc                                  # cycle() is ordered along the flow
    assert (np.sum(step * field.velocity(cyc), 1) > 0).all()
    assert field.period() > 0
    # ∇g vanishes only at the centre: no other equilibrium
    assert np.linalg.norm(field.g_grad(z), axis=1).min() > 0
    np.testing.assert_allclose(field.g_grad(np.r_[field.centre, np.zeros(dim - 2)][None])[0], 0.0, atol=1e-12)


@pytest.mark.parametrize("dim, maps", [(2, 0), (3, 0), (2, 2), (3, 1)])
def test_closed_forms_equal_finite_differences_and_the_serving_path_the_batch_one(dim, maps):
    field = _random_field(dim, seed=4, maps=maps)
    z = np.random.default_rng(5).uniform(-1.5, 1.5, (300, dim))
    eps = 1e-6
    num = np.stack([(field.lyapunov(z + eps * e) - field.lyapunov(z - eps * e)) / (2 * eps) for e in np.eye(dim)], 1)
    np.testing.assert_allclose(field.lyapunov_grad(z), num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    one = np.stack([field.velocity_one(p) for p in z])
    np.testing.assert_allclose(one, field.velocity(z), rtol=1e-10, atol=1e-12)


def test_the_contraction_jacobian_equals_finite_differences():
    field = _random_field(2, "smooth", seed=6)
    y = np.random.default_rng(7).uniform(-1, 1, (200, 2))
    f3, f4, g, q, lam = field._uncorrected(y, True)
    eps = 1e-6
    flow = lambda p: sum(field._uncorrected(p, False)[:2])  # noqa: E731
    J = np.stack([(flow(y + eps * e) - flow(y - eps * e)) / (2 * eps) for e in np.eye(2)], 2)
    S = J + J.transpose(0, 2, 1)
    lam_num = np.linalg.eigvalsh(S)[:, -1]
    np.testing.assert_allclose(lam, lam_num, rtol=1e-4, atol=1e-5)
    idx = field.contraction_index(y)                                  # the switch really depends on J
    assert (idx > 0.5).any() and (idx < 0.5).any()


@pytest.mark.parametrize("maps", [0, 2])
def test_speed_is_bounded_everywhere(maps):
    field = _random_field(2, seed=6, maps=maps)
    c, s = field.settings, field.arrays["speed"]
    bound = c.v_min + np.logaddexp(0, np.abs(s).sum()) + c.b                 # |f3| + |f4|
    u = np.random.default_rng(7).normal(size=(2000, 2))
    for radius in (0.1, 1.0, 10.0, 1e4):
        zz = radius * u / np.linalg.norm(u, axis=1, keepdims=True)
        speed = np.linalg.norm(field.velocity(zz), axis=1)
        assert np.isfinite(speed).all() and speed.max() <= bound
    assert np.isfinite(field.velocity(field.centre[None])).all()       # the centre itself: no NaN
    np.testing.assert_allclose(field.velocity(field.centre[None]), 0.0, atol=1e-9)    # ... an equilibrium


@pytest.mark.parametrize("maps", [0, 2])
def test_random_field_off_cycle_starts_reach_the_cycle(maps):
    field = _random_field(3, seed=4, maps=maps if maps == 0 else 1)
    x0 = np.random.default_rng(5).uniform(-2, 2, (40, 3))
    xf = rk4_final(field.velocity, x0, 0.01, int(12 * field.period() / 0.01))
    assert np.max(np.abs(field.lyapunov(xf))) < 1e-4


def test_field_round_trips_through_config_and_arrays():
    field = _random_field(3, "smooth")
    config = json.loads(json.dumps(field.config))
    again = PeriodicField.from_arrays(config, {k: v.copy() for k, v in field.arrays.items()})
    z = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    np.testing.assert_array_equal(again.velocity(z), field.velocity(z))
    with pytest.raises(ValueError, match="missing arrays"):
        PeriodicField.from_arrays(config, {k: v for k, v in field.arrays.items() if k != "speed"})
    with pytest.raises(ValueError, match="shape"):
        PeriodicField.from_arrays(config, {**field.arrays, "coef": np.zeros(3)})
    with pytest.raises(ValueError, match="NaN"):
        PeriodicField.from_arrays(config, {**field.arrays, "U": np.full_like(field.arrays["U"], np.nan)})
    with pytest.raises(ValueError, match="unknown config keys"):
        PeriodicField.from_arrays({**config, "colour": 1}, field.arrays)
    with pytest.raises(ValueError, match="contraction"):
        PeriodicField.from_arrays({**config, "contraction": "hard"}, field.arrays)
    with pytest.raises(ValueError, match="out of range"):
        PeriodicField.from_arrays({**config, "b": -1.0}, field.arrays)
    with pytest.raises(ValueError, match="expected positions"):
        field.velocity(np.zeros((4, 2)))
    warped = _random_field(2, maps=2)
    with pytest.raises(ValueError, match="missing array"):
        PeriodicField.from_arrays(warped.config, {k: v for k, v in warped.arrays.items() if k != "map_P"})


def test_contraction_needs_the_star_shaped_g():
    with pytest.raises(ValueError, match="maps"):
        PeriodicConfig(maps=2, contraction="smooth", varsigma=0.5)


# ------------------------------------------------------------------ fitted models
def _normalise(demos):
    X = np.concatenate(demos.x)
    centre = X.mean(0)
    scale = np.linalg.norm(X - centre, axis=1).max()
    return [(x - centre) / scale for x in demos.x], centre, scale


def _fitted(name: str, seed: int = 0, **kw):
    demos = make_cycle_demos(name, n_demos=3, seed=seed, **kw)
    z, centre, scale = _normalise(demos)
    field, info = fit_periodic(z, demos.t, preset("fast"), progress=False)
    return field, info, demos, centre, scale


@pytest.fixture(scope="module", params=["bean", "horseshoe"])
def trained(request):
    return request.param, *_fitted(request.param)


def test_fitted_cycle_matches_the_demonstrated_one(trained):
    name, field, info, demos, centre, scale = trained
    size = cycle_size(name)
    learned = centre + scale * field.cycle(600)
    ref = reference_cycle(name, 600)
    dist = np.linalg.norm(learned[:, None] - ref[None], axis=2)
    assert 0.5 * (dist.min(0).mean() + dist.min(1).mean()) < 0.01 * size
    assert max(dist.min(0).max(), dist.min(1).max()) < 0.03 * size
    assert abs(field.period() - demos.meta["period"]) < 0.02 * demos.meta["period"]
    assert field.settings.direction == 1                             # the demos go counter-clockwise
    assert (field.settings.maps > 0) == (name == "horseshoe")         # Φ only where the loop needs it


def test_fitted_model_is_stable_and_random_starts_reach_the_cycle(trained):
    name, field, _, demos, centre, scale = trained
    z = np.random.default_rng(0).uniform(-5, 5, (20000, 2))
    assert ((field.lyapunov_grad(z) * field.velocity(z)).sum(1)).max() <= 1e-12
    X = np.concatenate(demos.x)
    lo, hi = X.min(0), X.max(0)
    x0 = np.random.default_rng(1).uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (100, 2))
    dt = field.period() / 400
    xf = rk4_final(lambda x: scale * field.velocity((x - centre) / scale), x0, dt, int(10 * field.period() / dt))
    learned = centre + scale * field.cycle(2000)
    gap = np.linalg.norm(xf[:, None] - learned[None], axis=2).min(1)
    assert gap.max() < 0.01 * cycle_size(name)


def test_the_fit_is_deterministic():
    a, _, _, _, _ = _fitted("ellipse", seed=3)
    b, _, _, _, _ = _fitted("ellipse", seed=3)
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k])


def test_fit_with_contraction_calibrates_varsigma_off_the_data():
    demos = make_cycle_demos("ellipse", n_demos=2, seed=1)
    z, _, _ = _normalise(demos)
    field, info = fit_periodic(z, demos.t, preset("fast"), progress=False,
                               config=PeriodicConfig(contraction="smooth", harmonics=8))
    assert field.settings.contraction == "smooth" and info["varsigma"] == field.settings.varsigma
    assert (field.contraction_index(np.concatenate(z)) < field.settings.varsigma).all()
    z_all = np.random.default_rng(0).uniform(-3, 3, (5000, 2))
    assert ((field.lyapunov_grad(z_all) * field.velocity(z_all)).sum(1)).max() <= 1e-12


def test_fit_lifted_demos_learns_the_surface():
    field, _, demos, centre, scale = _fitted("ellipse", seed=2, lifted=True)
    learned = centre + scale * field.cycle(300)
    ref = reference_cycle("ellipse", 300, lifted=True)
    dist = np.linalg.norm(learned[:, None] - ref[None], axis=2)
    assert dist.min(1).mean() < 0.01 * cycle_size("ellipse")
    z = [(x - centre) / scale for x in demos.x]
    off = np.concatenate([z[0][:5, :2], z[0][:5, 2:] + 0.3], 1)      # above the surface → pulled back
    assert (field.velocity(off)[:, 2] < 0).all()


def test_fit_rejects_bad_demos():
    demos = make_cycle_demos("ellipse", n_demos=2, seed=0)
    z, _, _ = _normalise(demos)
    s = preset("fast")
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
