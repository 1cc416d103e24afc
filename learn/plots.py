"""The paper's figure for a learned motion (``MODEL.png``).

Streamlines of the learned field on a dark background coloured by speed, the demonstrations as white
dotted lines, the reproductions from the demos' starts as solid red lines, the target marked
(periodic: the learned limit cycle in yellow instead of a target). Drawn in the task frame — for a
recording that is the workspace plane the task declares (e.g. the table), in its units. For a task
dimension above 2 the figure is the plane of the first two task axes (the field is sliced through
the target). No pyplot: a Figure with the Agg canvas, so nothing global is touched.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from learn.demos import Demos
from learn.motion import LearnedMotion
from learn.rollout import reproduce_all, task_velocity

GRID = 60
ARROW = 0.014       # arrowhead length, a share of the view's side
TITLE_WIDTH = 64    # characters of the title's lines (10 pt on the 6-inch figure)


def _arrowheads(ax: Axes, lines: LineCollection, length: float) -> None:
    """One arrowhead halfway along each streamline (by arc length), coloured as the line is there.

    ``lines`` is ``streamplot``'s collection of a speed-coloured field: each streamline's segments follow one
    another in the flow's direction, so a streamline ends where a segment does not start at the last one's end.
    Drawn as one collection of triangles: streamplot's own arrows, a FancyArrowPatch each whose ends are
    shrunk by bisecting its path at every draw, took 0.2 s of the figure's 0.5 s."""
    segs = np.asarray(lines.get_segments(), dtype=np.float64).reshape(-1, 2, 2)
    if not len(segs):
        return
    step = segs[:, 1] - segs[:, 0]
    seglen = np.hypot(step[:, 0], step[:, 1])
    first = np.flatnonzero(np.r_[True, np.any(segs[1:, 0] != segs[:-1, 1], axis=1)])
    cum = np.cumsum(seglen)
    before = np.r_[0.0, cum][first]                         # arc length before each streamline
    total = np.add.reduceat(seglen, first)
    mid = np.minimum(np.searchsorted(cum, before + 0.5 * total), len(segs) - 1)
    keep = seglen[mid] > 0
    mid = mid[keep]
    d = step[mid] / seglen[mid, None]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    tip = segs[mid, 1]
    base = tip - length * d
    heads = np.stack([tip, base + 0.45 * length * normal, base - 0.45 * length * normal], axis=1)
    colours = lines.get_array()
    ax.add_collection(PolyCollection(heads, array=None if colours is None else np.asarray(colours)[mid],
                                     cmap=lines.get_cmap(), norm=lines.norm, edgecolors="none",
                                     zorder=lines.get_zorder()), autolim=False)


def _view_box(motion: LearnedMotion, demos: Demos | None) -> tuple[np.ndarray, np.ndarray]:
    if demos is not None:
        allx = np.concatenate(demos.x)
        lo, hi = allx.min(axis=0), allx.max(axis=0)
    else:
        data = motion.metadata.get("data") or {}
        lo = np.asarray(data.get("bbox_lo", motion.target_task - motion.scale), float)
        hi = np.asarray(data.get("bbox_hi", motion.target_task + motion.scale), float)
    lo, hi = lo[:2], hi[:2]
    side = max(float((hi - lo).max()), 1e-9)
    mid = 0.5 * (lo + hi)
    half = 0.5 * np.maximum(hi - lo, 0.35 * side) * 1.25
    return mid - half, mid + half


def plot_motion(motion: LearnedMotion, path: str | Path, demos: Demos | None = None,
                title: str | None = None, reproductions: Sequence[np.ndarray] | None = None) -> Path:
    """Draw ``motion`` (and ``demos`` if given) to ``path`` (PNG). Returns the path."""
    return MotionFigure(motion, demos, title).save(path, reproductions)


