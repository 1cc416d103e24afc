"""Demonstrations -> a ready-to-use :class:`~learn.motion.LearnedMotion` (normalise, train, evaluate).

Normalisation (stored in the model): point-to-point motions put the target — the task-frame target
a recording declares in its metadata, else the mean of the demos' end points — at the origin;
periodic motions put the mean of all samples there. Both divide by ``scale = max |x − origin|``
so the data lie in the unit ball. Time is not scaled.

The metadata written with the model records everything needed to know what it is and how good it
was: kind, dimensions, target, scale, units, architecture, training settings, training result,
fit metrics (protocol lasa-v1 or the periodic protocol, on the training demos), data extent (used by
``learn check``), task frame, task, source, software version and creation time.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import sys
from dataclasses import replace
from importlib import metadata
from typing import Any

import numpy as np

from learn.demos import KINDS, DemoError, Demos, validate
from learn.metrics import demo_cycle, demo_period, discrete_metrics, periodic_metrics
from learn.motion import LearnedMotion, TaskFrame
from learn.rollout import task_velocity

TARGET_SPREAD_WARN = 0.05     # warn when demo end points spread more than 5% of the scale
_MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


PACKAGE = "lfd-panda"


def software_version() -> str:
    """The installed version of this software, recorded in every model file."""
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:      # a source tree that is not installed
        return "unknown"


def units_of(demos_meta: dict[str, Any]) -> str | None:
    u = demos_meta.get("units")
    return u if isinstance(u, str) else None


def one_mm(units: str | None, scale: float) -> float:
    """1 mm expressed in the demos' units (unknown units: 0.5% of the motion's scale)."""
    return 1.0 / _MM_PER_UNIT[units] if units in _MM_PER_UNIT else 0.005 * scale


def task_frame(demos: Demos) -> TaskFrame | None:
    """The task frame from ``demos.meta["frame"]`` ({"origin": [D], "axes": [[D], ...] one per task axis})."""
    spec = demos.meta.get("frame")
    if spec is None:
        return None
    try:
        origin = np.asarray(spec["origin"], dtype=np.float64)
        axes = np.asarray(spec["axes"], dtype=np.float64).T            # (D, k): one column per task axis
    except (KeyError, TypeError, ValueError):
        raise DemoError(f"{demos.source}: metadata 'frame' must be {{'origin': [D], 'axes': [[D], ...]}}") from None
    if origin.ndim != 1 or axes.ndim != 2 or axes.shape[0] != origin.shape[0] or axes.shape[1] != demos.dim:
        raise DemoError(f"{demos.source}: frame has origin {origin.shape} and {axes.shape[1] if axes.ndim == 2 else '?'} "
                        f"axes, demos have dimension {demos.dim}")
    if not np.allclose(axes.T @ axes, np.eye(axes.shape[1]), atol=1e-6):
        raise DemoError(f"{demos.source}: frame axes are not orthonormal")
    return TaskFrame(origin=origin, axes=axes)


def jsonable(obj: Any) -> Any:
    """Plain JSON types; NaN/inf become null (the model file's JSON is strict)."""
    plain = json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))

    def clean(o: Any) -> Any:
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, list):
            return [clean(v) for v in o]
        return o
    return clean(plain)


def _data_summary(demos: Demos) -> dict[str, Any]:
    allx = np.concatenate(demos.x)
    speeds = np.concatenate([np.linalg.norm(np.gradient(x, t, axis=0), axis=1) for x, t in zip(demos.x, demos.t)])
    return {"n_demos": len(demos), "samples": int(len(allx)),
            "bbox_lo": allx.min(axis=0).tolist(), "bbox_hi": allx.max(axis=0).tolist(),
            "duration_mean": float(np.mean([t[-1] - t[0] for t in demos.t])),
            "dt_mean": float(np.mean([np.mean(np.diff(t)) for t in demos.t])),
            "speed_max": float(speeds.max()), "speed_mean": float(speeds.mean())}


def resolve_settings(settings=None, seed: int | None = None, iterations: int | None = None):
    """Training settings: the given ones or the fast preset, with ``seed`` / ``iterations`` applied."""
    from learn.train import PRESETS

    s = settings if settings is not None else PRESETS["fast"]
    if seed is not None:
        s = replace(s, seed=int(seed))
    if iterations is not None:
        s = replace(s, iterations=int(iterations))
    return s


