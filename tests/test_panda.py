"""sim.world.panda: kinematics and dynamics agree with the simulation; the PyBullet pitfalls are handled."""

import jsonschema
import numpy as np
import pybullet as pb
import pytest

from sim.bus.messages import EE_FRAME, WORLD_FRAME, RobotState
from sim.world.panda import DOWN_ORIENTATION, DQ_MAX, Q_MAX, Q_MIN, READY_Q, TAU_MAX, orientation_error
from sim.world.scene import World


@pytest.fixture(scope="module")
def world():
    with World() as w:
        yield w


@pytest.fixture()
def panda(world):
    world.panda.reset_joints(READY_Q)
    return world.panda


def test_real_panda_limits_and_joint_names(panda):
    assert panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert TAU_MAX.tolist() == [87, 87, 87, 87, 12, 12, 12]
    assert np.all(Q_MIN < READY_Q) and np.all(READY_Q < Q_MAX)
    assert DQ_MAX.shape == (7,) and np.all(DQ_MAX > 2.0)


def test_jacobian_matches_finite_differences(panda):
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = READY_Q + rng.uniform(-0.3, 0.3, 7)
        panda.reset_joints(q)
        J = panda.jacobian(q)
        assert J.shape == (6, 7)
        for j in range(7):
            h = np.zeros(7)
            h[j] = 1e-3                       # central differences (link poses come in float32 precision)
            panda.reset_joints(q + h)
            x1, o1 = panda.ee_pose()
            panda.reset_joints(q - h)
            x0, o0 = panda.ee_pose()
            assert np.allclose((x1 - x0) / 2e-3, J[:3, j], atol=1e-4)
            assert np.allclose(orientation_error(o1, o0) / 2e-3, J[3:, j], atol=1e-4)


def test_velocity_is_jacobian_times_joint_velocity(panda):
    dq = np.array([0.2, -0.1, 0.3, 0.2, -0.4, 0.1, 0.5])
    panda.reset_joints(READY_Q, dq)
    r = panda.read()
    J = panda.jacobian(r.q)
    assert np.allclose(r.ee_linear_velocity, J[:3] @ dq, atol=1e-9)
    assert np.allclose(r.ee_angular_velocity, J[3:] @ dq, atol=1e-9)
    assert np.allclose(panda.ee_velocity()[0], r.ee_linear_velocity)


def test_mass_matrix_symmetric_positive_definite(panda):
    M = panda.mass_matrix(READY_Q)
    assert M.shape == (7, 7)
    assert np.allclose(M, M.T, atol=1e-9)
    assert np.linalg.eigvalsh(M).min() > 0


def test_gravity_torques_hold_the_arm_still(world, panda):
    q0 = READY_Q + 0.2
    panda.reset_joints(q0)
    for _ in range(1000):
        panda.apply_torques(panda.gravity_torques())
        world.step()
    q, dq = panda.joint_state()
    assert np.abs(q - q0).max() < 1e-4 and np.abs(dq).max() < 1e-3


def test_reset_to_ee_converges_with_zero_velocity(panda):
    for target in ([0.5, 0.0, 0.15], [0.35, -0.3, 0.4], [0.65, 0.25, 0.1]):
        q = panda.reset_to_ee(target)
        pos, orn = panda.ee_pose()
        assert np.linalg.norm(pos - target) < 1e-4
        assert np.linalg.norm(orientation_error(DOWN_ORIENTATION, orn)) < 1e-3
        assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
        assert np.abs(panda.joint_state()[1]).max() == 0.0
    with pytest.raises(ValueError, match="not reachable"):
        panda.reset_to_ee([2.0, 0.0, 0.3])
    with pytest.raises(ValueError, match="finite"):
        panda.reset_to_ee([np.nan, 0.0, 0.3])


def test_apply_torques_clips_and_rejects_bad_input(panda):
    applied = panda.apply_torques(np.array([500.0, -500, 0, 0, 50, -50, 0]))
    assert applied.tolist() == [87, -87, 0, 0, 12, -12, 0]
    with pytest.raises(ValueError, match="7 arm torques"):
        panda.apply_torques(np.zeros(9))
    with pytest.raises(ValueError, match="non-finite"):
        panda.apply_torques([np.nan] * 7)
    with pytest.raises(ValueError, match="finite 3-D force"):
        panda.apply_external_force([1.0, np.inf, 0.0])


