"""The Franka Panda in PyBullet: state, kinematics, dynamics and torque actuation in one place.

Every PyBullet pitfall of the arm is handled here so that controllers never meet them
(DESIGN §5, measured on this machine):

* ``calculateJacobian`` / ``calculateMassMatrix`` / ``calculateInverseDynamics`` segfault when given
  numpy arrays: this module converts to plain ``float`` lists before every call.
* They want *all 9* movable joints (7 arm + 2 fingers); we pass all 9 and return the 7-joint arm
  blocks (the fingers do not move the end effector, their Jacobian columns are zero).
* The URDF's default velocity motors fight torque control: they are disabled once, on the first
  :meth:`Panda.apply_torques`.
* ``applyExternalForce`` lasts one simulation step: :meth:`Panda.apply_external_force` must be
  called every step the force should act.
* The end effector is link 11, ``panda_grasptarget`` (between the finger tips).
* In DIRECT mode the URDF is loaded without its visual meshes: nothing renders there (an offscreen
  ``getCameraImage`` would show the collision meshes), and parsing them is 90 % of the load time
  (0.2 s of 0.22 s); dynamics and collision shapes are the same.

Speed (the per-step path of a 1 kHz loop): :meth:`Panda.read` makes two PyBullet queries and
:meth:`Panda.reapply_torques` re-sends the last command without re-validating it; the dynamics
calls take the 9-joint lists a reading already holds (``*_at(reading)``), never re-querying.

The fingers are not part of the arm's control: a PyBullet position motor holds them at a fixed
opening, so controllers only ever deal with the 7 arm joints.

Limits are those of the real Panda (Franka's datasheet); PyBullet also enforces the URDF's own.
The URDF's link inertias are placeholders (0.1 kg·m² per link, loaded as they are): the simulated
wrist is heavier than a real Panda's (task-space rotational inertia ~0.6–1 kg·m²). The controllers
design their damping from the task-space inertia, so they stay well damped with either model.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import pybullet as pb
import pybullet_data

from sim.bus.messages import WORLD_FRAME, RobotState

URDF = "franka_panda/panda.urdf"
EE_LINK = 11                          # panda_grasptarget
ARM_JOINTS = (0, 1, 2, 3, 4, 5, 6)     # PyBullet joint indices of the 7 revolute arm joints
FINGER_JOINTS = (9, 10)
MOVABLE_JOINTS = ARM_JOINTS + FINGER_JOINTS
ARM_LIST = list(ARM_JOINTS)
N_ARM = 7
_ZERO3, _ZEROS7, _ZEROS9 = [0.0] * 3, [0.0] * 7, [0.0] * 9     # read-only arguments of PyBullet calls
SHOULDER_LINK = 1                     # link whose frame origin lies on joint 2's axis (z = 0.333 m)
WRIST_LINK = 4                        # link whose frame origin is joint 5's (the wrist)
# the elbow: upper arm (joint 2 -> 4) and forearm (joint 4 -> 5) lengths (m) and the joint-4 angle at
# which they are collinear (rad): the arm fully stretched, a singularity (Franka's kinematics)
ELBOW_UPPER = math.hypot(0.316, 0.0825)
ELBOW_LOWER = math.hypot(0.384, 0.0825)
ELBOW_STRAIGHT = -(math.atan2(0.0825, 0.316) + math.atan2(0.0825, 0.384))

# Real Panda limits (Franka datasheet): rad, rad/s, N·m.
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
DQ_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
TAU_MAX_LIST = TAU_MAX.tolist()
FINGER_OPENING = 0.02                 # m per finger, held fixed
FINGER_FORCE_MAX = 20.0               # N

# The "ready" posture of Franka's examples: elbow up, gripper pointing down.
READY_Q = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
# Gripper pointing down (tool z axis = world -z), fingers along world y.
DOWN_ORIENTATION = np.array(pb.getQuaternionFromEuler([np.pi, 0.0, 0.0]))


def _floats(v: Sequence[float]) -> list[float]:
    """Plain Python floats: PyBullet's dynamics calls crash on numpy input."""
    if isinstance(v, np.ndarray):
        v = v.tolist()           # iterating an array makes numpy scalars, 5x slower to convert
    return [float(x) for x in v]


