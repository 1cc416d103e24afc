"""Passed stability checks remembered by content, so a model already checked is not checked again.

``learn check`` is deterministic: the same model bytes, judged by the same code, get the same verdict. A
pass is remembered under a key made of the SHA-256 of the model file's bytes and a digest of the judge —
every source file of the ``learn`` package and the numpy version — in
``$XDG_CACHE_HOME/lfd-panda/verdicts/<key>.json`` (default ``~/.cache``; ``$LFD_PANDA_VERDICTS`` names
another directory). A model changed by one bit, or
a changed ``learn``, has another key and is checked again. Only passes are kept (a refusal is quick and is
always re-made, with its reasons); the full check's pass stands for the fast one too, which is a sound
subset of it (:mod:`learn.check`).

The store is as trusted as the user's own cache directory: whoever can write there can also write the
code that runs. An entry that is unreadable, malformed or made for other bytes reads as no verdict, and a
cache that cannot be written only means nothing is remembered.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from learn.modelfile import ModelFileError, read_bounded

log = logging.getLogger("learn.verdicts")
FORMS = ("full", "fast")
MAX_ENTRY_BYTES = 4096


@dataclass(frozen=True)
class Verdict:
    """A passed check: ``form`` "full" (``learn check``) or "fast" (what a policy runs before serving)."""

    form: str
    samples: int                 # box samples of the check that passed
    model_sha256: str


def verdict_dir() -> Path:
    if os.environ.get("LFD_PANDA_VERDICTS"):
        return Path(os.environ["LFD_PANDA_VERDICTS"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lfd-panda" / "verdicts"


@lru_cache(maxsize=1)
def judge_digest() -> str:
    """SHA-256 over the ``learn`` package's sources (sorted by name) and the numpy version."""
    h = hashlib.sha256(f"numpy {np.__version__}\n".encode())
    for src in sorted(Path(__file__).parent.glob("*.py")):
        h.update(src.name.encode() + b"\0" + src.read_bytes() + b"\0")
    return h.hexdigest()


def _entry(model_bytes: bytes, root: Path | None) -> tuple[Path, str]:
    sha = hashlib.sha256(model_bytes).hexdigest()
    key = hashlib.sha256(f"{sha} {judge_digest()}".encode()).hexdigest()
    return (root or verdict_dir()) / f"{key}.json", sha


def recall(model_bytes: bytes, root: Path | None = None) -> Verdict | None:
    """The remembered pass for these model bytes and this ``learn``, or None."""
    path, sha = _entry(model_bytes, root)
    try:       # a regular file only, opened without blocking: a FIFO here must not hang serve start
        d = json.loads(read_bounded(path, MAX_ENTRY_BYTES))
        v = Verdict(form=d["form"], samples=int(d["samples"]), model_sha256=d["model_sha256"])
    except (ModelFileError, ValueError, KeyError, TypeError):
        return None
    return v if v.model_sha256 == sha and v.form in FORMS else None


def remember(model_bytes: bytes, form: str, samples: int, root: Path | None = None) -> None:
    """Keep a pass of check ``form`` (atomic write; a cache that cannot be written is logged, not raised)."""
    if form not in FORMS:
        raise ValueError(f"verdict form must be one of {FORMS}, got {form!r}")
    path, sha = _entry(model_bytes, root)
    if form == "fast" and (old := recall(model_bytes, root)) is not None and old.form == "full":
        return                                  # the full pass says more: keep it
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".verdict-")
        with os.fdopen(fd, "w") as f:
            json.dump(asdict(Verdict(form, int(samples), sha)), f)
        os.replace(tmp, path)
    except OSError as e:
        log.debug("verdict not remembered in %s: %s", path.parent, e)
