"""``collect export``: complete episodes -> demonstrations in the task frame (the ``.npz`` of ``learn fit``).

Positions are mapped into the task frame declared by the run metadata, ``z_j = axes_j · (x − origin)``
(e.g. a LASA shape drawn on the table becomes 2-D table coordinates), in metres; times start at 0
for each demo. Aborted and incomplete episodes are left out. The ``.npz`` layout is the one
documented in ``learn/data.py``: ``x_i`` (T_i, k), ``t_i`` (T_i,), ``kind`` and ``meta`` (JSON) as
0-d strings. ``learn fit run.mcap`` calls :func:`read_recording_demos` (duck-typed like
``learn.data.Demos``: ``x``, ``t``, ``kind``, ``meta``, ``source``); errors are one-line
``RecordingError`` (a ``ValueError``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collect.mcap_io import RecordingError
from collect.reader import Recording, read_recording


@dataclass
class DemoArrays:
    """Demonstrations as plain arrays (collect never imports learn; ``learn.data`` wraps these)."""

    x: list[np.ndarray]               # each (T_i, k), task frame, metres
    t: list[np.ndarray]               # each (T_i,), seconds from the episode's first sample
    kind: str                         # "discrete" | "periodic"
    meta: dict[str, Any] = field(default_factory=dict)
    episodes: list[int] = field(default_factory=list)   # episode index of each demo
    source: str = ""                  # the recording's path (error messages, model metadata)

    @property
    def dim(self) -> int:
        return int(self.x[0].shape[1])

    def __len__(self) -> int:
        return len(self.x)


def recording_to_demos_arrays(rec: Recording) -> DemoArrays:
    """Every complete episode of ``rec`` in the task frame; raises ``RecordingError`` if none is usable."""
    where = str(rec.path)
    run = rec.run
    episodes = rec.complete_episodes
    if not episodes:
        n = len(rec.episodes)
        raise RecordingError(f"{where}: no complete episode to export ({n} episode(s), none ended normally)")
    xs, ts = [], []
    for e in episodes:
        if e.t.size < 2:
            raise RecordingError(f"{where}: episode {e.index} has {e.t.size} state sample(s), need at least 2")
        if np.any(np.diff(e.t) <= 0):
            raise RecordingError(f"{where}: episode {e.index} has non-increasing sample times")
        xs.append(run.to_task(e.ee_position))
        ts.append(e.t - e.t[0])
    meta = {
        "task": run.task,
        "kind": run.kind,
        "frame": {"origin": run.frame_origin, "axes": run.frame_axes},
        "plane": run.plane,
        "target": run.target,                    # task frame
        "target_world": run.target_world,
        "units": "m",
        "rate": run.rate,
        "seed": run.seed,
        "source": f"{where} ({run.source})",
        "software": run.software,
        "episodes": [e.index for e in episodes],
    }
    return DemoArrays(x=xs, t=ts, kind=run.kind, meta=meta, episodes=[e.index for e in episodes], source=where)


def read_recording_demos(path: str | Path) -> DemoArrays:
    """The demonstrations of recording ``path`` (what ``learn fit run.mcap`` calls)."""
    return recording_to_demos_arrays(read_recording(path))


def export_npz(path_in: str | Path, path_out: str | Path) -> DemoArrays:
    """Read ``path_in`` (MCAP) and write its complete episodes to ``path_out`` (.npz)."""
    demos = read_recording_demos(path_in)
    arrays: dict[str, np.ndarray] = {}
    for i, (x, t) in enumerate(zip(demos.x, demos.t)):
        arrays[f"x_{i}"], arrays[f"t_{i}"] = x, t
    arrays["kind"] = np.array(demos.kind)
    arrays["meta"] = np.array(json.dumps(demos.meta))
    path_out = Path(path_out)
    try:
        with open(path_out, "wb") as f:   # a file object: np.savez would otherwise append ".npz"
            np.savez(f, **arrays)
    except OSError as e:
        raise RecordingError(f"{path_out}: cannot write ({e.strerror})") from None
    return demos
