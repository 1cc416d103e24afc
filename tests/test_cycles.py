"""Synthetic periodic data: exact closed shapes and demos that start off the cycle and loop 2-3 times."""

import numpy as np
import pytest
from matplotlib.path import Path

from learn.cycles import BEYOND_UNBENDING, CYCLES, NOT_STAR_SHAPED, cycle_size, dome_height, make_cycle_demos, reference_cycle
from learn.demos import Demos
from learn.metrics import interior_point


def _signed_curvature(p: np.ndarray) -> np.ndarray:
    d = (np.roll(p, -1, 0) - np.roll(p, 1, 0)) / 2
    dd = np.roll(p, -1, 0) - 2 * p + np.roll(p, 1, 0)
    return (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.linalg.norm(d, axis=1) ** 3


def _distance_to(curve: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pts[:, None, :] - curve[None], axis=2).min(1)


@pytest.mark.parametrize("name", CYCLES)
def test_reference_cycle_is_closed_arclength_sampled_counter_clockwise(name):
    p = reference_cycle(name, 500)
    assert p.shape == (500, 2)
    steps = np.linalg.norm(np.roll(p, -1, 0) - p, axis=1)       # includes the closing step last → first
    assert steps.max() / steps.min() < 1.05
    x, y = p[:, 0], p[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area > 0
    assert 0.1 < cycle_size(name) < 0.3


def test_convexity_as_claimed():
    curv = {n: _signed_curvature(reference_cycle(n, 2000)) for n in CYCLES}
    assert curv["ellipse"].min() > 0                              # convex
    assert curv["bean"].min() < 0 < curv["bean"].max()            # non-convex: the dent turns the other way
    size = cycle_size("square")
    assert curv["square"].max() * size > 10                       # near-sharp corners (radius 8 % of the side)
    assert np.median(np.abs(curv["square"])) * size < 1e-6        # and straight sides between them


@pytest.mark.parametrize("name", CYCLES)
def test_demos_start_off_cycle_converge_and_loop_two_to_three_times(name):
    demos = make_cycle_demos(name, n_demos=4, seed=3)
    assert isinstance(demos, Demos) and demos.kind == "periodic" and len(demos) == 4 and demos.dim == 2
    ref = reference_cycle(name, 1500)
    size = cycle_size(name)
    inside = Path(ref).contains_points(np.array([x[0] for x in demos.x]))
    star = name not in NOT_STAR_SHAPED + BEYOND_UNBENDING
    if star:                         # radial start offsets about the shape's centre (a C's band is narrow)
        assert list(inside) == [True, False, True, False]
    centre = interior_point(ref)     # inside the loop, whatever its shape
    for x, t in zip(demos.x, demos.t):
        # starts off the cycle (a non-star loop's starts are ≥ 7 % of its size off it, less the wander)
        assert _distance_to(ref, x[:1])[0] > (0.1 if star else 0.05) * size
        dt = np.diff(t)
        assert (dt > 0).all() and abs(np.median(dt) - 0.01) < 1e-3    # 100 Hz, jittered
        assert dt.std() > 0
        ang = np.unwrap(np.arctan2(*(x - centre)[:, ::-1].T))
        revs = (ang[-1] - ang[0]) / (2 * np.pi)
        # counter-clockwise, 2-3 loops (the angle about a point inside a non-star loop is not its phase:
        # near a start off the normal it lags by up to a tenth of a turn)
        assert (1.9 if star else 1.75) < revs < 3.1
        late = x[np.abs(ang - ang[0]) > 2 * np.pi]                    # after the first revolution
        assert np.mean(_distance_to(ref, late)) < 0.02 * size        # on the cycle, up to noise
        assert np.std(np.diff(x, axis=0)[1:] - np.diff(x, axis=0)[:-1]) > 0   # not noise free


def test_demos_are_reproducible_by_seed():
    a, b, c = (make_cycle_demos("bean", seed=s) for s in (5, 5, 6))
    assert all(np.array_equal(x, y) for x, y in zip(a.x, b.x))
    assert all(np.array_equal(x, y) for x, y in zip(a.t, b.t))
    assert not np.allclose(a.x[0][:50], c.x[0][:50])


def test_lifted_variant_lies_on_the_dome():
    ref = reference_cycle("ellipse", 300, lifted=True)
    assert ref.shape == (300, 3)
    np.testing.assert_allclose(ref[:, 2], dome_height(ref[:, :2]))
    demos = make_cycle_demos("ellipse", n_demos=2, seed=1, lifted=True, noise=0.0)
    assert demos.dim == 3 and demos.meta["lifted"] is True
    np.testing.assert_allclose(demos.x[0][:, 2], dome_height(demos.x[0][:, :2]))
    assert np.ptp(ref[:, 2]) > 0.01                                  # genuinely curved


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown cycle"):
        make_cycle_demos("circle")
    with pytest.raises(ValueError, match="unknown cycle"):
        reference_cycle("triangle")
    with pytest.raises(ValueError, match="n_demos"):
        make_cycle_demos("bean", n_demos=0)
    with pytest.raises(ValueError, match="loops"):
        make_cycle_demos("bean", loops=(3.0, 2.0))
