"""learn check: passes real trained models, and fails fields that violate the conditions."""

import numpy as np
import pytest

from learn.check import check
from learn.cycles import make_cycle_demos
from learn.data import load_lasa
from learn.demos import Demos
from learn.fitting import fit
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


# ---------------------------------------------------------------- one verdict: the fast check is a subset
def _sound(fast, full) -> None:
    """Every row of the fast check is a row of the full one; a row the full check passes, the fast one
    passes too (so a model the full check passes is never refused by the fast one)."""
    full_rows = {row.name: row for row in full.rows}
    for row in fast.rows:
        assert row.name in full_rows, row.name
        assert row.ok or not full_rows[row.name].ok, (row.name, fast.table(), full.table())
    assert fast.ok or not full.ok


def test_the_fast_checks_samples_grid_and_cycle_starts_are_the_full_checks_first_ones():
    from learn.check import FAST, FULL, _near_target, _samples, check_starts
    from learn.metrics import grid_starts

    m = _motion(-np.eye(2))
    np.testing.assert_array_equal(_samples(m, 10_000, 0), _samples(m, 100_000, 0)[:10_000])
    np.testing.assert_array_equal(_near_target(2, 2000, 0), _near_target(2, 2000, 0))
    for k in (2, 3):
        lo, hi = -np.ones(k), np.arange(1.0, k + 1)
        full, fast = check_starts(lo, hi, FULL), check_starts(lo, hi, FAST)
        np.testing.assert_array_equal(full, grid_starts(lo, hi, n=10))
        assert len(fast) == 4 ** k and (fast[:, None, :] == full[None]).all(2).any(1).all()
        assert {tuple(p) for p in fast} >= {tuple(p) for p in full if np.isin(p, [full.min(0), full.max(0)]).all()}


@pytest.mark.parametrize("seed", range(12))
def test_fast_and_full_checks_never_contradict_on_random_linear_fields(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 1, (2, 2)) - rng.uniform(-0.5, 1.5) * np.eye(2)     # stable, unstable, spirals, saddles
    m = _motion(A)
    _sound(check(m, fast=True), check(m, samples=20_000))


def test_a_one_demo_recording_is_fitted_checked_full_then_fast_and_served_without_refusal(tmp_path):
    """The case of the issue: a reach fitted from a 1-demo recording passed ``learn check`` and the
    serve's fast check refused it. Recorded on the real simulator, fitted, both checks, then a real
    ``serve start`` that must answer with this model loaded."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from collect.record import record
    from learn import load_model, save_model
    from learn.data import load_mcap
    from serve.policy import query_info
    from sim.bus.transport import ZenohOptions, free_port, open_session

    record("reach", 1, tmp_path / "one.mcap", seed=0, progress=False)
    demos = load_mcap(tmp_path / "one.mcap")
    assert len(demos) == 1
    path = tmp_path / "one.lfd"
    save_model(path, fit(demos, progress=False, evaluate=False))
    motion = load_model(path)
    full, fast = check(motion), check(motion, fast=True)
    assert full.ok, full.table()
    _sound(fast, full)
    assert fast.ok, fast.table()

    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "serve.cli", "start", "--model", str(path), "--robot", "one",
                          "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        info = None
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            for _ in range(300):                    # until it answers (or has exited: refused)
                if p.poll() is not None:
                    break
                try:
                    info = query_info(s, "one", timeout=0.5)
                    break
                except TimeoutError:
                    time.sleep(0.1)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert info is not None, err
    assert info["model"]["path"] == str(path)
    assert "fails learn check" not in err and p.returncode == 0, err


def test_fast_and_full_checks_agree_on_the_test_suites_models(reach_model):
    """Every kind of model the tests fit: the reach of the serve tests, a LASA shape, a star-shaped
    and an unbent periodic cycle."""
    d = load_lasa("Sine")
    idx = np.r_[0:1000:10, 999]
    lasa = fit(Demos(x=[x[idx] for x in d.x], t=[t[idx] for t in d.t], source=d.source, kind="discrete",
                     meta=d.meta), settings=preset("fast", iterations=10), progress=False, evaluate=False)
    models = [reach_model[1], lasa] + [fit(make_cycle_demos(name, n_demos=2), progress=False, evaluate=False)
                                        for name in ("bean", "horseshoe")]
    for m in models:
        full, fast = check(m, samples=30_000), check(m, fast=True)
        assert full.ok, full.table()
        _sound(fast, full)
