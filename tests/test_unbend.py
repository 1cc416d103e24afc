"""Φ, the unbending diffeomorphism: exact closed forms, a diffeomorphism whatever its numbers, and the
construction that makes the non-star-shaped loops star-shaped."""

import math

import numpy as np
import pytest

from learn.cycles import BEYOND_UNBENDING, NOT_STAR_SHAPED, reference_cycle
from learn.unbend import STAR_GOOD, AngularMap, Unbending, best_star_centre, inside, unbend


def _random_map(rng: np.random.Generator, M: int = 6) -> AngularMap:
    """Any numbers at all: the stored P, shift and radii cannot make A fail to be a diffeomorphism."""
    r = np.sort(rng.uniform(0.05, 2.0, 4))
    return AngularMap(rng.normal(0, 0.5, 2), r + np.array([0.0, 0.01, 0.01, 0.02]), rng.normal(0, 1.5, 2 * M + 1),
                      float(rng.uniform(-3, 3)))


def _maps(seed: int, n: int = 3) -> Unbending:
    rng = np.random.default_rng(seed)
    return Unbending([_random_map(rng) for _ in range(n)])


@pytest.mark.parametrize("seed", range(4))
def test_random_maps_are_diffeomorphisms_with_exact_jacobians_and_inverses(seed):
    phi = _maps(seed)
    y = np.random.default_rng(100 + seed).uniform(-3, 3, (2000, 2))
    x, J = phi.apply(y)
    assert (np.linalg.det(J) > 0).all()                               # orientation kept everywhere
    eps = 1e-6
    Jn = np.stack([(phi.apply(y + eps * e, False)[0] - phi.apply(y - eps * e, False)[0]) / (2 * eps)
                   for e in np.eye(2)], 2)
    np.testing.assert_allclose(J, Jn, atol=2e-5 * (1 + np.abs(J).max()))
    np.testing.assert_allclose(phi.invert(x), y, atol=1e-9)            # Φ⁻¹ ∘ Φ = id
    one = np.array([phi.apply_one(*p) for p in y[:200]])
    np.testing.assert_allclose(one[:, :2], x[:200], atol=1e-12)
    np.testing.assert_allclose(one[:, 2:], J[:200].reshape(-1, 4), atol=1e-10)


def test_a_map_is_the_identity_near_its_centre_and_far_away():
    m = _random_map(np.random.default_rng(7))
    u = np.random.default_rng(8).normal(size=(100, 2))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for r in (0.5 * m.rho[0], 1.01 * m.rho[3], 10 * m.rho[3]):
        y = m.O + r * u
        x, J = m.apply(y)
        np.testing.assert_allclose(x, y, atol=1e-12)
        np.testing.assert_allclose(J, np.broadcast_to(np.eye(2), J.shape), atol=1e-9)


def test_map_arrays_round_trip_and_bad_numbers_are_refused():
    phi = _maps(3)
    again = Unbending.from_arrays(phi.arrays(), len(phi), 6, phi.maps[0].floor)
    y = np.random.default_rng(0).uniform(-2, 2, (50, 2))
    np.testing.assert_array_equal(again.apply(y)[0], phi.apply(y)[0])
    with pytest.raises(ValueError, match="radii"):
        AngularMap(np.zeros(2), np.array([1.0, 0.5, 2.0, 3.0]), np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        AngularMap(np.array([np.nan, 0.0]), np.array([0.1, 0.2, 1.0, 2.0]), np.zeros(5))
    with pytest.raises(ValueError, match="missing array"):
        Unbending.from_arrays({}, 1, 6, 0.05)


@pytest.mark.parametrize("name", NOT_STAR_SHAPED)
def test_the_non_star_shaped_loops_come_out_star_shaped(name):
    loop = reference_cycle(name, 400)
    loop = (loop - loop.mean(0)) / 0.1                                  # about the size of normalised data
    assert best_star_centre(loop)[0] < 0                               # no star centre to begin with
    phi, p, quality = unbend(loop)
    assert 1 <= len(phi) <= 4 and quality > 0.05
    image = phi.apply(loop, False)[0]
    assert inside(p[None], image)[0]
    ang = np.unwrap(np.arctan2(image[:, 1] - p[1], image[:, 0] - p[0]))
    steps = np.diff(np.r_[ang, ang[0] + 2 * math.pi])
    assert (steps > 0).all()                                           # every ray from p crosses it once


@pytest.mark.parametrize("name", ["ellipse", "bean", "square"])
def test_star_shaped_loops_are_left_alone(name):
    loop = reference_cycle(name, 400)
    phi, p, quality = unbend((loop - loop.mean(0)) / 0.1)
    assert len(phi) == 0 and quality >= STAR_GOOD


def test_an_s_shaped_loop_is_refused_by_the_fit_with_a_clear_error():
    from learn.cycles import make_cycle_demos
    from learn.demos import DemoError
    from learn.fitting import fit

    assert "s_band" in BEYOND_UNBENDING
    with pytest.raises(DemoError, match="could not be made star-shaped") as e:
        fit(make_cycle_demos("s_band", seed=0), kind="periodic", progress=False, evaluate=False)
    assert "\n" not in str(e.value) and "synthetic:s_band" in str(e.value)
    assert "two bays on one side" in str(e.value)        # what is beyond the fit, not only "crosses itself"