class PandaReading:
    """One read of the arm (7 arm joints only) and its end effector, world frame.

    Two views of the same numbers: numpy arrays (``q``, ``dq``, ``ee_*``, each made when first asked for) for
    code that computes with them, and the plain floats PyBullet gave (``q9``, ``dq9``: all 9 movable joints;
    ``xyz``, ``quat``, ``vel``, ``omega``: tuples) for a control tick, where numpy's per-call overhead on
    3-vectors costs more than the arithmetic.
    """

    __slots__ = ("_qdq", "q9", "dq9", "xyz", "quat", "vel", "omega")

    def __init__(self, q9: list[float], dq9: list[float], link: tuple):
        self._qdq: np.ndarray | None = None
        self.q9, self.dq9 = q9, dq9
        self.xyz, self.quat, self.vel, self.omega = link[4], link[5], link[6], link[7]

    @property
    def qdq(self) -> np.ndarray:
        """(2, 7): q and dq of the arm, one array (rad, rad/s); made when first asked for (a control tick far
        from the joint limits never does)."""
        if self._qdq is None:
            self._qdq = np.array((self.q9[:N_ARM], self.dq9[:N_ARM]))
        return self._qdq

    @property
    def q(self) -> np.ndarray:
        return self.qdq[0]

    @property
    def dq(self) -> np.ndarray:
        return self.qdq[1]

    @property
    def ee_position(self) -> np.ndarray:            # (3,) m
        return np.array(self.xyz)

    @property
    def ee_orientation(self) -> np.ndarray:         # (4,) quaternion x, y, z, w
        return np.array(self.quat)

    @property
    def ee_linear_velocity(self) -> np.ndarray:     # (3,) m/s
        return np.array(self.vel)

    @property
    def ee_angular_velocity(self) -> np.ndarray:    # (3,) rad/s
        return np.array(self.omega)


