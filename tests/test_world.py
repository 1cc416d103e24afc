"""sim.world.scene: own PyBullet clients, Z-up gravity at 1 kHz, a table at z = 0, visual-only markers and surface."""

import numpy as np
import pybullet as pb
import pytest

from sim.world.scene import World


def test_several_worlds_in_one_process_are_independent():
    with World() as a, World() as b:
        assert a.client != b.client
        b_before = b.panda.ee_pose()[0]
        a.panda.reset_to_ee([0.45, 0.2, 0.2])
        a.step(10)
        assert np.allclose(b.panda.ee_pose()[0], b_before)
        assert np.allclose(a.panda.ee_pose()[0], [0.45, 0.2, 0.2], atol=1e-3)
        assert a.t == pytest.approx(0.01) and b.t == 0.0


def test_physics_settings_time_and_gravity():
    with World(dt=1e-3) as w:
        params = pb.getPhysicsEngineParameters(physicsClientId=w.client)
        assert params["fixedTimeStep"] == pytest.approx(1e-3)
        assert params["gravityAccelerationZ"] == pytest.approx(-9.81)
        w.step(1500)
        assert w.t == pytest.approx(1.5, abs=1e-12) and w.steps == 1500
        # an unactuated arm falls under gravity once its motors are off: gravity acts along -z
        w.panda.apply_torques(np.zeros(7))
        z0 = w.panda.ee_pose()[0][2]
        for _ in range(200):
            w.panda.apply_torques(np.zeros(7))
            w.step()
        assert w.panda.ee_pose()[0][2] < z0 - 0.01


def test_table_top_is_at_z0_and_markers_surface_do_not_collide():
    with World() as w:
        hit = pb.rayTest([0.6, 0.3, 1.0], [0.6, 0.3, -0.5], physicsClientId=w.client)[0]
        assert hit[0] == w.table and hit[3][2] == pytest.approx(0.0, abs=1e-6)
        w.set_marker("target", [0.6, 0.3, 0.3])
        w.set_marker("target", [0.6, 0.3, 0.4])          # moves, no second body
        body = w._markers["target"]
        assert np.allclose(pb.getBasePositionAndOrientation(body, physicsClientId=w.client)[0], [0.6, 0.3, 0.4])
        surf = w.add_surface([0.6, 0.3, 0.2], np.eye(3), lambda u, v: -(u ** 2 + v ** 2), half_size=0.1)
        assert surf >= 0
        hit = pb.rayTest([0.6, 0.3, 1.0], [0.6, 0.3, -0.5], physicsClientId=w.client)[0]
        assert hit[0] == w.table                           # the ray passes marker and surface: visual only
        w.draw_path(np.zeros((5, 3)))                      # a no-op without GUI, must not fail


def test_close_and_context_manager():
    w = World()
    client = w.client
    w.close()
    assert pb.getConnectionInfo(physicsClientId=client)["isConnected"] == 0
    w.close()                                              # twice is fine
    with World() as w2:
        c2 = w2.client
    assert pb.getConnectionInfo(physicsClientId=c2)["isConnected"] == 0


def test_bad_time_step():
    with pytest.raises(ValueError, match="time step"):
        World(dt=0.0)


def test_gui_without_a_display_is_a_clear_error_not_an_exit(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        World(gui=True)
