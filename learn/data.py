"""Demonstrations: the one in-memory form every source (LASA, .npz, MCAP) is turned into.

A :class:`Demos` holds N demonstrations of one motion, each a time vector ``t`` (T,) and positions
``x`` (T, d) in the demos' own units (LASA: mm; recordings: metres, in the task's frame).
:func:`validate` is the single place that rejects bad input with a one-line :class:`DemoError`.

The ``.npz`` layout that ``learn fit`` reads (and ``collect export`` writes)::

    x_0, x_1, ...   (T_i, d) float positions of demo i
    t_0, t_1, ...   (T_i,)   float times of demo i, strictly increasing (seconds)
    kind            optional 0-d str: "discrete" or "periodic"
    meta            optional 0-d str: JSON object (task, frame, plane, target, units, ...)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

KINDS = ("discrete", "periodic")


class DemoError(ValueError):
    """Demonstrations that cannot be learned from; the message names the source and the problem."""


@dataclass
class Demos:
    """N demonstrations of one motion (positions and times, the demos' own units)."""

    x: list[np.ndarray]                 # each (T_i, d)
    t: list[np.ndarray]                 # each (T_i,)
    source: str = ""                    # where they came from, for error messages and metadata
    kind: str | None = None             # "discrete" / "periodic" when the source says so
    meta: dict[str, Any] = field(default_factory=dict)   # task, frame, plane, target, units, ...

    @property
    def dim(self) -> int:
        return int(self.x[0].shape[1])

    def __len__(self) -> int:
        return len(self.x)
