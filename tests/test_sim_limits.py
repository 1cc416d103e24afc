"""sim.bus.limits: speed and acceleration bounds of the commanded velocity."""

import numpy as np
import pytest

from sim.bus.limits import TICK, VelocityLimiter, VelocityLimits


def test_speed_is_bounded_and_direction_kept():
    lim = VelocityLimiter(VelocityLimits(max_speed=0.2, max_accel=1e6))
    v = lim(np.array([3.0, 4.0, 0.0]), t=0.0)
    assert np.linalg.norm(v) == pytest.approx(0.2)
    assert v / np.linalg.norm(v) == pytest.approx(np.array([0.6, 0.8, 0.0]))


def test_acceleration_is_bounded_per_state_interval():
    lim = VelocityLimiter(VelocityLimits(max_speed=1.0, max_accel=2.0))
    speeds = [np.linalg.norm(lim(np.array([1.0, 0.0, 0.0]), t=k * 1e-3)) for k in range(1000)]
    steps = np.diff([0.0] + speeds)
    assert np.all(steps <= 2.0 * 1e-3 + 1e-12)
    assert speeds[-1] == pytest.approx(1.0)          # reaches the bound after ~0.5 s
    assert speeds[100] == pytest.approx(0.202, abs=1e-9)


def test_nan_and_inf_become_zero_and_gap_restarts_from_rest():
    lim = VelocityLimiter(VelocityLimits(max_speed=1.0, max_accel=10.0, restart_after=0.1))
    for k in range(200):
        lim(np.array([0.0, 1.0, 0.0]), t=k * 1e-3)
    assert np.all(lim(np.array([np.nan, 0.0, 0.0]), t=0.2) == pytest.approx(np.array([0.0, 1.0 - 0.01, 0.0])))
    v = lim(np.array([0.0, 1.0, 0.0]), t=5.0)       # long gap: ramp from zero again
    assert np.linalg.norm(v) == pytest.approx(10.0 * TICK)
    v = lim(np.array([0.0, 1.0, 0.0]), t=1.0)       # time went backwards (robot restarted)
    assert np.linalg.norm(v) == pytest.approx(10.0 * TICK)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_limits_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match="max_speed"):
        VelocityLimits(max_speed=bad)