class MotionFigure:
    """:func:`plot_motion` in two halves: the field's streamlines and the demos when made (most of the cost),
    the reproductions and the rest in :meth:`save`, so that a process can draw the field while the
    reproductions are still being computed elsewhere. Either way the PNG is the same."""

    def __init__(self, motion: LearnedMotion, demos: Demos | None = None, title: str | None = None):
        self.motion, self.demos, self.title = motion, demos, title
        self._f = f = task_velocity(motion)
        self._lo, self._hi = lo, hi = _view_box(motion, demos)
        gx, gy = np.linspace(lo[0], hi[0], GRID), np.linspace(lo[1], hi[1], GRID)
        X, Y = np.meshgrid(gx, gy)
        P = np.tile(np.asarray(motion.target_task, dtype=np.float64), (X.size, 1))
        P[:, 0], P[:, 1] = X.ravel(), Y.ravel()
        with np.errstate(all="ignore"):
            V = f(P)
        U, W = V[:, 0].reshape(X.shape), V[:, 1].reshape(X.shape)
        speed = np.hypot(U, W)

        self._fig = fig = Figure(figsize=(6.0, 5.2), dpi=90, facecolor="black")
        FigureCanvasAgg(fig)
        self._ax = ax = fig.add_subplot(1, 1, 1, facecolor="black")
        stream = ax.streamplot(gx, gy, U, W, color=np.log1p(speed / max(float(np.nanmax(speed)), 1e-300) * 20),
                               cmap="cividis", density=1.1, linewidth=0.7, num_arrows=0)
        _arrowheads(ax, stream.lines, ARROW * float((hi - lo).max()))
        for i, x in enumerate(demos.x if demos is not None else []):
            ax.plot(x[:, 0], x[:, 1], ":", color="white", lw=1.6, label="demonstrations" if i == 0 else None)

    def save(self, path: str | Path, reproductions: Sequence[np.ndarray] | None = None) -> Path:
        """Add ``reproductions`` (None: computed here from the demos' starts) and the labels; write the PNG."""
        motion, demos, ax, fig, (lo, hi) = self.motion, self.demos, self._ax, self._fig, (self._lo, self._hi)
        k = motion.field.dim
        if demos is not None and reproductions is None:
            if motion.kind == "discrete":
                ts = demos.t
            else:  # periodic: twice each demo's duration, to show it settling on the cycle
                ts = [np.linspace(t[0], t[0] + 2 * (t[-1] - t[0]), 2 * len(t)) for t in demos.t]
            with np.errstate(all="ignore"):
                reproductions = reproduce_all(self._f, ts, [x[0] for x in demos.x])
        for i, xh in enumerate(reproductions or []):
            ax.plot(xh[:, 0], xh[:, 1], "-", color="red", lw=1.4, label="reproductions" if i == 0 else None)
        if motion.kind == "discrete":
            ax.plot([motion.target_task[0]], [motion.target_task[1]], "o", color="white", ms=6, mec="black",
                    label="target")
        else:
            from learn.fitting import learned_cycle
            cycle, _ = learned_cycle(motion)
            c = np.vstack([cycle, cycle[:1]])
            ax.plot(c[:, 0], c[:, 1], "-", color="yellow", lw=2.0, label="learned cycle")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        units = motion.metadata.get("units") or ""
        frame = " (task frame)" if motion.frame is not None else ""
        slice_note = f", slice through the target of a {k}-D field" if k > 2 else ""
        ax.set_xlabel(f"x1 [{units}]{frame}", color="white")
        ax.set_ylabel(f"x2 [{units}]", color="white")
        ax.tick_params(colors="white")
        for s in ax.spines.values():
            s.set_color("gray")
        name = self.title or str(motion.metadata.get("task") or motion.metadata.get("source") or "")
        plane = (demos.meta.get("plane") if demos is not None else None) or \
            (motion.metadata.get("demos_meta") or {}).get("plane")
        if plane:
            name += f" [{plane}]"
        # wrapped: a recording's task, plane and slice note run past the figure's width on one line
        ax.set_title(textwrap.fill(f"{name} — {motion.kind}{slice_note}", TITLE_WIDTH), color="white", fontsize=10)
        # the legend in a row under the plot: loc="best" searched every streamline for a free spot (0.6 s
        # of a 4 s `learn fit`) and still covered the field
        leg = fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=7, facecolor="black",
                         edgecolor="gray")
        for t in leg.get_texts():
            t.set_color("white")
        fig.tight_layout(rect=(0.0, 0.05, 1.0, 1.0))
        path = Path(path)
        fig.savefig(path, facecolor="black")
        return path


__all__ = ["MotionFigure", "plot_motion"]
