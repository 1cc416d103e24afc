"""Classical RK4 integration of an autonomous velocity field, vectorised over many starts (numpy).

``velocity`` maps (N, d) positions to (N, d) velocities. Time steps are given explicitly so a
reproduction can follow a demonstration's own (possibly uneven) sampling, as protocol lasa-v1 asks.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

VelocityFn = Callable[[np.ndarray], np.ndarray]


def rk4(velocity: VelocityFn, x0: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Integrate from ``x0`` (N, d) with steps ``dt``: (S,) shared or (S, N) one column per start.

    Returns the trajectory (S + 1, N, d), the first row being ``x0``.
    """
    x = np.array(x0, dtype=np.float64, ndmin=2)
    dt = np.asarray(dt, dtype=np.float64)
    if dt.ndim == 1:
        dt = np.broadcast_to(dt[:, None], (dt.shape[0], x.shape[0]))
    if dt.ndim != 2 or dt.shape[1] != x.shape[0]:
        raise ValueError(f"dt must be (S,) or (S, {x.shape[0]}), got {dt.shape}")
    out = np.empty((dt.shape[0] + 1,) + x.shape)
    out[0] = x
    for k in range(dt.shape[0]):
        h = dt[k][:, None]
        k1 = velocity(x)
        k2 = velocity(x + 0.5 * h * k1)
        k3 = velocity(x + 0.5 * h * k2)
        k4 = velocity(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out[k + 1] = x
    return out


def rk4_final(velocity: VelocityFn, x0: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Only the end points (N, d) after ``steps`` fixed steps — no (S, N, d) history kept."""
    x = np.array(x0, dtype=np.float64, ndmin=2)
    for _ in range(int(steps)):
        k1 = velocity(x)
        k2 = velocity(x + 0.5 * dt * k1)
        k3 = velocity(x + 0.5 * dt * k2)
        k4 = velocity(x + dt * k3)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def reproduce(velocity: VelocityFn, t: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Reproduction from ``x0`` (d,) on the time grid ``t`` (T,): returns (T, d)."""
    return rk4(velocity, np.asarray(x0)[None], np.diff(np.asarray(t, dtype=np.float64)))[:, 0]


def reproduce_all(velocity: VelocityFn, ts: list[np.ndarray], x0s: list[np.ndarray]) -> list[np.ndarray]:
    """Reproduce several demos at once; demos of equal length are integrated as one batch."""
    out: list[np.ndarray | None] = [None] * len(ts)
    by_len: dict[int, list[int]] = {}
    for i, t in enumerate(ts):
        by_len.setdefault(len(t), []).append(i)
    for idx in by_len.values():
        dt = np.stack([np.diff(np.asarray(ts[i], dtype=np.float64)) for i in idx], axis=1)
        traj = rk4(velocity, np.stack([np.asarray(x0s[i], dtype=np.float64) for i in idx]), dt)
        for j, i in enumerate(idx):
            out[i] = traj[:, j]
    return out  # type: ignore[return-value]


def task_velocity(motion) -> VelocityFn:
    """Velocity of a ``LearnedMotion`` in its task coordinates (the coordinates of ``Demos.x``)."""
    field, target, scale = motion.field, np.asarray(motion.target_task, dtype=np.float64), float(motion.scale)
    return lambda x: scale * field.velocity((np.asarray(x, dtype=np.float64) - target) / scale)


__all__ = ["rk4", "rk4_final", "reproduce", "reproduce_all", "task_velocity"]
