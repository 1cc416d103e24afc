"""Human-like pushes on the end effector: scripted disturbances for recording and serving.

A push is a force that ramps up and back down smoothly (a hand pressing and letting go):

    F(t) = peak · sin²(π (t − t0) / duration)     for t0 ≤ t ≤ t0 + duration, else 0

so it starts and ends at zero force with zero slope and reaches ``peak`` at mid-time. Forces of
overlapping pushes add. Apply ``schedule.force_at(world.t)`` with ``panda.apply_external_force``
*every* physics step (PyBullet's external forces last one step).

Presets (seeded, over a horizon): pushes 0.1–0.5 s long, 10–60 N peak, mostly in the task plane
(a normal component of at most 20 % of the peak), separated by pauses that leave the arm time to
recover. ``none`` has no pushes.

Schedule file (JSON), a list of pushes::

    [
      {"t0": 2.0, "duration": 0.3, "force": [25.0, 0.0, 0.0], "label": "from the left"},
      {"t0": 5.5, "duration": 0.2, "force": [0.0, -40.0, 5.0]}
    ]

``t0`` (s, >= 0, time of the push's start), ``duration`` (s, > 0), ``force`` (N, peak force,
3 numbers, world frame) are required; ``label`` (string) is optional (default ``push<i>``).
A file that breaks these rules gives a :class:`PushFileError` whose one-line message names the file
and the entry.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.errors import first_line

MAX_FILE_FORCE = 500.0     # N: above this a schedule file is surely a unit mistake
MAX_SCHEDULE_BYTES = 4 * 1024 * 1024


class PushFileError(ValueError):
    """A push schedule file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True, eq=False)
class Push:
    t0: float                 # s, start
    duration: float           # s
    force: np.ndarray         # (3,) N, peak force (world frame)
    label: str = "push"

    def force_at(self, t: float) -> np.ndarray:
        s = (t - self.t0) / self.duration
        if s <= 0.0 or s >= 1.0:
            return np.zeros(3)
        return self.force * math.sin(math.pi * s) ** 2

    def active(self, t: float) -> bool:
        return self.t0 <= t <= self.t0 + self.duration

    @property
    def t1(self) -> float:
        return self.t0 + self.duration

    def to_json(self) -> dict:
        return {"t0": self.t0, "duration": self.duration, "force": [float(x) for x in self.force],
                "label": self.label}


@dataclass(frozen=True)
class PresetSpec:
    """Statistics of one preset (uniform ranges)."""

    peak: tuple[float, float]         # N
    duration: tuple[float, float]     # s
    pause: tuple[float, float]        # s between the end of one push and the start of the next


PRESETS: dict[str, PresetSpec | None] = {
    "none": None,
    "gentle": PresetSpec(peak=(10.0, 20.0), duration=(0.3, 0.5), pause=(4.0, 6.0)),
    "human": PresetSpec(peak=(15.0, 40.0), duration=(0.15, 0.4), pause=(3.0, 5.0)),
    "rough": PresetSpec(peak=(30.0, 60.0), duration=(0.1, 0.3), pause=(2.0, 3.5)),
}
FIRST_PUSH_AFTER = 1.0        # s: let the motion start before the first push
NORMAL_SHARE = 0.2            # largest normal component relative to the peak ("mostly in the plane")


@dataclass
class PushSchedule:
    pushes: list[Push] = field(default_factory=list)
    source: str = "none"       # preset name or file path: recorded with the pushes

    def __post_init__(self) -> None:
        self.pushes = sorted(self.pushes, key=lambda p: p.t0)
        # called every physics step over horizons of hours: find candidates by bisection, not a scan
        # (so treat a schedule as immutable once built)
        self._t0 = [p.t0 for p in self.pushes]
        self._longest = max((p.duration for p in self.pushes), default=0.0)

    def _candidates(self, t: float) -> list[Push]:
        lo = bisect.bisect_left(self._t0, t - self._longest)
        hi = bisect.bisect_right(self._t0, t)
        return self.pushes[lo:hi]

    def force_at(self, t: float) -> np.ndarray:
        """Total push force (3,) at time ``t`` (sum of the active pushes)."""
        f = np.zeros(3)
        for p in self._candidates(t):
            if t < p.t1:
                f = f + p.force_at(t)
        return f

    def active(self, t: float) -> list[Push]:
        """The pushes acting at ``t`` (empty list: none), e.g. to label the recorded wrench."""
        return [p for p in self._candidates(t) if p.active(t)]

    @property
    def end(self) -> float:
        return max((p.t1 for p in self.pushes), default=0.0)

    def to_json(self) -> list[dict]:
        return [p.to_json() for p in self.pushes]

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))


