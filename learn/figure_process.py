"""``learn fit``'s figure drawn in a process of its own, overlapping the fit on a second core.

The process starts before the fit. It imports matplotlib while the fit runs. Given the fitted motion
(:meth:`FigureProcess.begin`) it draws the field's streamlines (:class:`learn.plots.MotionFigure`, most of the
figure's cost) while this process computes the reproductions; given those (``add_reproductions``) it
finishes the figure while this process computes the metrics and writes the model file. Only what is sent
crosses over: the motion, the demos and the reproductions, pickled. They are numpy arrays and
dataclasses this process made itself; model files read from outside never go through pickle. If the process
cannot start, cannot be sent the job, or fails, the figure is drawn here instead, so the result is the same
figure, or the same error, as drawing it in place.
"""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path
from typing import Any, Sequence

from learn.demos import Demos
from learn.motion import LearnedMotion

WAIT_S = 300.0      # a figure takes about a second; past this the process is taken for stuck


class FigureProcess:
    """``begin`` and ``add_reproductions`` hand the job over in two parts (neither blocks on the drawing);
    ``result`` waits for the PNG's path. Use as a context manager: the process is always stopped."""

    def __init__(self) -> None:
        self._job: tuple | None = None
        self._repro: tuple | None = None
        try:
            ctx = mp.get_context("spawn")      # never fork a process that may hold library threads
            self._conn, child = ctx.Pipe()
            self._proc: Any = ctx.Process(target=_serve, args=(child,), name="learn-figure", daemon=True)
            self._proc.start()
            child.close()
        except OSError:
            self._proc = None

    def begin(self, motion: LearnedMotion, path: str | Path, demos: Demos | None = None) -> None:
        """The figure of ``motion`` (and ``demos``) to ``path``: its field is drawn from now on."""
        self._job, self._repro = (motion, Path(path), demos), None
        self._send(self._job)

    def add_reproductions(self, reproductions: Sequence[Any] | None) -> None:
        """The reproductions to draw (None: computed from the demos' starts, as :func:`learn.plots.plot_motion`
        does); the figure is finished from now on."""
        if self._job is None:
            raise RuntimeError("FigureProcess.add_reproductions before begin")
        self._repro = (reproductions,)
        self._send(self._repro)

    def result(self) -> Path:
        """The figure's path once it is written (drawn here if the process did not draw it)."""
        if self._job is None:
            raise RuntimeError("FigureProcess.result before begin")
        if self._repro is None:
            self.add_reproductions(None)
        if self._proc is not None:
            try:
                if self._conn.poll(WAIT_S):
                    ok, value = self._conn.recv()
                    if ok:
                        self._stop(drawn=True)
                        return value
            except (EOFError, OSError):        # the process died
                pass
            self._stop()
        from learn.plots import plot_motion

        motion, path, demos = self._job
        return plot_motion(motion, path, demos=demos, reproductions=self._repro[0])

    def _send(self, message: tuple) -> None:
        if self._proc is None:
            return
        try:
            self._conn.send(message)
        except Exception:                      # a pipe gone, or something that does not pickle
            self._stop()

    def _stop(self, drawn: bool = False) -> None:
        """Stop the process. Once it has sent the figure (``drawn``: the PNG is written and closed) it is ended
        at once: its interpreter's teardown, matplotlib's included, took 0.1–0.25 s that the command waited for."""
        if self._proc is None:
            return
        if drawn:
            self._proc.terminate()
        try:
            self._conn.send(None)
        except Exception:
            pass
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._conn.close()
        self._proc = None

    def __enter__(self) -> "FigureProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop()


def _serve(conn: Any) -> None:
    """The process: import matplotlib now (while the fit runs), draw the field of the job it is sent, then
    finish the figure with the reproductions it is sent next."""
    from learn.plots import MotionFigure

    try:
        job = conn.recv()
        if job is None:
            return
        motion, path, demos = job
        try:
            figure: MotionFigure | Exception = MotionFigure(motion, demos)
        except Exception as e:                 # reported once the reproductions come, as the parent waits then
            figure = e
        follow = conn.recv()
    except EOFError:
        return
    if follow is None:
        return
    try:
        if isinstance(figure, Exception):
            raise figure
        conn.send((True, figure.save(path, reproductions=follow[0])))
    except Exception as e:                     # drawn again in the parent, where the error shows as before
        conn.send((False, f"{type(e).__name__}: {e}"))
