"""learn check: passes real trained models, and fails fields that violate the conditions."""

import numpy as np

from learn.check import check
from learn.cycles import make_cycle_demos
from learn.data import load_lasa
from learn.demos import Demos
from learn.fit import fit
from learn.motion import LearnedMotion
from learn.train import preset


class LinearField:
    """ż = A z with V = |z|²: stable for A = −I, unstable (V̇ > 0) for A = +I."""

    def __init__(self, A: np.ndarray):
        self.A, self.dim = np.asarray(A, float), len(A)
        self.config, self.arrays = {}, {}

    def velocity(self, z):
        return z @ self.A.T

    def lyapunov(self, z):
        return (z * z).sum(1)

    def lyapunov_grad(self, z):
        return 2 * z


def _motion(A, kind="discrete") -> LearnedMotion:
    md = {"units": "mm", "data": {"bbox_lo": [-10, -10], "bbox_hi": [10, 10], "duration_mean": 3.0,
                                  "dt_mean": 0.01, "speed_max": 10.0}}
    return LearnedMotion(kind=kind, field=LinearField(A), target_task=np.zeros(2), scale=10.0, metadata=md)


def test_linear_stable_field_passes():
    r = check(_motion(-np.eye(2)), samples=5000)
    assert r.ok, r.table()
    assert "PASS" in r.table()


def test_unstable_field_fails_the_lyapunov_rows():
    r = check(_motion(np.eye(2)), samples=5000)
    assert not r.ok
    failed = {row.name for row in r.rows if not row.ok}
    assert "dV/dt < 0" in failed and "grid convergence" in failed
    assert "FAIL" in r.table()


def test_the_fast_check_refuses_at_the_first_failing_batch_and_passes_whole_on_a_good_field():
    bad = check(_motion(np.eye(2)), fast=True)
    assert not bad.ok and bad.samples == 2000                  # one batch, no rollouts
    assert not any(row.name == "grid convergence" for row in bad.rows)
    good = check(_motion(-np.eye(2)), fast=True)
    assert good.ok and good.samples == 12_000, good.table()   # every sample and the grid


def test_rotation_without_decay_is_not_asymptotically_stable():
    r = check(_motion(np.array([[0.0, -1.0], [1.0, 0.0]])), samples=5000)   # V̇ = 0: not < 0
    assert not r.ok and any(row.name == "dV/dt < 0" and not row.ok for row in r.rows)


def test_trained_discrete_model_passes():
    d = load_lasa("Sine")
    idx = np.r_[0:1000:10, 999]
    d = Demos(x=[x[idx] for x in d.x], t=[t[idx] for t in d.t], source=d.source, kind="discrete", meta=d.meta)
    m = fit(d, settings=preset("fast", iterations=10), progress=False, evaluate=False)
    r = check(m)
    assert r.samples >= 100_000
    assert r.ok, r.table()


def test_trained_periodic_model_passes():
    m = fit(make_cycle_demos("bean", n_demos=2), settings=preset("fast", iterations=10), progress=False,
            evaluate=False)
    r = check(m, samples=20_000)
    names = [row.name for row in r.rows]
    assert "min speed on cycle" in names and "random starts reach cycle" in names
    assert r.ok, r.table()
