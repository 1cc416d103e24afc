"""Save and load a :class:`~learn.motion.LearnedMotion` as one model file (``learn.modelfile``, no pickle).

The file's JSON header carries ``meta = {"format": "lfd-motion", "schema": 2, ...metadata}`` where the
metadata (see ``learn.fitting``) holds kind, dims, target, scale, frame, architecture, training and
metrics; the arrays are the field's weights. Every way a file can be wrong — unreadable, foreign,
tampered, truncated, another schema, an unknown kind, missing arrays, wrong shapes — raises
:class:`~learn.modelfile.ModelFileError` with one line naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

import learn.modelfile as modelfile
from learn.errors import first_line
from learn.modelfile import MAX_FILE_BYTES, ModelFileError
from learn.motion import LearnedMotion, TaskFrame

FORMAT = "lfd-motion"
SCHEMA = 3
# schema 3 (learn v3): the periodic model is the closed-form one over Φ (learn.periodic); earlier
# periodic models (an MLP proposal, coupling-layer warps) are refused with a one-line message saying
# how to refit, as are schema 1's point-to-point models (an MLP field). Schema 2's point-to-point
# models are the same model as schema 3's and are read unchanged.
SCALE_RANGE = (1e-9, 1e9)     # normalisation scale in the demos' units (LASA ~40 mm, recordings ~0.1 m)


def _field_class(kind: str):
    if kind == "discrete":
        from learn.discrete import DiscreteField
        return DiscreteField
    if kind == "periodic":
        from learn.periodic import PeriodicField
        return PeriodicField
    return None


def save_model(path: str | Path, motion: LearnedMotion) -> None:
    """Write ``motion`` to ``path`` (atomically)."""
    meta = dict(motion.metadata)
    meta.update({"format": FORMAT, "schema": SCHEMA, "kind": motion.kind,
                 "target": np.asarray(motion.target_task, dtype=np.float64).tolist(),
                 "scale": float(motion.scale), "architecture": motion.field.config,
                 "frame": (None if motion.frame is None else
                           {"origin": np.asarray(motion.frame.origin, dtype=np.float64).tolist(),
                            "axes": np.asarray(motion.frame.axes, dtype=np.float64).T.tolist(),
                            "normal_gain": float(motion.frame.normal_gain)})})
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in motion.field.arrays.items()}
    modelfile.save(path, meta, arrays)


def load_model(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> LearnedMotion:
    """Read a model file written by :func:`save_model`; executes no code from the file.

    A path that is not a regular file of at most ``max_bytes`` is refused unread; every way the file
    can be wrong raises :class:`ModelFileError` (one line naming the file), nothing else.
    """
    return load_model_bytes(modelfile.read_bounded(path, max_bytes), str(path))


def load_model_bytes(raw: bytes, name: str) -> LearnedMotion:
    """The motion stored in the bytes of a model file (``name`` is for the messages)."""
    try:
        return _motion(*modelfile.parse(raw, name), name)
    except ModelFileError:
        raise
    except Exception as e:     # the contract: a hostile file is only ever a ModelFileError
        raise ModelFileError(f"{name}: corrupt model ({type(e).__name__}: {first_line(e, 80)})") from None


def _motion(meta: dict, arrays: dict[str, np.ndarray], name: str) -> LearnedMotion:
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{name}: not a motion model (format {_short(meta.get('format'))})")
    kind = meta.get("kind")
    schema = meta.get("schema")
    old = {(1, "discrete"): "learn v1 point-to-point", (1, "periodic"): "learn v1 periodic",
           (2, "periodic"): "learn v2 periodic"}.get((schema, kind) if isinstance(schema, int) else None)
    if old is not None:
        raise ModelFileError(f"{name}: a {old} model (schema {schema}), which this version no longer runs; "
                             f"refit it: learn fit {meta.get('source') or 'SOURCE'} -o {name}")
    if schema not in (2, SCHEMA):
        raise ModelFileError(f"{name}: model schema {_short(schema)}, this software reads {SCHEMA} (and 2)")
    cls = _field_class(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ModelFileError(f"{name}: unknown model kind {_short(kind)} (expected discrete or periodic)")
    try:
        config = meta["architecture"]
        field = cls.from_arrays(config, arrays)
        target = np.asarray(meta["target"], dtype=np.float64)
        scale = float(meta["scale"])
        frame = _frame(meta.get("frame"))
    except KeyError as e:
        raise ModelFileError(f"{name}: missing {_short(e.args[0])} in the model") from None
    except (ValueError, TypeError, IndexError) as e:
        raise ModelFileError(f"{name}: {first_line(e)}") from None
    if target.shape != (field.dim,):
        raise ModelFileError(f"{name}: target has shape {target.shape}, the field has dimension {field.dim}")
    if not (np.isfinite(target).all() and SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]):
        raise ModelFileError(f"{name}: target not finite or scale {scale:g} outside "
                             f"[{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]")
    if frame is not None and frame.axes.shape[1] != field.dim:
        raise ModelFileError(f"{name}: frame has {frame.axes.shape[1]} axes, the field has dimension {field.dim}")
    try:  # one evaluation catches weights whose shapes the field class did not check
        with np.errstate(all="ignore"):
            v = field.velocity(np.zeros((1, field.dim)) + 0.5)
        if np.shape(v) != (1, field.dim) or not np.isfinite(v).all():
            raise ValueError("the field evaluates to a wrong shape or non-finite velocity")
    except (ValueError, TypeError, IndexError) as e:
        raise ModelFileError(f"{name}: {first_line(e)}") from None
    metadata = {k: v for k, v in meta.items() if k not in ("format", "schema")}
    return LearnedMotion(kind=kind, field=field, target_task=target, scale=scale, frame=frame, metadata=metadata)


def _short(x: Any) -> str:
    """A value from the file, for a message: scalars shown (cut), containers only named."""
    return repr(x)[:40] if isinstance(x, (str, int, float, bool, type(None))) else f"<{type(x).__name__}>"


def _frame(spec: Any) -> TaskFrame | None:
    if spec is None:
        return None
    origin = np.asarray(spec["origin"], dtype=np.float64)
    axes = np.asarray(spec["axes"], dtype=np.float64).T
    gain = float(spec.get("normal_gain", 5.0))
    if origin.ndim != 1 or axes.ndim != 2 or axes.shape[0] != origin.shape[0]:
        raise ValueError(f"frame origin {origin.shape} and axes {axes.T.shape} do not fit together")
    if not (np.isfinite(origin).all() and np.isfinite(axes).all() and 0.0 <= gain <= 1e3):
        raise ValueError("frame origin, axes or normal gain not finite and in range")
    return TaskFrame(origin=origin, axes=axes, normal_gain=gain)


__all__ = ["FORMAT", "SCHEMA", "save_model", "load_model", "load_model_bytes", "ModelFileError"]
