"""sim.world.tasks: every task declares a consistent frame, plane and target; its reference paths fit the workspace."""

import numpy as np
import pytest

from sim.world.scene import World
from sim.world.tasks import TASKS, get_task, kidney, lasa_names, massage_surface

NAMES = ["reach", "massage", "wipe", "lasa:Angle", "lasa:Sine", "lasa:Multi_Models_1"]


@pytest.mark.parametrize("name", NAMES)
def test_frame_plane_and_target_are_consistent(name):
    t = get_task(name)
    assert t.name == name and t.kind in ("discrete", "periodic")
    assert t.origin.shape == (3,) and t.axes.shape == (3, t.dim) and t.dim in (2, 3)
    assert np.allclose(t.axes.T @ t.axes, np.eye(t.dim), atol=1e-12)            # orthonormal
    assert np.allclose(t.to_world(t.to_task(t.target)), t.target, atol=1e-12)    # target in the frame's span
    assert np.allclose(t.plane_axes.T @ t.plane_axes, np.eye(2), atol=1e-12)
    assert isinstance(t.plane, str) and t.plane
    assert abs(np.linalg.norm(t.orientation) - 1) < 1e-9
    meta = t.metadata()
    assert meta["kind"] == t.kind and np.allclose(meta["axes"], t.axes) and meta["dim"] == t.dim


@pytest.mark.parametrize("name", NAMES)
def test_paths_are_seeded_and_in_the_task_space(name):
    t = get_task(name)
    a = t.demo_paths(4, np.random.default_rng(1))
    b = t.demo_paths(4, np.random.default_rng(1))
    assert len(a) == 4
    for (ts, x), (ts2, x2) in zip(a, b):
        assert np.array_equal(x, x2) and np.array_equal(ts, ts2)
        assert x.ndim == 2 and x.shape[1] == 3 and len(ts) == len(x) and np.all(np.diff(ts) >= 0)
        assert np.all(np.isfinite(x)) and ts[-1] > 0.5
        if t.dim == 2 and name != "wipe":        # drawn in the plane (wipe demos start above it)
            off = (x - t.origin) - t.to_world(t.to_task(x)) + t.origin
            assert np.abs(off).max() < 1e-9
        if t.kind == "discrete":
            assert np.linalg.norm(x[-1] - t.target) < 1e-3
    with pytest.raises(ValueError, match="demos"):
        t.demo_paths(0, np.random.default_rng(0))


def test_reach_starts_vary_in_3d():
    starts = get_task("reach").start_poses(10, np.random.default_rng(0))
    assert np.all(starts.std(axis=0) > 0.02)
    d = np.linalg.norm(starts - get_task("reach").target, axis=1)
    assert np.all(d >= 0.15) and np.all(d <= 0.3)


def test_lasa_paths_are_the_lasa_demos_scaled_onto_the_table():
    t = get_task("lasa:Angle")
    paths = t.demo_paths(7, np.random.default_rng(0))
    pts = np.vstack([x for _, x in paths])
    span = pts.max(axis=0) - pts.min(axis=0)
    assert max(span[:2]) == pytest.approx(0.30, abs=1e-6) and span[2] < 1e-12
    assert len({len(x) for _, x in paths}) == 1 and len(paths[0][1]) == 1000
    assert len(lasa_names()) == 30 and "Multi_Models_4" in lasa_names()
    # lasa_scale converts back to the data set's units
    z = (paths[0][1] - t.origin)[:, :2] / t.extra["lasa_scale"] + t.extra["lasa_centre"]
    assert np.linalg.norm(z[-1]) < 1.0                       # LASA demos end at (0, 0)


def test_periodic_paths_start_off_the_loop_then_follow_it_three_times():
    for name, curve in (("massage", None), ("wipe", kidney)):
        t = get_task(name)
        phi = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
        if name == "massage":
            uv = np.column_stack([0.08 * np.cos(phi), 0.05 * np.sin(phi)])
            loop = t.origin + np.column_stack([uv, massage_surface(uv[:, 0], uv[:, 1])])
        else:
            loop = t.origin + np.column_stack([curve(phi), np.zeros_like(phi)])
        for ts, x in t.demo_paths(5, np.random.default_rng(2)):
            dist = np.linalg.norm(x[:, None, ::1][::10] - loop[None, ::4], axis=2).min(axis=1)
            assert dist[0] > 0.01                           # starts off the loop
            assert dist[len(dist) // 3:].max() < 1e-3       # then on it
            # three rounds counter-clockwise seen from above
            rel = x[:, :2] - t.origin[:2]
            turns = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
            assert (turns[-1] - turns[0]) / (2 * np.pi) == pytest.approx(3.0, abs=0.05)


def test_wipe_loop_is_not_convex():
    xy = kidney(np.linspace(0, 2 * np.pi, 2000, endpoint=False))
    d1 = np.gradient(xy, axis=0)
    d2 = np.gradient(d1, axis=0)
    curvature = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    assert (curvature < 0).any() and (curvature > 0).mean() > 0.8


def test_every_start_and_target_is_reachable_pointing_down():
    with World() as w:
        for name in ["reach", "massage", "wipe", "lasa:Angle", "lasa:Snake"]:
            t = get_task(name)
            for _, x in t.demo_paths(3, np.random.default_rng(4)):
                for point in (x[0], x[len(x) // 2], t.target):
                    w.panda.reset_to_ee(point, t.orientation)      # raises when unreachable


def test_every_lasa_shape_fits_the_workspace():
    with World() as w:
        for shape in lasa_names():
            t = get_task(f"lasa:{shape}")
            paths = t.demo_paths(7, np.random.default_rng(0))
            assert len(paths) == 7
            for _, x in paths:
                w.panda.reset_to_ee(x[0], t.orientation)
            w.panda.reset_to_ee(t.target, t.orientation)


def test_unknown_task_lists_the_valid_names():
    with pytest.raises(ValueError) as e:
        get_task("dance")
    msg = str(e.value)
    assert "\n" not in msg and all(n in msg for n in TASKS) and "lasa:<Shape>" in msg and "Angle" in msg
    with pytest.raises(ValueError, match="unknown LASA shape 'Circle'.*Angle"):
        get_task("lasa:Circle")
