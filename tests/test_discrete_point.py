"""learn/discrete_point.c: the compiled one-point query is the numpy query, to round-off, on random and trained
weights, at the target, far away and on non-finite input; and the serving path in world coordinates (with and
without a task frame) is the batch ``velocity``. The extension must be built here: ``make test`` builds it."""

import pickle

import numpy as np
import pytest

from learn import discrete
from learn.discrete import DiscreteConfig, DiscreteField
from learn.motion import LearnedMotion, TaskFrame


def _field(dim: int, seed: int, units: int = 60, features: int = 16, offset_width: float = 0.3) -> DiscreteField:
    rng = np.random.default_rng(seed)
    cfg = DiscreteConfig(dim=dim, k=0.3, offset_width=offset_width)
    return DiscreteField(cfg, {"C": rng.normal(size=(units, dim)), "S": rng.uniform(0.05, 0.5, units),
                               "W": 10 * rng.normal(size=(units, dim)), "Om": 3 * rng.normal(size=(features, dim)),
                               "b": rng.uniform(0, 2 * np.pi, features), "a": 4 * rng.normal(size=features)})


def _points(dim: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 10 ** rng.uniform(-6, 3, size=(n, 1))


def test_the_compiled_query_is_built():
    assert discrete.COMPILED_QUERY, "learn._discrete_point is missing: reinstall with `pip install -e .` (needs gcc)"
    assert _field(3, 0).compiled


@pytest.mark.parametrize("dim,seed,offset_width", [(1, 0, 0.3), (2, 1, 0.3), (3, 2, 0.3), (7, 3, 0.3), (2, 4, np.inf)])
def test_compiled_and_numpy_queries_agree_to_round_off(dim, seed, offset_width):
    field = _field(dim, seed, offset_width=offset_width)
    z = _points(dim, 3000, seed)
    compiled = np.array([field.velocity_point(p.tolist()) for p in z])
    numpy = np.array([field.velocity_point_numpy(p.tolist()) for p in z])
    batch = field.velocity(z)
    # round-off of Wᵀ(φ − φ(0)): near the target it cancels, so the bound is on its terms (φ ≤ 1), not on ż
    tol = 1e-11 * np.abs(numpy).max(1, keepdims=True) + 1e-14 * np.abs(field.arrays["W"]).sum()
    assert np.all(np.abs(compiled - numpy) <= tol)
    assert np.all(np.abs(compiled - batch) <= tol)
    assert field.velocity_point([0.0] * dim) == (0.0,) * dim          # the target: exactly zero


def test_non_finite_points_give_non_finite_velocities_and_bad_points_an_error():
    field = _field(3, 4)
    for bad in ([np.nan, 0.0, 0.0], [np.inf, 1.0, 0.0], [0.0, -np.inf, np.nan]):
        assert not np.all(np.isfinite(field.velocity_point(bad)))
        with np.errstate(all="ignore"):
            assert not np.all(np.isfinite(field.velocity_point_numpy(bad)))
    with pytest.raises(ValueError, match="3 numbers"):
        field.velocity_point([0.1, 0.2])
    with pytest.raises(TypeError):
        field.velocity_point(["a", 0.1, 0.2])
    with pytest.raises(TypeError):
        field.velocity_point(0.3)


def test_a_query_copies_its_weights_and_survives_pickling():
    field = _field(2, 5)
    arrays = {k: v.copy() for k, v in field.arrays.items()}
    z = [0.3, -0.2]
    v = field.velocity_point(z)
    for a in field.arrays.values():          # the query holds its own copy: the model is immutable once made
        a[...] = 0.0
    assert field.velocity_point(z) == v
    again = pickle.loads(pickle.dumps(DiscreteField(field.cfg, arrays)))
    assert again.compiled and again.velocity_point(z) == pytest.approx(v, rel=1e-13)


def test_the_point_query_refuses_buffers_of_the_wrong_size():
    from learn._discrete_point import PointQuery

    good = dict(d=2, D=3, F=2, P=bytes(8 * 7 * 6), Wsum=bytes(8 * 3 * 3), Q=bytes(8 * 4 * 3), ft0=bytes(16),
                constants=(1.0,) * 10)
    PointQuery(**good)
    for key, bad in (("P", bytes(8)), ("Wsum", bytes(9)), ("ft0", bytes(8)), ("constants", (1.0,) * 9)):
        with pytest.raises(ValueError, match=key if key != "constants" else "constants"):
            PointQuery(**{**good, key: bad})
    with pytest.raises(ValueError, match="sizes"):
        PointQuery(**{**good, "d": 0})
    with pytest.raises(TypeError, match="initialised once"):
        PointQuery(**good).__init__(**good)


@pytest.mark.parametrize("framed", [False, True], ids=["world", "task-frame"])
def test_the_serving_path_in_world_coordinates_is_the_batch_velocity(framed):
    rng = np.random.default_rng(6)
    if framed:     # a 2-D motion on a tilted plane of the 3-D world
        axes, _ = np.linalg.qr(rng.normal(size=(3, 2)))
        motion = LearnedMotion("discrete", _field(2, 7), target_task=np.array([0.1, -0.2]), scale=0.3,
                               frame=TaskFrame(origin=np.array([0.5, 0.0, 0.3]), axes=axes, normal_gain=4.0))
    else:
        motion = LearnedMotion("discrete", _field(3, 8), target_task=np.array([0.5, 0.0, 0.3]), scale=0.3)
    x = motion.target + rng.normal(size=(500, 3)) * 0.2
    one = np.array([motion.velocity_point(tuple(p.tolist())) for p in x])
    np.testing.assert_allclose(one, motion.velocity(x), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        motion.velocity_point((0.1, 0.2))


@pytest.mark.parametrize("n", [3, 16, 300])
def test_batches_run_compiled_and_agree_with_numpy(n):
    field = _field(2, 9, units=200)
    z = _points(2, n, 10)
    tol = 1e-11 * np.abs(field._velocity(z)).max(1, keepdims=True) + 1e-14 * np.abs(field.arrays["W"]).sum()
    assert np.all(np.abs(field.velocity(z) - field._velocity(z)) <= tol)
    assert np.all(np.abs(field.velocity(z[::2]) - field._velocity(z[::2])) <= tol[::2])     # not contiguous
    out = np.empty_like(z)
    field._point.many(z, out)
    assert np.array_equal(out, field.velocity(z))
    with pytest.raises(ValueError, match="separate"):
        field._point.many(z, z)                                     # in place: refused
    with pytest.raises(ValueError, match="separate"):
        field._point.many(z, np.empty((len(z), 3)))
    with pytest.raises(TypeError, match="float64"):
        field._point.many(z.astype(np.float32), out)
    with pytest.raises(ValueError, match="contiguous"):
        field._point.many(z[::2], out[::2])                         # not contiguous
