"""Torque controllers of the Panda: compliant teaching mode and Cartesian impedance velocity tracking.

Both return 7 arm torques for the next physics step (apply them with ``panda.apply_torques``),
compensate gravity and Coriolis terms with PyBullet's own model (exact in simulation), and pass
through :func:`respect_joint_limits`, which keeps joint positions, velocities and torques inside the
real Panda's limits.

Teaching mode (the arm as a user feels it when teaching kinesthetically)::

    tau = g(q, dq) + Jᵀ [−D_x v; K_r e_R − D_r ω] − D_q dq + Nᵀ K_n (q_rest − q)

yields to any force at the end effector (no translational stiffness; a light Cartesian damping
``D_x`` makes it move along the force and come to rest), keeps the tool orientation with a weak
rotational spring, and damps the joints a little (``D_q``) so the null space settles too.
``q_rest`` is the posture at :meth:`TeachingController.reset`: holding still means holding *that*.

Cartesian impedance (tracks a commanded end-effector twist ``v_cmd, ω_cmd``), at tick k with the
desired state of *now* (x_d, the previous command v_{k-1})::

    F   = K (x_d − x) + D (v_{k-1} − v) + Λ[:, :3] (v_k − v_{k-1})/dt,   M = K_r e_R(R_d, R) + D_r (ω_{k-1} − ω)
    tau = g(q, dq) + Jᵀ [F; M] + Nᵀ (K_n (q_rest − q) − D_n dq)
    x_d ← x + clip(x_d − x, max_pose_error) + (v_{k-1} + v_k) dt/2,   R_d ← exp(ω_k dt) R_d

with the dynamically consistent null-space projector ``Nᵀ = I − Jᵀ Λ J M⁻¹``, ``Λ = (J M⁻¹ Jᵀ)⁻¹``.
The desired pose never leads the measured pose by more than ``max_pose_error``: after a push the
spring pulls with at most ``K·max_pose_error`` and the arm resumes from where it was pushed to,
which is what a velocity field (a learned DS evaluated at the measured position) expects. Damping
towards the velocity wanted *now* (not this tick's command, which the feed-forward reaches by the end
of the step) keeps the arm on the ramp instead of one tick ahead of it, so it does not overshoot the
plateau a bounded ramp ends in (measured: 1.006 -> 0.999 of the commanded speed). :class:`ReachLimit`
keeps the command out of the elbow's singularity, where Λ diverges.

Cost (one control tick): the command's floats, one inverse-dynamics call for g(q, dq) and one
product ``tau = G x``: J, Λ, Nᵀ and the Λ-designed damping are folded into G every ``dynamics_every``
calls (default 10; the configuration moves a few mrad in that time at 1 kHz, and tracking is the
same to 0.01 mm/s with a refresh every tick), and the 3-vector and quaternion arithmetic is done on
Python floats (numpy's per-call overhead on tiny arrays exceeds the maths). Measured by instruction
counts (callgrind): a non-refresh tick's torques 110 k instructions, from 285 k with the Jacobian and
the products per tick. A caller may also run the controller below the physics rate (e.g. 250 Hz,
holding the torques between ticks, see ``Panda.reapply_torques``); both controllers were checked
stable that way.
"""

from __future__ import annotations

import math

import numpy as np

from sim.bus.limits import bounded3
from sim.world.panda import (ELBOW_LOWER, ELBOW_STRAIGHT, ELBOW_UPPER, N_ARM, TAU_MAX_LIST, Panda, PandaReading,
                             orientation_error, orientation_error_floats, quat_multiply_floats)

LIMIT_MARGIN = 0.12        # rad: repulsion starts this far from a position limit
VELOCITY_SOFT = 0.85       # fraction of the velocity limit above which joints are braked