def fit(demos: Demos, kind: str | None = None, settings=None, seed: int | None = None,
        progress: bool = True, evaluate: bool = True) -> LearnedMotion:
    """Learn a stable motion from ``demos``.

    ``kind``: "discrete" (point-to-point) or "periodic"; default ``demos.kind``, else "discrete".
    ``settings``: a ``learn.train.TrainSettings`` (default: the "fast" preset); ``seed`` overrides its seed.
    ``evaluate``: compute the fit metrics stored in the metadata (a few seconds).
    """
    demos = validate(demos)
    kind = kind or demos.kind or "discrete"
    if kind not in KINDS:
        raise DemoError(f"{demos.source}: unknown kind {kind!r} (expected one of {', '.join(KINDS)})")
    frame = task_frame(demos)
    settings = resolve_settings(settings, seed)
    allx = np.concatenate(demos.x)

    if kind == "discrete":
        ends = np.stack([x[-1] for x in demos.x])
        origin = ends.mean(axis=0)
        declared = demos.meta.get("target")        # a recording declares its task-frame target
        if isinstance(declared, (list, tuple)) and len(declared) == demos.dim:
            origin = np.asarray(declared, dtype=np.float64)
    else:
        origin = allx.mean(axis=0)
    scale = float(np.max(np.linalg.norm(allx - origin, axis=1)))
    if not math.isfinite(scale) or scale <= 0:
        raise DemoError(f"{demos.source}: the demonstrations do not move (zero extent)")
    if kind == "discrete":
        spread = float(np.max(np.linalg.norm(ends - origin, axis=1)))
        if spread > TARGET_SPREAD_WARN * scale:
            print(f"warning: {demos.source}: demo end points are up to {spread:.3g} "
                  f"({100 * spread / scale:.1f}% of the motion's scale) from the target", file=sys.stderr)

    z = [(x - origin) / scale for x in demos.x]
    t = [np.asarray(ti, dtype=np.float64) for ti in demos.t]
    try:
        if kind == "discrete":
            from learn.discrete import fit_discrete
            field, info = fit_discrete(z, t, settings, progress=progress)
        else:
            from learn.periodic import fit_periodic
            field, info = fit_periodic(z, t, settings, progress=progress)
    except DemoError as e:   # the model found the demos unusable: say which demos
        msg = str(e)
        raise DemoError(msg if msg.startswith(demos.source) else f"{demos.source}: {msg}") from None

    units = units_of(demos.meta)
    meta: dict[str, Any] = {
        "kind": kind,
        "dims": {"task": demos.dim, "world": int(frame.axes.shape[0]) if frame else demos.dim},
        "target": origin.tolist(),
        "scale": scale,
        "units": units,
        "architecture": field.config,
        "training": settings.to_dict(),
        "fit": {"train_seconds": float(info.get("seconds", info.get("train_seconds", math.nan))),
                "loss": float(info.get("best_loss", info.get("loss", math.nan))),
                **{k: v for k, v in info.items() if k not in ("settings", "config")}},
        "data": _data_summary(demos),
        "frame": ({"origin": frame.origin.tolist(), "axes": frame.axes.T.tolist(),
                   "normal_gain": frame.normal_gain} if frame else None),
        "task": demos.meta.get("task"),
        "source": demos.source,
        "demos_meta": demos.meta,
        "software": {"package": PACKAGE, "version": software_version()},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    motion = LearnedMotion(kind=kind, field=field, target_task=origin, scale=scale, frame=frame, metadata={})
    if evaluate:
        meta["metrics"] = evaluate_fit(motion, demos)
    motion.metadata = jsonable(meta)
    return motion


def evaluate_fit(motion: LearnedMotion, demos: Demos, repro: list[np.ndarray] | None = None,
                 workers: int = 1) -> dict[str, Any]:
    """Metrics on the training demos, in their units: lasa-v1 (discrete) or the periodic protocol.

    ``repro``: the discrete reproductions from the demos' starts, if already computed; ``workers``: threads for
    the grid-convergence check (the same verdict with any number)."""
    f = task_velocity(motion)
    units = units_of(demos.meta)
    if motion.kind == "discrete":
        m = discrete_metrics(f, demos.x, demos.t, motion.target_task, tol=one_mm(units, motion.scale), repro=repro,
                             workers=workers)
        d = m.to_dict()
        d.pop("per_demo")
        d["tolerance"] = one_mm(units, motion.scale)
        return d
    cycle, period = learned_cycle(motion)
    reference = np.asarray(demos.meta["reference_cycle"]) if "reference_cycle" in demos.meta else None
    ref = reference if reference is not None else demo_cycle(demos.x)
    centre = motion.target_task[:2] + motion.scale * np.asarray(motion.field.centre)   # inside the cycle
    ref_period = float(demos.meta.get("period") or demo_period(demos.x, demos.t, centre))
    m = periodic_metrics(f, cycle, period, ref, ref_period, reference_closed=reference is not None)
    return m.to_dict()


def learned_cycle(motion: LearnedMotion, n: int = 1000) -> tuple[np.ndarray, float]:
    """The learned limit cycle in task coordinates (n, k) and its period (s)."""
    z = np.asarray(motion.field.cycle(n), dtype=np.float64)
    return motion.target_task + motion.scale * z, float(motion.field.period())


__all__ = ["fit", "evaluate_fit", "jsonable", "learned_cycle", "resolve_settings", "task_frame", "one_mm", "software_version"]