class Panda:
    """A Panda loaded into one PyBullet client (never the global default client)."""

    def __init__(self, client: int, base_position: Sequence[float] = (0.0, 0.0, 0.0),
                 q0: Sequence[float] = READY_Q, clock: Callable[[], float] | None = None):
        self.client = client
        self.clock = clock            # sim time source for state(); World passes its own
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        flags = pb.URDF_USE_INERTIA_FROM_FILE
        if pb.getConnectionInfo(physicsClientId=client).get("connectionMethod") == pb.DIRECT:
            flags |= pb.URDF_IGNORE_VISUAL_SHAPES      # headless: nothing draws them
        self.body = pb.loadURDF(URDF, _floats(base_position), useFixedBase=True, flags=flags,
                                physicsClientId=client)
        self.joint_names = [pb.getJointInfo(self.body, j, physicsClientId=client)[1].decode()
                            for j in ARM_JOINTS]
        self.link_names = ["panda_link0"] + [
            pb.getJointInfo(self.body, j, physicsClientId=client)[12].decode()
            for j in range(pb.getNumJoints(self.body, physicsClientId=client))]
        self._parents = [pb.getJointInfo(self.body, j, physicsClientId=client)[16]
                         for j in range(pb.getNumJoints(self.body, physicsClientId=client))]
        # The base pose PyBullet reports is its inertial frame; the URDF frame is offset from it.
        info = pb.getDynamicsInfo(self.body, -1, physicsClientId=client)
        self._base_inertial_inv = pb.invertTransform(info[3], info[4])
        self.q_min, self.q_max, self.dq_max, self.tau_max = Q_MIN, Q_MAX, DQ_MAX, TAU_MAX
        self._torque_mode = False
        self._fingers = [FINGER_OPENING, FINGER_OPENING]
        self._finger_velocities = [0.0, 0.0]
        self._last_torque_list: list[float] | None = None    # what reapply_torques sends
        self.reset_joints(q0)
        self.shoulder = tuple(pb.getLinkState(self.body, SHOULDER_LINK, computeForwardKinematics=1,
                                              physicsClientId=client)[4])      # fixed base: a constant

    # ------------------------------------------------------------ state
    def reset_joints(self, q: Sequence[float], dq: Sequence[float] | None = None) -> None:
        """Teleport the arm to ``q`` (7,) with velocity ``dq`` (default zero); fingers at the fixed opening."""
        q = np.asarray(q, dtype=float)
        dq = np.zeros(N_ARM) if dq is None else np.asarray(dq, dtype=float)
        if q.shape != (N_ARM,) or dq.shape != (N_ARM,):
            raise ValueError(f"expected 7 joint values, got q {q.shape} and dq {dq.shape}")
        for j, qj, dqj in zip(ARM_JOINTS, q, dq):
            pb.resetJointState(self.body, j, float(qj), float(dqj), physicsClientId=self.client)
        for j in FINGER_JOINTS:
            pb.resetJointState(self.body, j, FINGER_OPENING, 0.0, physicsClientId=self.client)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) of the 7 arm joints."""
        s = pb.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)
        return np.array([x[0] for x in s]), np.array([x[1] for x in s])

    def _q9(self, q: Sequence[float] | None) -> list[float]:
        """All 9 movable joint positions as a list (what the dynamics calls want).

        With ``q`` given, the fingers are taken from the last :meth:`read` (they are held fixed and
        do not move the end effector).
        """
        if q is None:
            return [x[0] for x in pb.getJointStates(self.body, MOVABLE_JOINTS, physicsClientId=self.client)]
        if isinstance(q, np.ndarray):
            return [float(x) for x in q.tolist()] + self._fingers      # tolist: no numpy scalars
        return [float(x) for x in q] + self._fingers

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position (3,) and orientation quaternion (x, y, z, w), world frame."""
        ls = pb.getLinkState(self.body, EE_LINK, computeForwardKinematics=1, physicsClientId=self.client)
        return np.array(ls[4]), np.array(ls[5])

    def wrist_position(self) -> tuple[float, float, float]:
        """Joint 5's origin (m, world): where the forearm ends."""
        return pb.getLinkState(self.body, WRIST_LINK, computeForwardKinematics=1, physicsClientId=self.client)[4]

    def ee_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector linear (m/s) and angular (rad/s) velocity, world frame."""
        ls = pb.getLinkState(self.body, EE_LINK, computeLinkVelocity=1, computeForwardKinematics=1,
                             physicsClientId=self.client)
        return np.array(ls[6]), np.array(ls[7])

    def read(self) -> PandaReading:
        """Joints and end effector in one go (what a controller needs each tick): two PyBullet queries."""
        s = pb.getJointStates(self.body, MOVABLE_JOINTS, physicsClientId=self.client)
        q9, dq9 = [x[0] for x in s], [x[1] for x in s]
        self._fingers, self._finger_velocities = q9[N_ARM:], dq9[N_ARM:]
        ls = pb.getLinkState(self.body, EE_LINK, 1, 1, physicsClientId=self.client)   # with velocity, with FK
        return PandaReading(q9, dq9, ls)

    # ------------------------------------------------------------ kinematics and dynamics
    def jacobian(self, q: Sequence[float] | None = None) -> np.ndarray:
        """(6, 7) geometric Jacobian of the end effector (rows: linear, angular) at ``q`` (default: now)."""
        return self._jacobian9(self._q9(q))

    def jacobian_at(self, reading: PandaReading) -> np.ndarray:
        """The same at the configuration of ``reading`` (no query, no conversion: for control ticks)."""
        return self._jacobian9(reading.q9)

    def _jacobian9(self, q9: list[float]) -> np.ndarray:
        jl, ja = pb.calculateJacobian(self.body, EE_LINK, _ZERO3, q9, _ZEROS9, _ZEROS9, physicsClientId=self.client)
        return np.array(jl + ja)[:, :N_ARM]

    def mass_matrix(self, q: Sequence[float] | None = None) -> np.ndarray:
        """(7, 7) joint-space inertia of the arm at ``q``."""
        return np.array(pb.calculateMassMatrix(self.body, self._q9(q), physicsClientId=self.client))[:N_ARM, :N_ARM]

    def mass_matrix_at(self, reading: PandaReading) -> np.ndarray:
        """The same at the configuration of ``reading``."""
        return np.array(pb.calculateMassMatrix(self.body, reading.q9, physicsClientId=self.client))[:N_ARM, :N_ARM]

    def gravity_torques(self, q: Sequence[float] | None = None) -> np.ndarray:
        """(7,) torques that hold the arm still against gravity at ``q``."""
        zeros = [0.0] * 9
        return np.array(pb.calculateInverseDynamics(self.body, self._q9(q), zeros, zeros,
                                                    physicsClientId=self.client)[:N_ARM])

    def bias_torques(self, reading: "PandaReading | None" = None) -> np.ndarray:
        """(7,) gravity + Coriolis/centrifugal torques at the state of ``reading`` (default: now)."""
        return np.array(self.bias_list(self.read() if reading is None else reading)[:N_ARM])

    def bias_list(self, r: PandaReading) -> list[float]:
        """:meth:`bias_torques` as PyBullet gives them: 9 floats, the arm's first (a tick adds them to an array)."""
        return pb.calculateInverseDynamics(self.body, r.q9, r.dq9, _ZEROS9, physicsClientId=self.client)

    # ------------------------------------------------------------ actuation
    def apply_torques(self, tau: Sequence[float]) -> np.ndarray:
        """Command 7 arm torques for the next step, clipped to the real Panda's limits.

        Returns the torques actually applied. The first call disables the URDF's default velocity
        motors on the arm joints (they otherwise brake every joint) and leaves the fingers to a
        position motor holding them at the fixed opening.
        """
        return np.array(self.apply_torque_list(tau))

    def apply_torque_list(self, tau: Sequence[float]) -> list[float]:
        """:meth:`apply_torques`, returning the list applied (a control tick's path: no array made)."""
        if type(tau) is list and len(tau) == N_ARM:
            values = tau
        else:
            a = np.asarray(tau, dtype=float)
            if a.shape != (N_ARM,):
                raise ValueError(f"expected 7 arm torques, got shape {a.shape}")
            values = a.tolist()
        # checked and clipped on floats: cheaper than numpy on 7 values
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            raise ValueError(f"non-finite torque command {values}")
        if not self._torque_mode:
            self._enter_torque_mode()
        values = [m if x > m else -m if x < -m else float(x) for x, m in zip(values, TAU_MAX_LIST)]
        self._last_torque_list = values
        pb.setJointMotorControlArray(self.body, ARM_LIST, pb.TORQUE_CONTROL, forces=values,
                                     physicsClientId=self.client)
        return values

    @property
    def last_torques(self) -> np.ndarray:
        """(7,) the torques of the last :meth:`apply_torques` (zero before any)."""
        return np.zeros(N_ARM) if self._last_torque_list is None else np.array(self._last_torque_list)

    def reapply_torques(self) -> None:
        """Command the torques of the last :meth:`apply_torques` again for the next step.

        For a controller slower than the physics (torques held between its ticks): PyBullet forgets
        torques after one step, and re-sending the already checked and clipped list costs a quarter
        of a full :meth:`apply_torques`. ``RuntimeError`` if no torques were applied yet.
        """
        if self._last_torque_list is None:
            raise RuntimeError("reapply_torques before any apply_torques")
        pb.setJointMotorControlArray(self.body, ARM_LIST, pb.TORQUE_CONTROL, forces=self._last_torque_list,
                                     physicsClientId=self.client)

    def _enter_torque_mode(self) -> None:
        c = self.client
        pb.setJointMotorControlArray(self.body, ARM_LIST, pb.VELOCITY_CONTROL, forces=[0.0] * N_ARM,
                                     physicsClientId=c)
        pb.setJointMotorControlArray(self.body, list(FINGER_JOINTS), pb.POSITION_CONTROL,
                                     targetPositions=[FINGER_OPENING] * 2, forces=[FINGER_FORCE_MAX] * 2,
                                     physicsClientId=c)
        self._torque_mode = True

    def apply_external_force(self, force: Sequence[float], at: Sequence[float] | None = None) -> None:
        """A force (N, world frame) at the end effector for the next step only: call every step.

        ``at``: the end-effector position if the caller has it (saves a query), else looked up.
        """
        f = _floats(force)
        if len(f) != 3 or not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
            raise ValueError(f"expected a finite 3-D force, got {force!r}")
        if at is None:
            at = pb.getLinkState(self.body, EE_LINK, computeForwardKinematics=1, physicsClientId=self.client)[4]
        else:
            at = _floats(at)
        pb.applyExternalForce(self.body, EE_LINK, f, at, pb.WORLD_FRAME, physicsClientId=self.client)

    # ------------------------------------------------------------ posing
    def reset_to_ee(self, position: Sequence[float], orientation: Sequence[float] | None = None,
                    tol: float = 1e-5, max_iter: int = 300) -> np.ndarray:
        """Teleport the arm so that the end effector is at ``position`` (default orientation: pointing down).

        Damped least-squares IK on the 6-D pose error from the ready posture, its null space pulled
        towards the ready posture, joints kept inside the limits; iterated until the position error is
        below ``tol`` m. Joints end at zero velocity. Returns q (7,); ``ValueError`` when unreachable.
        """
        target = np.asarray(position, dtype=float)
        orn = DOWN_ORIENTATION if orientation is None else np.asarray(orientation, dtype=float)
        if target.shape != (3,) or orn.shape != (4,) or not (np.all(np.isfinite(target)) and np.all(np.isfinite(orn))):
            raise ValueError(f"reset_to_ee: expected a finite position (3,) and quaternion (4,), got {position!r}")
        orn = orn / np.linalg.norm(orn)
        margin = 0.05
        lo, hi = Q_MIN + margin, Q_MAX - margin
        q = READY_Q.copy()
        err_p = err_r = np.inf
        for _ in range(max_iter):
            self.reset_joints(q)
            pos, cur = self.ee_pose()
            e = np.concatenate([target - pos, orientation_error(orn, cur)])
            err_p, err_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if err_p < tol and err_r < 1e-4:
                return q
            J = self.jacobian(q)
            Jdls = J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6))     # damped: robust near singularities
            null = np.eye(N_ARM) - np.linalg.pinv(J) @ J                # exact: no bias on the pose
            dq = Jdls @ e + null @ (0.2 * (READY_Q - q))
            q = np.clip(q + np.clip(dq, -0.3, 0.3), lo, hi)
        raise ValueError(f"reset_to_ee: pose at {target.round(3).tolist()} not reachable "
                         f"(error {err_p * 1000:.1f} mm, {np.degrees(err_r):.1f} deg)")

    # ------------------------------------------------------------ messages
    def state(self, seq: int, t: float | None = None) -> RobotState:
        """The ``lfd.RobotState`` message of the arm now (``tau``: last commanded torques).

        ``t`` defaults to the clock given at construction (the world's sim time).
        """
        if t is None:
            t = self.clock() if self.clock is not None else 0.0
        return self.state_of(self.read(), seq, t)

    def state_of(self, r: PandaReading, seq: int, t: float) -> RobotState:
        """The ``lfd.RobotState`` of a reading taken at sim time ``t`` (this step's: no second query)."""
        tau = self._last_torque_list
        return RobotState(t=t, seq=seq, joint_names=list(self.joint_names), q=r.q9[:N_ARM], dq=r.dq9[:N_ARM],
                          tau=list(_ZEROS7 if tau is None else tau), ee_position=list(r.xyz), ee_orientation=list(r.quat),
                          ee_linear_velocity=list(r.vel), ee_angular_velocity=list(r.omega))

    def link_world_poses(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """(position, orientation xyzw) in the world of every link frame, in ``link_names`` order
        (index 0: ``panda_link0``, the URDF base frame; index j+1: link j)."""
        c = self.client
        bpos, born = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        base = pb.multiplyTransforms(bpos, born, *self._base_inertial_inv)
        states = pb.getLinkStates(self.body, list(range(len(self._parents))), computeForwardKinematics=1,
                                  physicsClientId=c)
        return [base] + [(s[4], s[5]) for s in states]

    @property
    def link_parents(self) -> list[int]:
        """Index (in ``link_names``) of each link's parent; -1 for the base."""
        return [-1] + [p + 1 for p in self._parents]

    def link_transforms(self, poses: list | None = None) -> list[tuple[str, str, list[float], list[float]]]:
        """(parent, child, translation, rotation xyzw) of every link, starting at ``world -> panda_link0``.

        For Foxglove's ``FrameTransforms``: the 3-D panel then draws the arm's frames; the last
        one is the end-effector frame ``panda_grasptarget``. ``poses``: the :meth:`link_world_poses`
        already read, if the caller has them.
        """
        world = self.link_world_poses() if poses is None else poses
        base = world[0]
        out = [(WORLD_FRAME, self.link_names[0], list(base[0]), list(base[1]))]
        for j, parent in enumerate(self._parents):
            ppos, porn = world[parent + 1]
            inv = pb.invertTransform(ppos, porn)
            rel = pb.multiplyTransforms(inv[0], inv[1], *world[j + 1])
            out.append((self.link_names[parent + 1], self.link_names[j + 1], list(rel[0]), list(rel[1])))
        return out


class KinematicTwin:
    """A second, private PyBullet DIRECT world holding only the arm: link poses from joint angles,
    computed in the face's thread without touching the robot's physics client."""

    def __init__(self) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.panda = Panda(self.client)
        self.names = self.panda.link_names
        parents = self.panda.link_parents
        poses = self.panda.link_world_poses()
        # the bones: parent frame origin -> child frame origin, where they are apart (fixed lengths)
        self.bones = [(p, j) for j, p in enumerate(parents)
                      if p >= 0 and np.linalg.norm(np.subtract(poses[j][0], poses[p][0])) > 0.01]

    def poses(self, q: list[float]) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        self.panda.reset_joints(q)
        return self.panda.link_world_poses()

    def transforms(self, poses) -> list[tuple[str, str, list[float], list[float]]]:
        """(parent, child, translation, rotation) of every link for ``/tf`` (world -> panda_link0 first)."""
        return self.panda.link_transforms(poses)

    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            self.client = -1


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Hamilton product of quaternions in (x, y, z, w) order."""
    return np.array(quat_multiply_floats(_four(a), _four(b)))


def quat_multiply_floats(a: tuple, b: tuple) -> tuple[float, float, float, float]:
    """:func:`quat_multiply` on 4-tuples of floats."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def orientation_error(desired: Sequence[float], current: Sequence[float]) -> np.ndarray:
    """Rotation vector (3,) that turns ``current`` into ``desired`` (world frame), the short way."""
    return np.array(orientation_error_floats(_four(desired), _four(current)))


def orientation_error_floats(desired: tuple, current: tuple) -> tuple[float, float, float]:
    """:func:`orientation_error` on 4-tuples of floats. Scalar arithmetic on purpose: this runs every
    control tick and numpy's per-call overhead on 4-vectors costs more than the maths."""
    ax, ay, az, aw = desired
    bx, by, bz, bw = current
    bx, by, bz = -bx, -by, -bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    if w < 0:             # q and -q are the same rotation: take the short one
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return 0.0, 0.0, 0.0
    k = 2.0 * math.atan2(s, w) / s
    return x * k, y * k, z * k


def _four(v: Sequence[float]) -> tuple[float, float, float, float]:
    """A quaternion's 4 components as Python floats (``tolist`` first: numpy scalars are slow)."""
    x, y, z, w = v.tolist() if isinstance(v, np.ndarray) else v
    return float(x), float(y), float(z), float(w)
