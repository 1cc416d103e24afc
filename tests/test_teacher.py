"""sim.world.teacher: a human-like, seeded virtual hand that guides the arm in teaching mode."""

import numpy as np
import pytest

from sim.world.control import TeachingController
from sim.world.scene import World
from sim.world.tasks import get_task
from sim.world.teacher import Teacher


def _line(n=200):
    return np.linspace([0.4, -0.1, 0.2], [0.6, 0.1, 0.2], n)


def test_point_to_point_speed_is_bell_shaped_and_ends_on_the_last_point():
    t = Teacher(_line(), 2.0, np.random.default_rng(0), variability=False)
    assert t.duration == pytest.approx(2.0 + t.settle)
    ts = np.linspace(0, t.motion_time, 201)
    speed = np.array([np.linalg.norm(t.reference_state(x)[1]) for x in ts])
    assert speed[0] < 1e-6 and speed[-1] < 1e-6
    assert abs(ts[speed.argmax()] - t.motion_time / 2) < 0.05       # peak in the middle
    assert np.all(np.diff(speed[:100]) >= -1e-9) and np.all(np.diff(speed[101:]) <= 1e-9)
    assert np.allclose(t.reference(t.duration), _line()[-1], atol=1e-9)
    assert np.allclose(t.start, _line()[0])


def test_periodic_ramps_up_to_a_steady_speed():
    phi = np.linspace(0, 6 * np.pi, 3000)
    loop = np.column_stack([0.5 + 0.08 * np.cos(phi), 0.08 * np.sin(phi), np.full_like(phi, 0.2)])
    t = Teacher(loop, 9.0, np.random.default_rng(0), periodic=True, variability=False)
    assert t.settle == 0.0
    assert np.linalg.norm(t.reference_state(0.0)[1]) < 1e-6
    steady = [np.linalg.norm(t.reference_state(x)[1]) for x in np.linspace(1.0, 8.9, 50)]
    assert np.std(steady) / np.mean(steady) < 0.01
    assert np.linalg.norm(t.reference(t.duration) - loop[-1]) < 1e-3


def test_variability_is_seeded_and_human_sized():
    path = _line()
    a = Teacher(path, 2.0, np.random.default_rng(5))
    b = Teacher(path, 2.0, np.random.default_rng(5))
    c = Teacher(path, 2.0, np.random.default_rng(6))
    ts = np.linspace(0, 2.5, 50)
    ra, rb, rc = (np.array([x.reference(s) for s in ts]) for x in (a, b, c))
    assert np.array_equal(ra, rb) and a.duration == b.duration
    assert not np.allclose(ra, rc)
    times = [Teacher(path, 2.0, np.random.default_rng(s)).motion_time for s in range(40)]
    assert 2.0 / 1.15 - 1e-9 <= min(times) and max(times) <= 2.0 / 0.85 + 1e-9 and np.std(times) > 0.05
    starts = np.array([Teacher(path, 2.0, np.random.default_rng(s)).start for s in range(40)])
    spread = np.linalg.norm(starts - path[0], axis=1)
    assert 0.002 < spread.mean() < 0.03 and np.allclose(starts[:, 2], path[0, 2])   # in the plane
    # lateral deviation of a few mm in the middle, exactly on the target at the end
    plain = Teacher(path, 2.0, np.random.default_rng(5), variability=False)
    mid = [np.linalg.norm(a.reference(s * a.motion_time) - plain.reference(s * plain.motion_time))
           for s in np.linspace(0.45, 0.55, 5)]
    assert max(mid) < 0.01
    assert np.allclose(a.reference(a.duration), path[-1], atol=1e-9)


def test_tremor_is_small_and_between_8_and_12_hz():
    t = Teacher(_line(), 2.0, np.random.default_rng(3))
    ts = np.arange(0.3, 1.8, 1e-3)
    # the hand pressing on an arm that follows its reference exactly: only the tremor is left
    f = np.array([t.force(s, *t.reference_state(s)) for s in ts])
    amp = np.linalg.norm(f, axis=1).max()
    assert 0.1 < amp < 1.0
    spectrum = np.abs(np.fft.rfft(f - f.mean(axis=0), axis=0)).sum(axis=1)
    peak = np.fft.rfftfreq(len(ts), 1e-3)[spectrum.argmax()]
    assert 8.0 <= peak <= 12.0


def test_bad_paths():
    with pytest.raises(ValueError, match="finite positions"):
        Teacher(np.zeros((1, 3)), 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="zero length"):
        Teacher(np.zeros((5, 3)), 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="duration"):
        Teacher(_line(), 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="finite positions"):
        Teacher(np.full((5, 3), np.nan), 1.0, np.random.default_rng(0))


def test_teacher_guides_the_arm_along_a_lasa_path():
    task = get_task("lasa:Angle")
    rng = np.random.default_rng(0)
    ts, path = task.demo_paths(1, rng)[0]
    teacher = Teacher((ts, path), ts[-1], rng, plane_axes=task.plane_axes)
    with World() as w:
        p = w.panda
        p.reset_to_ee(teacher.start, task.orientation)
        c = TeachingController(p)
        c.reset()
        xs, forces = [], []
        while not teacher.done(w.t):
            r = p.read()
            f = teacher.force(w.t, r.ee_position, r.ee_linear_velocity)
            p.apply_external_force(f, r.ee_position)
            p.apply_torques(c.torques(r))
            w.step()
            xs.append(r.ee_position)
            forces.append(f)
    xs = np.array(xs)
    assert np.linalg.norm(xs[-1] - task.target) < 0.002                      # ends on the target
    # the arm drew the shape: every point of the LASA path is close to the recorded motion
    d = np.linalg.norm(path[::20, None, :] - xs[None, ::5, :], axis=2).min(axis=1)
    assert d.max() < 0.015 and d.mean() < 0.006
    assert np.abs((xs - task.origin) @ [0, 0, 1]).max() < 0.01               # stayed on the table plane
    assert np.linalg.norm(forces, axis=1).max() < 30.0                        # a gentle hand
