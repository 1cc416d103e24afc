"""Safe model swaps for the policy: a path from the bus is untrusted input.

A request (a put on ``<robot>/policy/model``, or the model file changing on disk) names a path. It is
served only if every step passes, in this order, off the control thread:

1. the path text is at most ``MAX_PATH_BYTES`` of UTF-8 without NUL, and — when the operator named a
   model directory — resolves (symlinks followed) inside it;
2. the file is a regular file of at most ``max_bytes``, opened without blocking
   (:func:`learn.modelfile.read_bounded`: a FIFO, a device, a directory or a symlink loop is refused
   unread);
3. it parses as a model (:func:`learn.store.load_model_bytes`: no code runs from it), takes 3-D
   world positions and gives a finite velocity near its target;
4. it passes ``learn check``'s fast form (:func:`learn.check.check` with ``fast=True``) — unless a pass
   of the full or the fast check is remembered for these exact bytes (:mod:`learn.verdicts`: a restarted
   policy or a swap back to a model already served starts at once);

and all of it within ``time_limit`` seconds. One request is worked on at a time in a job thread, the
others wait in order (at most ``PENDING`` of them: past that the oldest waiting one is refused). A job
past its time limit is refused and abandoned (threads cannot be killed; while it still runs, further
requests are refused rather than piling up).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

log = logging.getLogger("serve.swap")
MAX_PATH_BYTES = 4096
PENDING = 4                # model requests waiting for the loader


class SwapRefused(ValueError):
    """A model that must not be served; the message is one line naming the path and the reason."""


@dataclass(frozen=True)
class SwapSettings:
    max_bytes: int = 16 * 1024 * 1024      # model files here are ~40 KB
    time_limit: float = 5.0                # s for read + parse + check
    model_dir: Path | None = None          # serve only files inside this directory (None: anywhere)
    check: bool = True                     # run learn check's fast form before serving


def path_from_payload(payload: bytes) -> str:
    """The path a model request names (``SwapRefused`` for anything that is not a plausible path)."""
    if len(payload) > MAX_PATH_BYTES:
        raise SwapRefused(f"a {len(payload)}-byte payload is not a path (limit {MAX_PATH_BYTES} bytes)")
    try:
        text = payload.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SwapRefused("the payload is not UTF-8 text naming a path") from None
    if not text or "\x00" in text:
        raise SwapRefused("the payload is empty or contains NUL bytes: not a path")
    return text


def load_servable(path: str | Path, settings: SwapSettings = SwapSettings()) -> Any:
    """Steps 1–4 above (without the time limit); returns the motion or raises ``SwapRefused``."""
    from learn.modelfile import ModelFileError, read_bounded   # learn imports numpy only, not torch
    from learn.store import load_model_bytes

    path = Path(path)
    if settings.model_dir is not None:
        root = os.path.realpath(settings.model_dir)
        try:
            real = os.path.realpath(path, strict=True)
        except (OSError, RuntimeError) as e:         # RuntimeError: a symlink loop on older Pythons
            raise SwapRefused(f"{path}: cannot resolve ({getattr(e, 'strerror', None) or e})") from None
        if os.path.commonpath([root, real]) != root:
            raise SwapRefused(f"{path}: outside the model directory {settings.model_dir}")
    try:
        raw = read_bounded(path, settings.max_bytes)
        model = load_model_bytes(raw, str(path))
    except ModelFileError as e:
        raise SwapRefused(str(e)) from None
    if model.dim != 3:
        raise SwapRefused(f"{path}: model takes {model.dim}-D positions; serving needs 3-D world positions "
                          "(fit it with a task frame)")
    probe = np.asarray(model.target, dtype=np.float64).reshape(-1)
    with np.errstate(all="ignore"):
        v = np.asarray(model.velocity_point(tuple((probe + 0.01).tolist())))    # the call the 1 kHz path makes
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise SwapRefused(f"{path}: model gives a non-finite or misshaped velocity near its target")
    if settings.check:
        _checked(model, raw, path)
    return model


def _checked(model: Any, raw: bytes, path: Path) -> None:
    """Step 4: the remembered pass of these bytes, else the fast check (its pass remembered)."""
    from learn import verdicts
    from learn.check import check

    known = verdicts.recall(raw)
    if known is not None:
        log.info("%s: learn check (%s, %d samples) passed these bytes before (sha256 %s…): not checked again",
                 path, known.form, known.samples, known.model_sha256[:12])
        return
    report = check(model, fast=True)
    if not report.ok:
        failed = ", ".join(r.name.strip() for r in report.rows if not r.ok)
        raise SwapRefused(f"{path}: fails learn check ({failed}); run `learn check {path}` for the table")
    verdicts.remember(raw, "fast", report.samples)


class ModelLoader:
    """Loads requested models one at a time, each within the time limit, in its own threads.

    ``on_loaded(path, motion)`` and ``on_refused(path, reason)`` are called from the loader's thread.
    """

    def __init__(self, settings: SwapSettings, on_loaded: Callable[[Path, Any], None],
                 on_refused: Callable[[str, str], None]):
        self.settings = settings
        self._on_loaded, self._on_refused = on_loaded, on_refused
        self._pending: deque[str] = deque()
        self._cv = threading.Condition()
        self._stop = False
        self._abandoned: threading.Thread | None = None
        self._thread = threading.Thread(target=self._run, name="policy-model-loader", daemon=True)

    def start(self) -> "ModelLoader":
        self._thread.start()
        return self

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)

    def request(self, path: str) -> None:
        """Ask for ``path`` to be loaded (never blocks)."""
        with self._cv:
            dropped = self._pending.popleft() if len(self._pending) >= PENDING else None
            self._pending.append(path)
            self._cv.notify()
        if dropped is not None:
            self._on_refused(dropped, f"{dropped}: refused unread: {PENDING} newer model requests arrived "
                                      "while it waited")

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                path = self._pending.popleft()
            self._load(path)

    def _load(self, path: str) -> None:
        if self._abandoned is not None and self._abandoned.is_alive():
            self._on_refused(path, f"{path}: refused: a previous load past its time limit is still running")
            return
        result: list = []

        def job() -> None:
            try:
                result.append(load_servable(path, self.settings))
            except SwapRefused as e:
                result.append(e)
            except Exception as e:   # a loader bug is a refusal too, never a dead loader
                result.append(SwapRefused(f"{path}: cannot be served ({type(e).__name__}: {e})"))

        t0 = time.monotonic()
        worker = threading.Thread(target=job, name="policy-model-job", daemon=True)
        worker.start()
        worker.join(self.settings.time_limit)
        if worker.is_alive():
            self._abandoned = worker
            self._on_refused(path, f"{path}: refused: loading and checking took longer than "
                                   f"{self.settings.time_limit:g} s")
        elif isinstance(result[0], SwapRefused):
            self._on_refused(path, str(result[0]))
        else:
            log.info("model %s loaded and checked in %.0f ms", path, 1e3 * (time.monotonic() - t0))
            self._on_loaded(Path(path), result[0])