def preset(name: str, horizon: float, seed: int = 0, plane_axes: np.ndarray | None = None) -> PushSchedule:
    """A seeded schedule of preset ``name`` over ``[0, horizon]`` s.

    ``plane_axes`` (3, 2) orthonormal columns span the task plane (default: horizontal x-y); the
    push directions lie mostly in it. The same (name, horizon, seed, plane) gives the same pushes.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown push preset {name!r}; valid: {', '.join(PRESETS)}")
    spec = PRESETS[name]
    if spec is None:
        return PushSchedule([], source=name)
    axes = np.eye(3)[:, :2] if plane_axes is None else np.asarray(plane_axes, dtype=float)
    if axes.shape != (3, 2):
        raise ValueError(f"plane_axes must be (3, 2), got {axes.shape}")
    normal = np.cross(axes[:, 0], axes[:, 1])
    rng = np.random.default_rng(seed)
    pushes, t, i = [], FIRST_PUSH_AFTER, 0
    while True:
        duration = rng.uniform(*spec.duration)
        if t + duration > horizon:
            break
        angle = rng.uniform(0.0, 2.0 * np.pi)
        direction = axes @ [np.cos(angle), np.sin(angle)] + rng.uniform(-NORMAL_SHARE, NORMAL_SHARE) * normal
        peak = rng.uniform(*spec.peak) * direction / np.linalg.norm(direction)
        pushes.append(Push(float(t), float(duration), peak, f"{name}{i}"))
        t += duration + rng.uniform(*spec.pause)
        i += 1
    return PushSchedule(pushes, source=name)


def load(path: str | Path) -> PushSchedule:
    """Read a schedule file (format in the module docstring); :class:`PushFileError` on any problem."""
    path = Path(path)
    try:
        too_big = path.stat().st_size > MAX_SCHEDULE_BYTES
        data = None if too_big else json.loads(path.read_text())
    except FileNotFoundError:
        raise PushFileError(f"{path}: no such push schedule file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise PushFileError(f"{path}: cannot read ({e.__class__.__name__})") from None
    except (ValueError, RecursionError) as e:
        raise PushFileError(f"{path}: not JSON ({first_line(e, 120)})") from None
    if too_big:
        raise PushFileError(f"{path}: more than {MAX_SCHEDULE_BYTES} bytes: not a push schedule")
    if not isinstance(data, list):
        raise PushFileError(f"{path}: expected a JSON list of pushes, got {type(data).__name__}")
    pushes = []
    for i, entry in enumerate(data):
        where = f"{path}: push {i}"
        if not isinstance(entry, dict):
            raise PushFileError(f"{where}: expected an object with t0, duration, force")
        unknown = set(entry) - {"t0", "duration", "force", "label"}
        if unknown:
            raise PushFileError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
        for key in ("t0", "duration", "force"):
            if key not in entry:
                raise PushFileError(f"{where}: missing '{key}'")
        t0, duration, force = entry["t0"], entry["duration"], entry["force"]
        if not _is_number(t0) or not math.isfinite(t0) or t0 < 0:
            raise PushFileError(f"{where}: t0 must be a finite number >= 0, got {t0!r:.40}")
        if not _is_number(duration) or not math.isfinite(duration) or duration <= 0:
            raise PushFileError(f"{where}: duration must be a finite number > 0, got {duration!r:.40}")
        if (not isinstance(force, list) or len(force) != 3 or not all(_is_number(x) for x in force)
                or not all(math.isfinite(x) for x in force)):
            raise PushFileError(f"{where}: force must be a list of 3 finite numbers (N), got {force!r:.60}")
        if np.linalg.norm(force) > MAX_FILE_FORCE:
            raise PushFileError(f"{where}: force of {np.linalg.norm(force):.0f} N exceeds {MAX_FILE_FORCE:.0f} N")
        label = entry.get("label", f"push{i}")
        if not isinstance(label, str):
            raise PushFileError(f"{where}: label must be a string")
        pushes.append(Push(float(t0), float(duration), np.array(force, dtype=float), label))
    return PushSchedule(pushes, source=str(path))


def schedule(spec: str, horizon: float, seed: int = 0, plane_axes: np.ndarray | None = None) -> PushSchedule:
    """``--pushes PRESET|FILE``: a preset name, else the path of a schedule file."""
    if spec in PRESETS:
        return preset(spec, horizon, seed, plane_axes)
    if not Path(spec).exists() and not spec.endswith(".json"):
        raise PushFileError(f"--pushes {spec!r}: neither a preset ({', '.join(PRESETS)}) nor an existing file")
    return load(spec)


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)



MAX_LIVE_PUSHES = 4        # pushes requested while running that may act at once


class LivePushes:
    """Pushes requested while the robot runs (a key, a Foxglove button), started at the robot's time.

    At most ``MAX_LIVE_PUSHES`` act at once (further requests are refused: ``add`` returns False);
    finished ones are forgotten, so the list stays short however long the run. Force and duration
    are bounded by the request's decoder (:class:`sim.bus.messages.PushRequest`).
    """

    def __init__(self, max_active: int = MAX_LIVE_PUSHES):
        self.max_active = max_active
        self.pushes: list[Push] = []
        self.applied = 0

    def add(self, force, duration: float, label: str, t: float) -> bool:
        self.pushes = [p for p in self.pushes if p.t1 > t]
        if len(self.pushes) >= self.max_active:
            return False
        self.applied += 1
        self.pushes.append(Push(float(t), float(duration), np.asarray(force, dtype=float), label))
        return True

    def __bool__(self) -> bool:
        return bool(self.pushes)

    def force_at(self, t: float) -> np.ndarray:
        f = np.zeros(3)
        for p in self.pushes:
            f = f + p.force_at(t)
        if self.pushes and all(p.t1 <= t for p in self.pushes):
            self.pushes = []
        return f

    def active(self, t: float) -> list[Push]:
        return [p for p in self.pushes if p.active(t)]
