"""sim.world.control: teaching mode yields and holds; the impedance controller tracks velocity, holds, respects limits."""

import numpy as np
import pytest

from sim.world.control import CartesianImpedanceController, TeachingController, respect_joint_limits
from sim.world.panda import READY_Q, orientation_error
from sim.world.scene import World

START = [0.45, -0.05, 0.25]


@pytest.fixture(scope="module")
def world():
    with World() as w:
        yield w


def _run(world, controller_torques, steps, force=None, record=None):
    p = world.panda
    for _ in range(steps):
        r = p.read()
        if force is not None:
            p.apply_external_force(force, r.ee_position)
        tau = p.apply_torques(controller_torques(r))
        if record is not None:
            record.append((r, tau))
        world.step()


def test_teaching_mode_holds_still_without_force(world):
    p = world.panda
    p.reset_to_ee(START)
    c = TeachingController(p)
    c.reset()
    x0 = p.ee_pose()[0]
    _run(world, c.torques, 3000)
    assert np.linalg.norm(p.ee_pose()[0] - x0) < 5e-4          # < 0.5 mm in 3 s
    assert np.linalg.norm(p.ee_velocity()[0]) < 1e-3


def test_teaching_mode_yields_along_a_constant_force(world):
    p = world.panda
    for direction in ([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]):
        p.reset_to_ee(START)
        c = TeachingController(p)
        c.reset()
        x0, o0 = p.ee_pose()
        f = 4.0 * np.array(direction)
        _run(world, c.torques, 600, force=f)
        d = p.ee_pose()[0] - x0
        assert d @ f / 4.0 > 0.03                                  # moved more than 3 cm along the force
        assert d @ f / 4.0 > 0.9 * np.linalg.norm(d)               # and mostly along it
        # orientation kept by the weak rotational spring
        assert np.degrees(np.linalg.norm(orientation_error(o0, p.ee_pose()[1]))) < 5.0
        # let go: it comes to rest
        _run(world, c.torques, 1500)
        assert np.linalg.norm(p.ee_velocity()[0]) < 5e-3


def _impedance(world, start=START, **kw):
    p = world.panda
    p.reset_to_ee(start)
    c = CartesianImpedanceController(p, **kw)
    c.reset()
    return p, c


def test_impedance_tracks_a_velocity_command(world):
    p, c = _impedance(world)
    v = np.array([0.10, 0.08, -0.05])
    log = []
    _run(world, lambda r: c.torques(v, world.dt, reading=r), 1200, record=log)
    vel = np.array([r.ee_linear_velocity for r, _ in log[300:]])     # after a 0.3 s transient
    assert np.linalg.norm(vel.mean(axis=0) - v) < 0.005               # mean error < 5 mm/s
    assert np.sqrt(((vel - v) ** 2).sum(axis=1).mean()) < 0.02
    travelled = log[-1][0].ee_position - log[0][0].ee_position
    assert np.linalg.norm(travelled - v * 1.2) < 0.02
    ang = np.array([r.ee_angular_velocity for r, _ in log])
    assert np.abs(ang).max() < 0.3                                     # orientation held


def test_impedance_holds_on_zero_command_and_after_motion(world):
    p, c = _impedance(world)
    x0 = p.ee_pose()[0]
    _run(world, lambda r: c.hold(world.dt, r), 1000)
    assert np.linalg.norm(p.ee_pose()[0] - x0) < 1e-3
    _run(world, lambda r: c.torques([0.0, 0.15, 0.0], world.dt, reading=r), 500)
    x1 = p.ee_pose()[0]
    _run(world, lambda r: c.hold(world.dt, r), 1000)
    assert np.linalg.norm(p.ee_pose()[0] - x1) < 0.01                # stops within 1 cm of where it was
    x2 = p.ee_pose()[0]
    _run(world, lambda r: c.hold(world.dt, r), 500)
    assert np.linalg.norm(p.ee_pose()[0] - x2) < 2e-3                # and stays there


def test_impedance_tracks_angular_velocity(world):
    p, c = _impedance(world)
    o0 = p.ee_pose()[1]
    w = np.array([0.0, 0.0, 0.5])
    _run(world, lambda r: c.torques(np.zeros(3), world.dt, w, r), 1000)
    turned = orientation_error(p.ee_pose()[1], o0)
    assert turned[2] == pytest.approx(0.5, abs=0.05) and np.abs(turned[:2]).max() < 0.05


def test_impedance_respects_limits_and_bounds_commands(world):
    p, c = _impedance(world, max_speed=0.5)
    log = []
    # far too fast, towards the edge of the workspace: joints must stay inside every limit
    _run(world, lambda r: c.torques([3.0, 2.0, -3.0], world.dt, reading=r), 2000, record=log)
    q = np.array([r.q for r, _ in log])
    dq = np.array([r.dq for r, _ in log])
    tau = np.array([t for _, t in log])
    assert np.all(q >= p.q_min) and np.all(q <= p.q_max)
    assert np.all(np.abs(dq) <= p.dq_max)
    assert np.all(np.abs(tau) <= p.tau_max + 1e-9)
    speed = np.linalg.norm([r.ee_linear_velocity for r, _ in log], axis=1)
    assert speed.max() < 0.5 * 1.3                                     # commanded speed bounded
    # a non-finite command is treated as zero
    p, c = _impedance(world)
    x0 = p.ee_pose()[0]
    _run(world, lambda r: c.torques([np.nan, 0.0, 0.0], world.dt, reading=r), 300)
    assert np.linalg.norm(p.ee_pose()[0] - x0) < 1e-3


def test_joint_limit_guard_pushes_back_and_brakes(world):
    p = world.panda
    q = READY_Q.copy()
    q[3] = p.q_max[3] - 0.02                   # inside the margin of joint 4's upper limit
    tau = respect_joint_limits(p, q, np.zeros(7), np.zeros(7))
    assert tau[3] < -5.0 and np.count_nonzero(tau) == 1
    dq = np.zeros(7)
    dq[0] = 0.95 * p.dq_max[0]
    tau = respect_joint_limits(p, READY_Q, dq, np.zeros(7))
    assert tau[0] < 0
    assert np.all(np.abs(respect_joint_limits(p, READY_Q, np.zeros(7), np.full(7, 1e3))) <= p.tau_max)


def test_diagonal_damping_design_equals_the_general_one():
    from sim.world.control import critical_damping, diagonal_critical_damping
    rng = np.random.default_rng(2)
    for n in (3, 6, 6, 3, 6):
        A = rng.normal(size=(n, n))
        lam = A @ A.T + 0.05 * np.eye(n)
        k = rng.uniform(1.0, 1000.0, n)
        np.testing.assert_allclose(diagonal_critical_damping(k, lam, 0.7), critical_damping(np.diag(k), lam, 0.7),
                                   rtol=1e-9, atol=1e-9 * np.abs(critical_damping(np.diag(k), lam, 0.7)).max())
    with pytest.raises(np.linalg.LinAlgError):
        diagonal_critical_damping(np.ones(3), -np.eye(3))
