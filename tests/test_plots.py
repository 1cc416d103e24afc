"""learn.plots: the field's arrowheads, one per streamline, point along the flow."""

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from learn.plots import _arrowheads


def _streamlines(U, W):
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    g = np.linspace(-1.0, 1.0, 30)
    X, Y = np.meshgrid(g, g)
    u, w = U(X, Y), W(X, Y)
    stream = ax.streamplot(g, g, u, w, color=np.hypot(u, w), density=1.0, num_arrows=0)
    return ax, stream.lines


def _heads(ax):
    (heads,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    return np.array([p.vertices[:3] for p in heads.get_paths()]), heads


def test_one_head_per_streamline_pointing_downstream():
    """A rotation about the origin (x' = −y, y' = x): every head's tip lies on its streamline and points
    counter-clockwise, and there are as many heads as streamlines."""
    ax, lines = _streamlines(lambda x, y: -y, lambda x, y: x)
    segs = np.asarray(lines.get_segments())
    breaks = 1 + int(np.any(segs[1:, 0] != segs[:-1, 1], axis=1).sum())
    _arrowheads(ax, lines, 0.05)
    tri, heads = _heads(ax)
    assert len(tri) == breaks > 10
    tip, base = tri[:, 0], 0.5 * (tri[:, 1] + tri[:, 2])
    direction = tip - base
    counter_clockwise = tip[:, 0] * direction[:, 1] - tip[:, 1] * direction[:, 0]
    assert np.all(counter_clockwise > 0)
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 0.05, rtol=1e-9)
    on_a_line = np.min(np.linalg.norm(tip[:, None] - segs[None, :, 1], axis=2), axis=1)
    assert on_a_line.max() < 1e-12
    # coloured as the line is where the head sits (its last segment's start): here by speed, the radius
    np.testing.assert_allclose(heads.get_array(), np.linalg.norm(tip, axis=1), atol=0.03)


def test_a_field_with_no_streamlines_draws_no_heads():
    ax, lines = _streamlines(lambda x, y: 0 * x, lambda x, y: 0 * y)
    _arrowheads(ax, lines, 0.05)
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]


def test_a_long_title_is_wrapped_inside_the_figure(tmp_path, reach_model):
    """A recording's name, plane and slice note make a title wider than the figure: it is wrapped, not cut."""
    from learn.plots import MotionFigure

    _, motion = reach_model
    title = "reach [3-D workspace (no plane)] recorded by a person at the keyboard, episode set 7 of 12"
    figure = MotionFigure(motion, None, title=title)
    figure.save(tmp_path / "long.png")
    text = figure._ax.title
    assert "\n" in text.get_text()
    box = text.get_window_extent(figure._fig.canvas.get_renderer())
    width = figure._fig.bbox.width
    assert 0 <= box.x0 and box.x1 <= width
