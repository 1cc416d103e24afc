"""Bounds on the commanded end-effector velocity: speed and acceleration.

A learned field is unbounded far from the demonstrations, a model swap or a push can make the desired
velocity jump, and any publisher on the bus can send a command: both the policy (``serve start``) and
the robot itself (``sim run``, whatever the command's source) pass commands through
:class:`VelocityLimiter`, with the same defaults:

    v  = v_des · min(1, v_max / |v_des|)                 (speed bound, direction kept)
    v ← v_prev + clip_norm(v − v_prev, a_max · Δt)       (acceleration bound)
    ω  = ω_des · min(1, ω_max / |ω_des|)                 (angular speed bound)

Δt is the time between the states the commands answer (simulation time in lockstep, so the bound is
deterministic). After a gap longer than ``restart_after`` (the watchdog fired, the robot restarted)
the previous command is taken as zero: the arm accelerates again from rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TICK = 1e-3   # s, the robot's control period


@dataclass(frozen=True)
class VelocityLimits:
    max_speed: float = 0.25      # m/s; the Panda allows 1.7 m/s, a safe teaching speed is well below
    max_accel: float = 2.5       # m/s²
    restart_after: float = 0.1   # s between states after which the ramp restarts from rest
    max_angular_speed: float = 1.0   # rad/s; the policy commands none, a teleoperation tool may

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_accel", "restart_after", "max_angular_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")


def bounded3(v, bound: float) -> tuple[float, float, float]:
    """A 3-vector (list, tuple or (3,) array) as floats scaled down, direction kept, to norm <= bound;
    a non-finite one (or one whose norm overflows) becomes zero.

    Plain floats: at 1 kHz numpy's per-call overhead on a 3-vector costs more than the arithmetic."""
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v     # also rejects anything but 3 numbers
    x, y, z = float(x), float(y), float(z)
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n):
        return 0.0, 0.0, 0.0
    k = bound / n if n > bound else 1.0
    return x * k, y * k, z * k


class VelocityLimiter:
    """Stateful: remembers the last command it let through and the time it answered."""

    def __init__(self, limits: VelocityLimits = VelocityLimits()):
        self.limits = limits
        self._last = (0.0, 0.0, 0.0)
        self._t: float | None = None

    def reset(self) -> None:
        self._last, self._t = (0.0, 0.0, 0.0), None

    def start_from(self, velocity, t: float) -> tuple[float, float, float]:
        """Ramp from ``velocity`` (bounded to the speed limit) as if it had been the command a tick before
        ``t``: the robot moving again after a hold accelerates from what the arm does, not from a zero that
        the arm, still settling, is not at. Returns the start."""
        self._last, self._t = bounded3(velocity, self.limits.max_speed), t - TICK
        return self._last

    def __call__(self, v_desired: np.ndarray, t: float) -> np.ndarray:
        """The bounded command for a desired velocity at time ``t`` (s); non-finite input -> zero."""
        return np.array(self.bound(v_desired, t))

    def bound(self, v_desired, t: float) -> tuple[float, float, float]:
        """:meth:`__call__` as three floats (the hot paths: no array per tick)."""
        x, y, z = bounded3(v_desired, self.limits.max_speed)
        dt = math.inf if self._t is None else t - self._t
        if not 0.0 <= dt <= self.limits.restart_after:
            # first command, a gap, or time went backwards (the robot restarted): ramp from rest,
            # allowing one control tick's worth of acceleration
            self._last, dt = (0.0, 0.0, 0.0), TICK
        lx, ly, lz = self._last
        dx, dy, dz = bounded3((x - lx, y - ly, z - lz), self.limits.max_accel * dt)
        self._last, self._t = (lx + dx, ly + dy, lz + dz), t
        return self._last

    def angular(self, w_desired: np.ndarray) -> np.ndarray:
        """The bounded angular velocity (rad/s); non-finite input -> zero."""
        return np.array(bounded3(w_desired, self.limits.max_angular_speed))

    def angular_bound(self, w_desired) -> tuple[float, float, float]:
        return bounded3(w_desired, self.limits.max_angular_speed)
