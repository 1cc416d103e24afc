"""RK4 against closed-form solutions."""

import numpy as np
import pytest

from learn.rollout import reproduce, reproduce_all, rk4, rk4_final


def test_rk4_exponential_decay_is_fourth_order_accurate():
    t = np.linspace(0, 2, 101)
    x = reproduce(lambda p: -p, t, np.array([1.0, -2.0]))
    assert x.shape == (101, 2)
    np.testing.assert_allclose(x, np.outer(np.exp(-t), [1.0, -2.0]), rtol=1e-7)


def test_rk4_rotation_with_uneven_steps_per_start():
    rot = lambda p: np.stack([-p[:, 1], p[:, 0]], axis=1)  # noqa: E731
    dt = np.stack([np.full(200, np.pi / 200), np.full(200, np.pi / 100)], axis=1)   # half and full turn
    out = rk4(rot, np.array([[1.0, 0.0], [1.0, 0.0]]), dt)
    np.testing.assert_allclose(out[-1], [[-1.0, 0.0], [1.0, 0.0]], atol=1e-6)
    assert np.allclose(rk4_final(rot, [[1.0, 0.0]], np.pi / 200, 200), [[-1.0, 0.0]], atol=1e-8)


def test_reproduce_all_keeps_order_for_mixed_lengths():
    ts = [np.linspace(0, 1, 11), np.linspace(0, 1, 21), np.linspace(0, 2, 11)]
    out = reproduce_all(lambda p: -p, ts, [np.ones(2), 2 * np.ones(2), 3 * np.ones(2)])
    assert [len(o) for o in out] == [11, 21, 11]
    assert out[2][-1] == pytest.approx(3 * np.exp(-2) * np.ones(2), rel=1e-4)
    with pytest.raises(ValueError):
        rk4(lambda p: -p, np.zeros((2, 2)), np.zeros((5, 3)))
