"""learn/twist.py and the twisted discrete field: Φ is a diffeomorphism with the Jacobian the module states, a
twisted field keeps V̇ < 0 and its one-point path, its model file round-trips and a tampered twist is refused, and
a real fit twists the demos that come round to the target from behind (and no others)."""

from dataclasses import replace

import numpy as np
import pytest

from learn.check import check
from learn.discrete import DiscreteConfig, DiscreteField, fit_discrete
from learn.modelfile import ModelFileError
from learn.motion import LearnedMotion
from learn.store import load_model, save_model
from learn.train import TrainSettings
from learn.twist import REVISIT_RATIO, Twist, candidate_twists, generator, plane_normal, ray_revisits
from test_discrete import _random_field

AXIS = tuple(np.array([1.0, 2.0, 2.0]) / 3.0)


def _points(dim: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 10 ** rng.uniform(-4, 1, size=(n, 1))


def _jacobian(tw: Twist, z: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(N, d, d) by central differences."""
    cols = [(tw.forward(z + h * e) - tw.forward(z - h * e)) / (2 * h) for e in np.eye(z.shape[1])]
    return np.stack(cols, axis=2)


@pytest.mark.parametrize("dim,axis", [(2, ()), (3, AXIS)])
def test_the_twist_is_a_diffeomorphism_with_the_stated_jacobian(dim, axis):
    tw, back = Twist(0.7, dim, axis), Twist(-0.7, dim, axis)
    z = _points(dim, 500, 1)
    w = tw.forward(z)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), np.linalg.norm(z, axis=1), rtol=1e-12)   # spheres kept
    np.testing.assert_allclose(back.forward(w), z, rtol=1e-10, atol=1e-12)                        # Φ⁻¹ = Q(−c r)
    np.testing.assert_array_equal(tw.forward(np.zeros((1, dim))), np.zeros((1, dim)))
    J = _jacobian(tw, z)
    np.testing.assert_allclose(np.linalg.det(J), 1.0, rtol=1e-6)
    v = np.random.default_rng(2).normal(size=z.shape)
    Jv = np.einsum("nij,nj->ni", J, v)
    np.testing.assert_allclose(tw.pull_velocity(z, Jv), v, rtol=1e-5, atol=1e-6)                 # J⁻¹ (J v) = v
    np.testing.assert_allclose(tw.pull_gradient(z, v), np.einsum("nji,nj->ni", J, v), rtol=1e-5, atol=1e-6)  # Jᵀ g
    for p, q in zip(z[:50], Jv[:50]):                                                          # the serving path
        zt, at = tw.point(p.tolist())
        np.testing.assert_allclose(zt, tw.forward(p[None])[0], rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(tw.pull_velocity_point(at, q.tolist()), tw.pull_velocity(p[None], q[None])[0],
                                   rtol=1e-12, atol=1e-14)


def test_a_twist_exists_in_2d_and_3d_only_and_wants_a_unit_axis_and_a_bounded_rate():
    with pytest.raises(ValueError, match="2-D and 3-D"):
        generator(4)
    for axis in ((1.0, 0.0), (1.0, 1.0, 0.0), (float("nan"), 0.0, 1.0)):
        with pytest.raises(ValueError, match="unit axis"):
            Twist(0.5, 3, axis)
    for c in (float("nan"), float("inf"), 1e6):
        with pytest.raises(ValueError, match="twist rate"):
            Twist(c, 2)


def _random_twisted(dim: int, seed: int, c: float) -> DiscreteField:
    """test_discrete's deliberately wild random field, written in twisted coordinates."""
    base = _random_field(dim, seed, scale=2.0)
    return DiscreteField(replace(base.cfg, twist=c, twist_axis=AXIS if dim == 3 else ()), base.arrays)


@pytest.mark.parametrize("dim,seed", [(2, 3), (3, 4)])
def test_a_twisted_field_descends_its_lyapunov_function_everywhere(dim, seed):
    field = _random_twisted(dim, seed, c=-1.5)
    z = _points(dim, 20000, seed)
    v, gV, V = field.velocity(z), field.lyapunov_grad(z), field.lyapunov(z)
    assert np.all(np.isfinite(v)) and np.all(V > 0)
    assert np.all(np.einsum("ij,ij->i", gV, v) < 0), "V-dot must be negative off the target"
    assert np.all(np.linalg.norm(gV, axis=1) > 0), "no critical point of V but the target"
    near = z[np.linalg.norm(z, axis=1) < 2][:300]
    h = 1e-6
    num = np.stack([(field.lyapunov(near + h * e) - field.lyapunov(near - h * e)) / (2 * h) for e in np.eye(dim)], 1)
    np.testing.assert_allclose(field.lyapunov_grad(near), num, rtol=1e-4, atol=1e-6 * np.abs(num).max())
    one = np.array([field.velocity_point(p) for p in near.tolist()])
    np.testing.assert_allclose(one, field.velocity(near), rtol=1e-10, atol=1e-12 * np.abs(one).max())
    np.testing.assert_array_equal(field.velocity(np.zeros((2, dim))), np.zeros((2, dim)))


def test_a_twisted_model_file_round_trips_and_a_tampered_twist_is_one_line(tmp_path):
    field = _random_twisted(3, 5, c=0.5)
    motion = LearnedMotion(kind="discrete", field=field, target_task=np.array([0.4, 0.0, 0.3]), scale=0.2,
                           frame=None, metadata={})
    path = tmp_path / "twisted.lfdmodel"
    save_model(path, motion)
    again = load_model(path)
    assert again.field.cfg.twist == 0.5 and again.field.cfg.twist_axis == pytest.approx(AXIS)
    x = np.array([[0.5, 0.1, 0.2], [0.3, -0.1, 0.4]])
    np.testing.assert_array_equal(again.velocity(x), motion.velocity(x))
    untwisted = DiscreteField(DiscreteConfig(dim=3, k=0.3), field.arrays)
    assert "twist" not in untwisted.config           # older readers see the keys they know
    for bad, why in (({"twist": float("nan")}, "twist rate"), ({"twist": 1e9}, "twist rate"),
                     ({"twist_axis": [1.0, 1.0, 1.0]}, "unit axis")):
        with pytest.raises(ValueError, match=why):
            DiscreteField.from_arrays({**field.config, **bad}, field.arrays)
    # the same through a file: one ModelFileError naming it (the digest covers the arrays, not the header's config)
    raw = path.read_bytes().replace(b'"twist": 0.5', b'"twist": 1e9')
    assert raw != path.read_bytes()
    bad_file = tmp_path / "tampered.lfdmodel"
    bad_file.write_bytes(raw)
    with pytest.raises(ModelFileError, match="tampered.lfdmodel"):
        load_model(bad_file)


def _hook(n: int = 300, turn: float = 0.0, size: float = 1.0) -> np.ndarray:
    """A demo shaped like LASA's BendedLine: it starts near the target, moves away along nearly the same ray, and comes
    back in along a turned one. On the way out it meets its own rays further out each time."""
    s = np.linspace(0.0, 1.0, n)
    out = s < 0.5
    r = np.where(out, 0.3 + 1.4 * s, 2.0 * (1.0 - s))
    ang = turn + np.where(out, 0.3 * s, 0.15 + 1.2 * (s - 0.5))
    return size * np.stack([r * np.cos(ang), r * np.sin(ang)], 1)


def test_ray_revisits_tell_a_hook_from_a_reach():
    reach = np.linspace([0.9, 0.2], [0.0, 0.0], 200)
    assert ray_revisits([reach]) == pytest.approx(1.0)
    assert candidate_twists([reach]) == []
    hook = _hook()
    assert ray_revisits([hook]) > REVISIT_RATIO
    (tw,) = candidate_twists([hook])
    assert ray_revisits([tw.forward(hook)]) < ray_revisits([hook])
    flat = np.c_[hook, np.zeros(len(hook))] @ np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    normal = plane_normal([flat])
    assert abs(normal @ flat.T).max() < 1e-9              # the 3-D axis: the normal of the demos' plane
    (tw3,) = candidate_twists([flat])
    assert ray_revisits([tw3.forward(flat)]) < ray_revisits([flat])


@pytest.mark.parametrize("dim", [2, 3])
def test_a_fit_twists_a_hook_and_follows_it_better_than_the_star_field(dim):
    zs = [_hook(turn=a) * s for a, s in ((0.0, 1.0), (0.05, 0.95), (-0.05, 1.02))]
    if dim == 3:      # the hook turned into a plane of 3-D space, slightly off it (an arm's reach is never flat)
        R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
        zs = [np.c_[z, 0.01 * np.sin(np.linspace(0.0, 3.0, len(z)))] @ R for z in zs]
    ts = [np.linspace(0.0, 3.0, len(z)) for z in zs]
    field, info = fit_discrete(zs, ts, TrainSettings(seed=0), progress=False)
    tried = info["twist"]
    assert tried["tried"][0] == 0.0 and len(tried["tried"]) == 2
    assert field.cfg.twist == tried["kept"] != 0.0
    assert tried["reproduction_rms"][1] < tried["reproduction_rms"][0]
    z = _points(dim, 5000, 6)
    assert np.all(np.einsum("ij,ij->i", field.lyapunov_grad(z), field.velocity(z)) < 0)
    # learn check (full and fast) passes it, asking ∇V′·z′ > 0 of the twisted coordinates: z's own rays would fail
    speed = max(float(np.linalg.norm(np.gradient(z, t, axis=0), axis=1).max()) for z, t in zip(zs, ts))
    motion = LearnedMotion(kind="discrete", field=field, target_task=np.zeros(dim), scale=1.0, frame=None,
                           metadata={"data": {"speed_max": speed}})
    for fast in (False, True):
        report = check(motion, fast=fast)
        assert report.ok, report.table()
        assert "gradV . x' (twisted) > 0" in report.table()
    box = _points(dim, 20000, 7)
    assert np.any(np.einsum("ij,ij->i", field.lyapunov_grad(box), box) <= 0)