def test_external_force_lasts_one_step(world, panda):
    def speed_after(every_step: bool) -> float:
        panda.reset_to_ee([0.5, 0.0, 0.3])
        for k in range(50):
            if every_step or k == 0:
                panda.apply_external_force([0.0, 20.0, 0.0])
            panda.apply_torques(panda.bias_torques())
            world.step()
        return float(panda.ee_velocity()[0][1])
    once, always = speed_after(False), speed_after(True)
    assert once > 0 and always > 10 * once


def test_state_message_validates_and_round_trips(world, panda):
    panda.reset_to_ee([0.5, 0.1, 0.2])
    s = panda.state(7)
    assert isinstance(s, RobotState) and s.seq == 7 and s.t == pytest.approx(world.t)
    assert len(s.q) == len(s.dq) == len(s.tau) == 7 == len(s.joint_names)
    jsonschema.validate(s.to_json(), RobotState.SCHEMA)
    back = RobotState.decode(s.encode())
    assert np.allclose(back.ee_position, [0.5, 0.1, 0.2], atol=1e-4)


def test_link_transforms_chain_to_the_end_effector(panda):
    panda.reset_joints(READY_Q + 0.1)
    tfs = panda.link_transforms()
    assert tfs[0][0] == WORLD_FRAME and tfs[-1][1] == EE_FRAME
    world_pose = {WORLD_FRAME: ([0.0, 0, 0], [0.0, 0, 0, 1])}
    for parent, child, t, r in tfs:            # parents come before children: compose down the tree
        assert len(t) == 3 and len(r) == 4 and abs(np.linalg.norm(r) - 1) < 1e-6
        world_pose[child] = pb.multiplyTransforms(*world_pose[parent], t, r)
    pos, orn = panda.ee_pose()
    assert np.allclose(world_pose[EE_FRAME][0], pos, atol=1e-6)
    assert np.linalg.norm(orientation_error(world_pose[EE_FRAME][1], orn)) < 1e-6


def test_fast_paths_give_the_same_numbers_as_the_plain_calls(panda, world):
    rng = np.random.default_rng(3)
    panda.reset_joints(READY_Q + rng.uniform(-0.2, 0.2, 7), rng.uniform(-0.3, 0.3, 7))
    r = panda.read()
    assert np.array_equal(panda.jacobian_at(r), panda.jacobian(r.q))
    assert np.array_equal(panda.mass_matrix_at(r), panda.mass_matrix(r.q))
    assert panda.state_of(r, 7, 1.25) == panda.state(7, 1.25)
    # numpy or list quaternions: the same scalar arithmetic
    a, b = rng.normal(size=4), rng.normal(size=4)
    assert np.array_equal(orientation_error(a / np.linalg.norm(a), b / np.linalg.norm(b)),
                          orientation_error(list(a / np.linalg.norm(a)), tuple(b / np.linalg.norm(b))))


def test_reapplied_torques_act_like_applied_ones():
    """Held torques re-sent with reapply_torques move the arm exactly as the full call every step."""
    with World() as a, World() as b:
        tau = a.panda.gravity_torques() + np.array([2.0, -1.0, 0.5, 1.0, 0.2, -0.2, 0.1])
        for k in range(50):
            a.panda.apply_torques(tau)
            b.panda.apply_torques(tau) if k == 0 else b.panda.reapply_torques()
            a.step()
            b.step()
        qa, qb = a.panda.joint_state()[0], b.panda.joint_state()[0]
        assert np.abs(qa - READY_Q).max() > 1e-4          # the torques did move the arm
        assert np.array_equal(qa, qb)
        assert np.array_equal(b.panda.last_torques, a.panda.last_torques)


def test_reapply_before_any_torques_is_an_error():
    with World() as w:
        with pytest.raises(RuntimeError, match="before any apply_torques"):
            w.panda.reapply_torques()


def test_direct_mode_skips_visual_meshes_only():
    """DIRECT loads no visual meshes (nothing renders there); dynamics and collision shapes are the URDF's."""
    with World() as w:
        p = w.panda
        files = [v[4].decode() for v in pb.getVisualShapeData(p.body, physicsClientId=w.client)]
        assert not any("/visual/" in f for f in files)      # PyBullet shows the collision meshes instead
        assert pb.getDynamicsInfo(p.body, 3, physicsClientId=w.client)[0] == pytest.approx(2.08)   # link mass
        assert len(pb.getCollisionShapeData(p.body, 3, physicsClientId=w.client)) >= 1
