"""A learned motion as every later stage uses it: numpy in, numpy out, the demos' own units.

``LearnedMotion`` wraps a *field* (the numpy twin of a trained network, working in normalised
coordinates: target at the origin, data scaled to about [-1, 1]) with the normalisation and,
for motions learned in a task frame (e.g. a LASA shape drawn on the table), the map between world
coordinates and the task frame.

Field protocol (implemented by ``learn.discrete`` and ``learn.periodic``)::

    field.dim                      dimension of the normalised space
    field.velocity(z)  (N, k)->(N, k)   normalised velocity, no autograd
    field.lyapunov(z)  (N, k)->(N,)
    field.lyapunov_grad(z)  (N, k)->(N, k)   row gradient dV/dz (for `learn check`: V-dot, grad V . z)
    field.velocity_one(z)  (k,)->(k,)  optional: the same as velocity for one point, faster
    field.velocity_point(z)  k floats -> tuple of k floats   optional: one point without numpy arrays
    field.config  -> dict          JSON-serialisable architecture / constants
    field.arrays  -> dict[str, np.ndarray]   weights
    FieldClass.from_arrays(config, arrays)
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from functools import cached_property
from typing import Any, Protocol, Sequence

import numpy as np


class Field(Protocol):
    dim: int
    config: dict
    arrays: dict[str, np.ndarray]

    def velocity(self, z: np.ndarray) -> np.ndarray: ...
    def lyapunov(self, z: np.ndarray) -> np.ndarray: ...
    def lyapunov_grad(self, z: np.ndarray) -> np.ndarray: ...


@dataclass
class TaskFrame:
    """World <-> task coordinates: ``z_task = axes.T @ (x_world - origin)``.

    ``axes`` is (D_world, k) with orthonormal columns (k = task dimension, e.g. 2 for a motion
    in the table plane). Off the task subspace the motion is pulled back with ``normal_gain`` (1/s).
    """

    origin: np.ndarray
    axes: np.ndarray
    normal_gain: float = 5.0

    def to_task(self, x: np.ndarray) -> np.ndarray:
        return (x - self.origin) @ self.axes

    def to_world(self, z: np.ndarray) -> np.ndarray:
        return self.origin + z @ self.axes.T

    def velocity_to_world(self, x: np.ndarray, v_task: np.ndarray) -> np.ndarray:
        off = (x - self.origin) - ((x - self.origin) @ self.axes) @ self.axes.T
        return v_task @ self.axes.T - self.normal_gain * off


@dataclass
class LearnedMotion:
    kind: str                     # "discrete" | "periodic"
    field: Field
    target_task: np.ndarray       # (k,) task-frame target (periodic: the normalisation centre)
    scale: float                  # z = (x_task - target_task) / scale
    frame: TaskFrame | None = None
    metadata: dict[str, Any] = dc_field(default_factory=dict)

    @property
    def dim(self) -> int:
        """Dimension of the positions ``velocity`` takes (world dimension when a frame is set)."""
        return int(self.frame.axes.shape[0]) if self.frame is not None else int(self.field.dim)

    @property
    def target(self) -> np.ndarray:
        """The target (periodic: the centre) in the coordinates ``velocity`` takes."""
        return self.frame.to_world(self.target_task) if self.frame is not None else self.target_task

    def _batch(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        x2 = x[None] if single else x
        if x2.ndim != 2 or x2.shape[1] != self.dim:
            raise ValueError(f"expected positions of shape ({self.dim},) or (N, {self.dim}), got {x.shape}")
        return x2, single

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """Velocity at ``x`` (shape (d,) or (N, d)) in the demos' units per second."""
        one = getattr(self.field, "velocity_one", None)
        if one is not None and self.frame is None:         # the serving path: one point, no frame
            x1 = np.asarray(x, dtype=np.float64)
            if x1.shape == (self.field.dim,):
                return self.scale * one((x1 - self.target_task) / self.scale)
        x2, single = self._batch(x)
        xt = self.frame.to_task(x2) if self.frame is not None else x2
        v = self.scale * self.field.velocity((xt - self.target_task) / self.scale)
        if self.frame is not None:
            v = self.frame.velocity_to_world(x2, v)
        return v[0] if single else v

    def velocity_point(self, x: Sequence[float]) -> tuple[float, ...]:
        """:meth:`velocity` at one point, given and returned as plain floats: the policy's 1 kHz path. No numpy
        array is made when the field has a ``velocity_point`` (the discrete field's runs compiled); otherwise
        it is :meth:`velocity` on an array."""
        point = getattr(self.field, "velocity_point", None)
        if point is None or len(x) != self.dim:            # a wrong dimension: velocity's error names it
            return tuple(self.velocity(np.asarray(x, dtype=np.float64)).tolist())
        s, c, frame = self._as_floats
        if frame is None:
            return tuple(s * v for v in point([(xi - ci) / s for xi, ci in zip(x, c)]))
        origin, axes, gain = frame                           # axes: rows are world coordinates, (D_world, k)
        rel = [xi - oi for xi, oi in zip(x, origin)]
        zt = [sum(a[j] * r for a, r in zip(axes, rel)) for j in range(len(c))]           # axesᵀ (x − o)
        v = point([(zj - cj) / s for zj, cj in zip(zt, c)])
        # TaskFrame.velocity_to_world: axes · v_task − gain · (x − o off the task subspace)
        return tuple(s * sum(aj * vj for aj, vj in zip(a, v)) - gain * (r - sum(aj * zj for aj, zj in zip(a, zt)))
                     for a, r in zip(axes, rel))

    @cached_property
    def _as_floats(self) -> tuple[float, list[float], tuple[list[float], list[list[float]], float] | None]:
        """scale, target_task and the frame as Python floats, for :meth:`velocity_point` (a model is not changed
        after it is made: a swap makes a new one)."""
        f = self.frame
        return (float(self.scale), np.asarray(self.target_task, np.float64).tolist(),
                None if f is None else (f.origin.tolist(), f.axes.tolist(), float(f.normal_gain)))

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        x2, single = self._batch(x)
        xt = self.frame.to_task(x2) if self.frame is not None else x2
        V = self.field.lyapunov((xt - self.target_task) / self.scale)
        return V[0] if single else V