def respect_joint_limits(panda: Panda, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Add joint-limit repulsion and over-speed braking to ``tau``, then clip to the torque limits.

    Position: a spring-damper of stiffness ~ tau_max/margin pushes back inside the last
    ``LIMIT_MARGIN`` rad (damping only against motion towards the limit). Velocity: above
    ``VELOCITY_SOFT``·dq_max a strong viscous brake acts. Torque: clipped to ±tau_max.
    """
    # the common case (far from every limit) is checked on plain floats: cheaper than numpy reductions
    m, k = LIMIT_MARGIN, VELOCITY_SOFT
    if not all(a + m < x < b - m and -k * s < v < k * s for x, v, a, b, s in zip(
            q.tolist(), dq.tolist(), panda.q_min.tolist(), panda.q_max.tolist(), panda.dq_max.tolist())):
        lo, hi, vsoft = panda.q_min + LIMIT_MARGIN, panda.q_max - LIMIT_MARGIN, VELOCITY_SOFT * panda.dq_max
        scale = panda.tau_max / panda.tau_max.max()        # wrist joints are weaker
        pen_lo = np.minimum(q - lo, 0.0)        # <= 0: depth into the lower band
        pen_hi = np.maximum(q - hi, 0.0)        # >= 0: depth into the upper band
        over = np.maximum(np.abs(dq) - vsoft, 0.0)
        tau = tau - scale * (300.0 * (pen_lo + pen_hi) + 40.0 * over * np.sign(dq)
                             + 10.0 * ((pen_lo < 0) * np.minimum(dq, 0.0) + (pen_hi > 0) * np.maximum(dq, 0.0)))
    return np.minimum(np.maximum(tau, -panda.tau_max), panda.tau_max)


def soft_limits(panda: Panda) -> tuple[list[float], list[float], list[float]]:
    """Where :func:`respect_joint_limits` starts acting (lower and upper position, speed), as float lists."""
    return ((panda.q_min + LIMIT_MARGIN).tolist(), (panda.q_max - LIMIT_MARGIN).tolist(),
            (VELOCITY_SOFT * panda.dq_max).tolist())


def _limited(panda: Panda, soft: tuple, r: PandaReading, tau: np.ndarray) -> np.ndarray:
    """:func:`respect_joint_limits` for a reading; the common case (every joint far from its limits, which
    the reading's float lists tell without numpy) reduced to the torque clip."""
    if all(a < x < b and -s < v < s for x, v, a, b, s in zip(r.q9, r.dq9, *soft)):
        return np.minimum(np.maximum(tau, -panda.tau_max), panda.tau_max)
    return respect_joint_limits(panda, r.q, r.dq, tau)


def _limited_list(panda: Panda, soft: tuple, r: PandaReading, tau: np.ndarray) -> list[float]:
    """:func:`_limited` from an array to a list, the common case on floats."""
    lo, hi, vs = soft
    if all(a < x < b and -s < v < s for x, v, a, b, s in zip(r.q9, r.dq9, lo, hi, vs)):
        return [m if t > m else -m if t < -m else t for t, m in zip(tau.tolist(), TAU_MAX_LIST)]
    return respect_joint_limits(panda, r.q, r.dq, tau).tolist()


def _task_inertia(J: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Λ, Nᵀ): task-space inertia Λ = (J M⁻¹ Jᵀ)⁻¹ and the dynamically consistent null-space
    projector Nᵀ = I − Jᵀ Λ J M⁻¹ (torques through it leave the end effector alone)."""
    MinvJT = np.linalg.solve(M, J.T)                      # M⁻¹ Jᵀ (M symmetric: its transpose is J M⁻¹)
    A = J @ MinvJT
    A.flat[::A.shape[0] + 1] += 1e-6                      # tiny damping: finite near singularities
    Lam = np.linalg.inv(A)
    return Lam, np.eye(N_ARM) - (J.T @ Lam) @ MinvJT.T


def critical_damping(stiffness: np.ndarray, inertia: np.ndarray, ratio: float = 1.0) -> np.ndarray:
    """Damping matrix D that gives the spring ``stiffness`` (6×6) on the mass ``inertia`` (Λ, 6×6)
    the damping ``ratio`` in every mode (double diagonalisation: Λ = B Bᵀ, K = B diag(ω²) Bᵀ,
    D = B diag(2 ratio ω) Bᵀ). For Λ = m·I, K = k·I this is the familiar 2·ratio·√(k m)."""
    L = np.linalg.cholesky(inertia)
    Linv = np.linalg.inv(L)
    w2, W = np.linalg.eigh(Linv @ stiffness @ Linv.T)
    B = L @ W
    return (B * (2.0 * ratio * np.sqrt(np.maximum(w2, 0.0)))) @ B.T


def diagonal_critical_damping(stiffness: np.ndarray, inertia: np.ndarray, ratio: float = 1.0) -> np.ndarray:
    """:func:`critical_damping` for a diagonal stiffness ``diag(stiffness)`` with positive entries,
    in one small eigendecomposition instead of a Cholesky, an inverse and one.

    With S = diag(√k) and C = S⁻¹ Λ S⁻¹ = V diag(c) Vᵀ, the modes are S⁻¹V (unit stiffness, mass c,
    ω = 1/√c), so D = S V diag(2 ratio √c) Vᵀ S (isotropic k: D = 2 ratio √k Λ^½).
    ``LinAlgError`` if Λ is not positive definite, as there.
    """
    sk = np.sqrt(np.asarray(stiffness, dtype=float))
    c, V = np.linalg.eigh(inertia / np.outer(sk, sk))
    if not c.min() > 0:
        raise np.linalg.LinAlgError("inertia is not positive definite")
    SV = sk[:, None] * V
    return (SV * (2.0 * ratio * np.sqrt(c))) @ SV.T


def _bounded(v, limit: float) -> np.ndarray:
    return np.array(bounded3(v, limit))


def _three(v) -> tuple[float, float, float]:
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v
    return float(x), float(y), float(z)


class ReachLimit:
    """Keeps the arm out of its elbow singularity: the commanded end-effector velocity loses the part
    that would stretch the arm faster than the elbow can follow, and all of it at full stretch.

    The distance D from the shoulder (joint 2's axis) to the wrist (joint 5's origin) depends on the
    elbow alone: D(θ)² = a² + b² + 2ab·cos θ, with a, b the upper-arm and forearm lengths and θ ≥ 0 the
    elbow's bend from straight (θ = q_straight − q4). Stretching moves the wrist along u = (wrist −
    shoulder)/D at dD/dt = −(ab·sin θ / D)·dθ/dt, so the outward speed the elbow can give at its joint
    speed ``elbow_speed`` is ``elbow_speed·ab·sin θ / D`` — it vanishes at full stretch, where the
    task-space inertia diverges and an operational-space controller fed a command it cannot follow
    spins the joints (measured: 0.54 m/s under a 0.25 m/s command). The outward component v·u of the
    command is therefore bounded by

        v_out ≤ min(elbow_speed·ab·sin θ / D,  √(2·decel·(D(θ_min) − D)))

    (the second term brakes at ``decel`` to a stop at θ_min); the rest of the command (inward, and
    across u) passes unchanged. While the bound exceeds the command's speed it costs a few float
    operations a tick; beyond, one link query for u.
    """

    def __init__(self, panda: Panda, elbow_speed: float | None = None, min_bend: float = 0.15, decel: float = 1.0):
        self.panda = panda
        # 0.7 of the elbow's speed limit: below the over-speed brake of respect_joint_limits (0.85)
        self.elbow_speed = 0.7 * float(panda.dq_max[3]) if elbow_speed is None else float(elbow_speed)
        self.min_bend, self.decel = float(min_bend), float(decel)
        a, b = ELBOW_UPPER, ELBOW_LOWER
        self._ab, self._a2b2 = a * b, a * a + b * b
        self._d_min = self._reach(self.min_bend)

    def _reach(self, bend: float) -> float:
        return math.sqrt(self._a2b2 + 2.0 * self._ab * math.cos(bend))

    def bound(self, bend: float) -> float:
        """Largest outward wrist speed (m/s) allowed at elbow bend ``bend`` (rad from straight)."""
        if bend <= self.min_bend:
            return 0.0
        d = self._reach(bend)
        return min(self.elbow_speed * self._ab * math.sin(bend) / d,
                   math.sqrt(2.0 * self.decel * max(0.0, self._d_min - d)))

    def __call__(self, vx: float, vy: float, vz: float, q4: float) -> tuple[float, float, float]:
        """The command (m/s, world) with its outward part bounded, at elbow angle ``q4`` (rad)."""
        limit = self.bound(ELBOW_STRAIGHT - q4)
        if vx * vx + vy * vy + vz * vz <= limit * limit:     # no outward part can exceed it: no query
            return vx, vy, vz
        wx, wy, wz = self.panda.wrist_position()
        sx, sy, sz = self.panda.shoulder
        ux, uy, uz = wx - sx, wy - sy, wz - sz
        n = math.sqrt(ux * ux + uy * uy + uz * uz)
        ux, uy, uz = ux / n, uy / n, uz / n
        out = vx * ux + vy * uy + vz * uz
        if out <= limit:
            return vx, vy, vz
        cut = out - limit
        return vx - cut * ux, vy - cut * uy, vz - cut * uz


class TeachingController:
    """Compliant, gravity-compensated teaching mode: the arm goes where it is pushed and stays there.

    Translational motion meets only a light Cartesian damping (so the end effector moves along
    the applied force, not along the arm's joint-space preference), orientation a weak spring
    (critically damped on the tool's rotational inertia unless ``rot_damping`` is given), the
    joints a little damping, the null space a weak pull towards the posture at :meth:`reset`
    (so the elbow does not wander during long demonstrations).
    """

    def __init__(self, panda: Panda, damping: float = 15.0, rot_stiffness: float = 12.0, rot_damping: float | None = None,
                 joint_damping: np.ndarray | float = (1.0, 1.0, 1.0, 1.0, 0.4, 0.4, 0.3), posture_stiffness: float = 1.0,
                 orientation: np.ndarray | None = None, posture: np.ndarray | None = None, dynamics_every: int = 10):
        self.panda = panda
        self.damping = float(damping)
        self.rot_stiffness = float(rot_stiffness)
        self._fixed_rot_damping = rot_damping is not None
        self._Dr = np.eye(3) * (3.0 if rot_damping is None else float(rot_damping))   # Λ-designed unless fixed
        self.joint_damping = np.broadcast_to(np.asarray(joint_damping, dtype=float), (N_ARM,)).copy()
        self.posture_stiffness = float(posture_stiffness)
        self._fixed_posture = posture is not None
        self.posture = np.asarray(posture if posture is not None else panda.joint_state()[0], dtype=float)
        self.orientation = None if orientation is None else np.asarray(orientation, dtype=float)
        self.dynamics_every = max(1, int(dynamics_every))
        self._calls = 0
        self._NT: np.ndarray | None = None
        self._soft = soft_limits(panda)

    def reset(self) -> None:
        """Keep the orientation (and, unless one was given, the posture) the arm has now.

        Call after teleporting the arm. Holding the posture of the moment, not some other one,
        matters: a null-space pull towards a different posture moves the joints, and joint
        damping of that motion would nudge the end effector.
        """
        self.orientation = self.panda.ee_pose()[1]
        if not self._fixed_posture:
            self.posture = self.panda.joint_state()[0]
        self._NT = None

    def torques(self, reading: PandaReading | None = None) -> np.ndarray:
        """Torques for the next step (7,)."""
        p = self.panda
        r = p.read() if reading is None else reading
        if self._orientation is None:
            self._orientation = r.quat
        J = p.jacobian_at(r)
        # inertia-dependent terms change with the configuration only: refreshing them every few ms is enough
        if self._NT is None or self._calls % self.dynamics_every == 0:
            Lam, self._NT = _task_inertia(J, p.mass_matrix_at(r))
            if not self._fixed_rot_damping:
                try:
                    k = self.rot_stiffness
                    self._Dr = (diagonal_critical_damping(np.full(3, k), Lam[3:, 3:]) if k > 0
                                else critical_damping(k * np.eye(3), Lam[3:, 3:]))
                except np.linalg.LinAlgError:
                    pass
        self._calls += 1
        # the wrench on Python floats: numpy's per-call overhead on 3-vectors exceeds the arithmetic
        ux, uy, uz = r.vel
        ex, ey, ez = orientation_error_floats(self._orientation, r.quat)
        mx, my, mz = (self._Dr @ r.omega).tolist()
        d, kr = -self.damping, self.rot_stiffness
        wrench = np.array([d * ux, d * uy, d * uz, kr * ex - mx, kr * ey - my, kr * ez - mz])
        tau = J.T @ wrench
        tau += p.bias_list(r)[:N_ARM]
        tau -= self.joint_damping * r.dq
        if self.posture_stiffness > 0:
            tau += self._NT @ (self.posture_stiffness * (self.posture - r.q))
        return _limited(p, self._soft, r, tau)

    @property
    def orientation(self) -> np.ndarray | None:
        """The tool orientation (x, y, z, w) held; None until the first call or :meth:`reset`."""
        return None if self._orientation is None else np.array(self._orientation)

    @orientation.setter
    def orientation(self, value) -> None:
        self._orientation = None if value is None else tuple(float(c) for c in np.asarray(value, dtype=float))


class CartesianImpedanceController:
    """Track a commanded end-effector twist with a task-space spring-damper around an integrated desired pose."""

    def __init__(self, panda: Panda, stiffness: float | np.ndarray = 1000.0, damping: float | np.ndarray | None = None,
                 rot_stiffness: float = 60.0, rot_damping: float | None = None, damping_ratio: float = 1.0,
                 nullspace_stiffness: float = 8.0, nullspace_damping: float = 3.0,
                 max_speed: float = 0.5, max_angular_speed: float = 1.0, max_feedforward_accel: float = 5.0,
                 max_pose_error: float = 0.03, max_angle_error: float = 0.3,
                 posture: np.ndarray | None = None, dynamics_every: int = 10, reach: bool = True):
        """``stiffness`` N/m (scalar or per axis), ``rot_stiffness`` N·m/rad. Damping: by default
        designed from the end effector's task-space inertia Λ (refreshed with the dynamics) for
        ``damping_ratio`` in every mode; explicit ``damping`` (N·s/m) and ``rot_damping``
        (N·m·s/rad) give a fixed diagonal damping instead."""
        self.panda = panda
        self.K = np.broadcast_to(np.asarray(stiffness, dtype=float), (3,)).copy()
        self.Kr = float(rot_stiffness)
        self._K6 = np.diag(np.concatenate([self.K, [self.Kr] * 3]))
        self._k6 = np.diag(self._K6).copy()
        self._k6_positive = bool(np.all(self._k6 > 0))      # then the faster, equivalent design applies
        self.damping_ratio = float(damping_ratio)
        self._fixed_damping = damping is not None or rot_damping is not None
        D = 2.0 * self.damping_ratio * np.sqrt(5.0 * self.K) if damping is None else np.broadcast_to(
            np.asarray(damping, dtype=float), (3,))
        Dr = 2.0 * self.damping_ratio * np.sqrt(1.0 * self.Kr) if rot_damping is None else float(rot_damping)
        self._D6 = np.diag(np.concatenate([D, [Dr] * 3]))     # replaced by the Λ design unless fixed
        self.Kn, self.Dn = float(nullspace_stiffness), float(nullspace_damping)
        self.max_speed, self.max_angular_speed = float(max_speed), float(max_angular_speed)
        self.max_feedforward_accel = float(max_feedforward_accel)   # m/s²: a jump in the command is not a kick
        self.max_pose_error, self.max_angle_error = float(max_pose_error), float(max_angle_error)
        self._fixed_posture = posture is not None
        self.posture = np.asarray(posture if posture is not None else panda.joint_state()[0], dtype=float)
        self.dynamics_every = max(1, int(dynamics_every))
        self._calls = 0
        self._NT: np.ndarray | None = None
        self._G: np.ndarray | None = None          # the control law as one matrix (see _refresh_dynamics)
        self._v_prev = (0.0, 0.0, 0.0)             # last bounded linear command: the velocity wanted now
        self._w_prev = (0.0, 0.0, 0.0)             # and angular
        self._k3 = tuple(self.K.tolist())
        self._soft = soft_limits(panda)
        self.x_d, self.q_d = panda.ee_pose()
        self.reach = ReachLimit(panda) if reach else None

    def reset(self, posture: bool = True, velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Desired pose := the measured pose (call after teleporting the arm, or to hold where it is).

        ``posture``: also take the present joint configuration as the null-space posture (unless
        a fixed one was given); ``False`` keeps the posture (e.g. holding after a missed deadline).
        ``velocity``: the command the next one follows (the acceleration feed-forward's reference).
        """
        self.x_d, self.q_d = self.panda.ee_pose()
        if posture and not self._fixed_posture:
            self.posture = self.panda.joint_state()[0]
        self._G = None
        self._v_prev = tuple(float(v) for v in velocity)
        self._w_prev = (0.0, 0.0, 0.0)

    def bound_command(self, v_cmd, w_cmd) -> tuple[np.ndarray, np.ndarray]:
        """Commands (3,) scaled down (direction kept) to the speed bounds; a non-finite command becomes zero."""
        return _bounded(v_cmd, self.max_speed), _bounded(w_cmd, self.max_angular_speed)

    def torque_list(self, v_cmd, dt: float, omega_cmd=None, reading: PandaReading | None = None) -> list[float]:
        """:meth:`torques` as a list of 7 floats (what :meth:`Panda.apply_torques` takes without a conversion)."""
        p = self.panda
        r = p.read() if reading is None else reading
        # the 3-vector maths below is on Python floats: numpy's per-call overhead exceeds the arithmetic
        vx, vy, vz = bounded3(v_cmd, self.max_speed)
        if self.reach is not None:
            vx, vy, vz = self.reach(vx, vy, vz, r.q9[3])
        wx, wy, wz = (0.0, 0.0, 0.0) if omega_cmd is None else bounded3(omega_cmd, self.max_angular_speed)
        # The desired state *now* is (x_d, v_prev): x_d integrated up to this instant, v_prev the command of
        # the step that just ended; the feed-forward a takes the arm from v_prev to this command over the
        # coming step. (Damping towards this tick's command, or a spring towards where the command leads
        # by the end of the step, puts the arm one tick ahead of the ramp: +2 mm/s during an acceleration
        # of 2.5 m/s², carried past the end of the ramp as an overshoot of the plateau.)
        (px, py, pz), (dx, dy, dz) = r.xyz, self._xd
        lx, ly, lz = dx - px, dy - py, dz - pz
        n = math.sqrt(lx * lx + ly * ly + lz * lz)
        if n > self.max_pose_error:      # never leading the measured pose by more than the bound
            k = self.max_pose_error / n
            lx, ly, lz = lx * k, ly * k, lz * k
        px_, py_, pz_ = self._v_prev
        h = 0.5 * dt                     # to the end of the step: the trapezoid of the two commands
        self._xd = (px + lx + (px_ + vx) * h, py + ly + (py_ + vy) * h, pz + lz + (pz_ + vz) * h)
        ax, ay, az = bounded3(((vx - px_) / dt, (vy - py_) / dt, (vz - pz_) / dt), self.max_feedforward_accel)
        self._v_prev = (vx, vy, vz)
        ex, ey, ez = orientation_error_floats(self._qd, r.quat)
        na = math.sqrt(ex * ex + ey * ey + ez * ez)
        if na > self.max_angle_error:      # same anti-windup for orientation
            k = self.max_angle_error / na
            ex, ey, ez = ex * k, ey * k, ez * k
        wx_, wy_, wz_ = self._w_prev
        self._w_prev = (wx, wy, wz)
        ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
        if ang > 0:                      # the orientation wanted at the end of the step
            sa = math.sin(ang / 2) / (ang / dt)
            qx, qy, qz, qw = quat_multiply_floats((wx * sa, wy * sa, wz * sa, math.cos(ang / 2)), self._qd)
            n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            self._qd = (qx / n, qy / n, qz / n, qw / n)
        if self._G is None or self._calls % self.dynamics_every == 0:
            self._refresh_dynamics(r)
        self._calls += 1
        (ux, uy, uz), (ox, oy, oz) = r.vel, r.omega
        kx, ky, kz = self._k3
        kr = self.Kr
        # the whole law in one product with the matrix kept with the dynamics (see _refresh_dynamics)
        x = [px_ - ux, py_ - uy, pz_ - uz, wx_ - ox, wy_ - oy, wz_ - oz, ax, ay, az,
             kx * lx, ky * ly, kz * lz, kr * ex, kr * ey, kr * ez, 1.0]
        x += r.q9[:N_ARM]
        x += r.dq9[:N_ARM]
        x += p.bias_list(r)[:N_ARM]
        return _limited_list(p, self._soft, r, self._G @ x)

    def torques(self, v_cmd, dt: float, omega_cmd=None, reading: PandaReading | None = None) -> np.ndarray:
        """Torques (7,) for the next step tracking ``v_cmd`` (m/s) and ``omega_cmd`` (rad/s, default 0: hold);
        either a (3,) array or three floats."""
        return np.array(self.torque_list(v_cmd, dt, omega_cmd, reading))

    def _refresh_dynamics(self, r: PandaReading) -> None:
        """J, Λ, the null-space projector and the damping designed on Λ, folded into the one matrix G of the
        control law (every ``dynamics_every`` calls; the configuration moves by less than a few mrad between
        refreshes at 1 kHz, so each of them is off by a fraction of a percent). With the tick's vector
        x = [v_cmd − v, ω_cmd − ω, a_ff, K e_x, K_r e_R, 1, q, dq, g(q, dq)]:

            tau = G x = Jᵀ (D [v_cmd − v; ω_cmd − ω] + Λ[:, :3] a_ff + [K e_x; K_r e_R])
                        + Nᵀ (K_n (q_rest − q) − D_n dq) + g(q, dq)
        """
        p = self.panda
        J = p.jacobian_at(r)
        Lam, NT = _task_inertia(J, p.mass_matrix_at(r))
        if not self._fixed_damping:
            try:
                self._D6 = (diagonal_critical_damping(self._k6, Lam, self.damping_ratio) if self._k6_positive
                            else critical_damping(self._K6, Lam, self.damping_ratio))
            except np.linalg.LinAlgError:      # Λ not positive definite (singular pose): keep the last one
                pass
        n = N_ARM
        G = np.empty((n, 16 + 3 * n))
        G[:, 0:6] = J.T @ self._D6
        G[:, 6:9] = J.T @ Lam[:, :3]
        G[:, 9:15] = J.T
        G[:, 15] = NT @ (self.Kn * self.posture)
        G[:, 16:16 + n] = -self.Kn * NT
        G[:, 16 + n:16 + 2 * n] = -self.Dn * NT
        G[:, 16 + 2 * n:] = np.eye(n)
        self._G, self._NT = G, NT

    @property
    def x_d(self) -> np.ndarray:
        """Desired end-effector position (m, world)."""
        return np.array(self._xd)

    @x_d.setter
    def x_d(self, value) -> None:
        self._xd = _three(value)

    @property
    def q_d(self) -> np.ndarray:
        """Desired end-effector orientation (x, y, z, w)."""
        return np.array(self._qd)

    @q_d.setter
    def q_d(self, value) -> None:
        x, y, z, w = (float(c) for c in (value.tolist() if isinstance(value, np.ndarray) else value))
        self._qd = (x, y, z, w)

    def hold(self, dt: float, reading: PandaReading | None = None) -> np.ndarray:
        """Torques that stop the arm where it is now (zero command; used when a command misses its deadline)."""
        return self.torques(np.zeros(3), dt, np.zeros(3), reading)
