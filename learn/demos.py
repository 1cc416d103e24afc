"""Demonstrations: the one in-memory form every source (LASA, .npz, MCAP, bags, synthetic) is turned into.

A :class:`Demos` holds N demonstrations of one motion, each a time vector ``t`` (T,) and positions
``x`` (T, d) in the demos' own units (LASA: mm; recordings: metres, in the task's frame).
:func:`validate` is the single place that rejects bad input with a one-line :class:`DemoError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

KINDS = ("discrete", "periodic")
MAX_DIM = 32                    # dimensions a motion may have (the models are sized for a handful)
MAX_SAMPLES = 2_000_000         # samples over all demos (LASA has 7000; an hour at 100 Hz is 360 000)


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


# ---------------------------------------------------------------- validation
def validate(demos: Demos) -> Demos:
    """Raise :class:`DemoError` (one line: source and problem) unless ``demos`` can be learned from.

    Also converts every array to float64 in place, so later stages need not care.
    """
    src = demos.source or "<demos>"
    if len(demos.x) == 0:
        raise DemoError(f"{src}: no demonstrations")
    if len(demos.t) != len(demos.x):
        raise DemoError(f"{src}: {len(demos.x)} position arrays but {len(demos.t)} time arrays")
    if demos.kind is not None and demos.kind not in KINDS:
        raise DemoError(f"{src}: unknown kind {demos.kind!r} (expected one of {', '.join(KINDS)})")
    total = sum(int(np.size(x)) for x in demos.x)
    if total > MAX_SAMPLES * MAX_DIM:
        raise DemoError(f"{src}: {total} values, more than this tool learns from (at most {MAX_SAMPLES} samples)")
    dim0 = None
    for i, (x, t) in enumerate(zip(demos.x, demos.t)):
        try:
            x = np.asarray(x, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64)
        except (TypeError, ValueError):
            raise DemoError(f"{src}: demo {i}: positions/times are not numeric") from None
        if x.ndim == 1 and x.size == 0:
            x = x.reshape(0, dim0 or 0)
        if x.ndim != 2:
            raise DemoError(f"{src}: demo {i}: positions must be (T, d), got shape {x.shape}")
        if x.shape[0] == 0:
            raise DemoError(f"{src}: demo {i} is empty (0 samples)")
        if x.shape[0] == 1:
            raise DemoError(f"{src}: demo {i} has a single sample (need at least 2)")
        if t.shape != (x.shape[0],):
            raise DemoError(f"{src}: demo {i}: {x.shape[0]} positions but times of shape {t.shape}")
        if dim0 is None:
            dim0 = x.shape[1]
            if not 2 <= dim0 <= MAX_DIM:
                raise DemoError(f"{src}: dimension {dim0} not supported (need 2 <= d <= {MAX_DIM})")
        elif x.shape[1] != dim0:
            raise DemoError(f"{src}: demo {i} has dimension {x.shape[1]}, demo 0 has {dim0}")
        bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(t)
        if bad.any():
            raise DemoError(f"{src}: demo {i}: NaN/inf sample at index {int(np.argmax(bad))}")
        dt = np.diff(t)
        if (dt <= 0).any():
            k = int(np.argmax(dt <= 0)) + 1
            raise DemoError(f"{src}: demo {i}: time not strictly increasing at sample {k}")
        demos.x[i], demos.t[i] = x, t
    n = sum(len(x) for x in demos.x)
    if n > MAX_SAMPLES:
        raise DemoError(f"{src}: {n} samples, more than the {MAX_SAMPLES} this tool learns from (subsample them)")
    return demos
