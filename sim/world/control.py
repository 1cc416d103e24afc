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

Cartesian impedance (tracks a commanded end-effector twist ``v_cmd, ω_cmd``)::

    x_d += v_cmd dt,   R_d = exp(ω_cmd dt) R_d             (desired pose integrated, bounded lead)
    F   = K (x_d − x) + D (v_cmd − v),   M = K_r e_R(R_d, R) + D_r (ω_cmd − ω)
    tau = g(q, dq) + Jᵀ [F; M] + Nᵀ (K_n (q_rest − q) − D_n dq)

with the dynamically consistent null-space projector ``Nᵀ = I − Jᵀ Λ J M⁻¹``, ``Λ = (J M⁻¹ Jᵀ)⁻¹``.
The desired pose never leads the measured pose by more than ``max_pose_error``: after a push the
spring pulls with at most ``K·max_pose_error`` and the arm resumes from where it was pushed to,
which is what a velocity field (a learned DS evaluated at the measured position) expects.

Cost: Jacobian, gravity/Coriolis and the spring-dampers are computed on every call; the mass
matrix and the null-space projector (a 7×7 solve and a 6×6 inverse, the heaviest terms) only every
``dynamics_every`` calls (default 10 in teaching mode, 4 for impedance: the inertia changes slowly
with q, and the projector only shapes the weak posture term); the dynamics calls take the 9-joint
lists the reading already holds, the damping design for a diagonal stiffness takes one small
eigendecomposition (:func:`diagonal_critical_damping`), and 3-vector arithmetic is done on Python
floats (numpy's per-call overhead on tiny arrays exceeds the maths). Measured on a shared core:
World.step ~22 µs, TeachingController.torques ~29 µs (was 32), CartesianImpedanceController.torques
~39 µs (was 51). A caller may also run the controller below the physics rate (e.g. 250 Hz,
holding the torques between ticks, see ``Panda.reapply_torques``); both controllers were checked
stable that way.
"""

from __future__ import annotations

import math

import numpy as np

from sim.bus.limits import bounded3
from sim.world.panda import N_ARM, Panda, PandaReading, orientation_error, quat_multiply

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
        if self.orientation is None:
            self.orientation = r.ee_orientation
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
        ux, uy, uz = r.ee_linear_velocity.tolist()
        ex, ey, ez = orientation_error(self.orientation, r.ee_orientation).tolist()
        mx, my, mz = (self._Dr @ r.ee_angular_velocity).tolist()
        d, kr = -self.damping, self.rot_stiffness
        wrench = np.array([d * ux, d * uy, d * uz, kr * ex - mx, kr * ey - my, kr * ez - mz])
        tau = J.T @ wrench
        tau += p.bias_torques(r)
        tau -= self.joint_damping * r.dq
        if self.posture_stiffness > 0:
            tau += self._NT @ (self.posture_stiffness * (self.posture - r.q))
        return respect_joint_limits(p, r.q, r.dq, tau)


class CartesianImpedanceController:
    """Track a commanded end-effector twist with a task-space spring-damper around an integrated desired pose."""

    def __init__(self, panda: Panda, stiffness: float | np.ndarray = 1000.0, damping: float | np.ndarray | None = None,
                 rot_stiffness: float = 60.0, rot_damping: float | None = None, damping_ratio: float = 1.0,
                 nullspace_stiffness: float = 8.0, nullspace_damping: float = 3.0,
                 max_speed: float = 0.5, max_angular_speed: float = 1.0, max_feedforward_accel: float = 5.0,
                 max_pose_error: float = 0.03, max_angle_error: float = 0.3,
                 posture: np.ndarray | None = None, dynamics_every: int = 4):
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
        self._Lam_lin: np.ndarray | None = None    # (6, 3) columns of the task-space inertia for linear accel
        self._v_prev = (0.0, 0.0, 0.0)             # last bounded linear command (acceleration feed-forward)
        self.x_d, self.q_d = panda.ee_pose()

    def reset(self, posture: bool = True) -> None:
        """Desired pose := the measured pose (call after teleporting the arm, or to hold where it is).

        ``posture``: also take the present joint configuration as the null-space posture (unless
        a fixed one was given); ``False`` keeps the posture (e.g. holding after a missed deadline).
        """
        self.x_d, self.q_d = self.panda.ee_pose()
        if posture and not self._fixed_posture:
            self.posture = self.panda.joint_state()[0]
        self._NT = None
        self._v_prev = (0.0, 0.0, 0.0)

    def bound_command(self, v_cmd, w_cmd) -> tuple[np.ndarray, np.ndarray]:
        """Commands (3,) scaled down (direction kept) to the speed bounds; a non-finite command becomes zero."""
        return _bounded(v_cmd, self.max_speed), _bounded(w_cmd, self.max_angular_speed)

    def torques(self, v_cmd: np.ndarray, dt: float, omega_cmd: np.ndarray | None = None,
                reading: PandaReading | None = None) -> np.ndarray:
        """Torques (7,) for the next step tracking ``v_cmd`` (m/s) and ``omega_cmd`` (rad/s, default 0: hold)."""
        p = self.panda
        r = p.read() if reading is None else reading
        # the 3-vector maths below is on Python floats: numpy's per-call overhead exceeds the arithmetic
        vx, vy, vz = bounded3(v_cmd, self.max_speed)
        wx, wy, wz = (0.0, 0.0, 0.0) if omega_cmd is None else bounded3(omega_cmd, self.max_angular_speed)
        # integrate the desired pose, never leading the measured pose by more than the bound
        (px, py, pz), (dx, dy, dz) = r.ee_position.tolist(), _three(self.x_d)
        lx, ly, lz = dx + vx * dt - px, dy + vy * dt - py, dz + vz * dt - pz
        n = math.sqrt(lx * lx + ly * ly + lz * lz)
        if n > self.max_pose_error:
            k = self.max_pose_error / n
            lx, ly, lz = lx * k, ly * k, lz * k
        self.x_d = np.array([px + lx, py + ly, pz + lz])
        ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
        if ang > 0:
            sa = math.sin(ang / 2) / (ang / dt)
            self.q_d = quat_multiply([wx * sa, wy * sa, wz * sa, math.cos(ang / 2)], self.q_d)
            self.q_d /= np.linalg.norm(self.q_d)
        ex, ey, ez = orientation_error(self.q_d, r.ee_orientation).tolist()
        na = math.sqrt(ex * ex + ey * ey + ez * ez)
        if na > self.max_angle_error:      # same anti-windup for orientation
            k = self.max_angle_error / na
            ex, ey, ez = ex * k, ey * k, ez * k
        J = p.jacobian_at(r)
        if self._NT is None or self._calls % self.dynamics_every == 0:
            Lam, self._NT = _task_inertia(J, p.mass_matrix_at(r))
            self._Lam_lin = Lam[:, :3]
            if not self._fixed_damping:
                try:
                    self._D6 = (diagonal_critical_damping(self._k6, Lam, self.damping_ratio) if self._k6_positive
                                else critical_damping(self._K6, Lam, self.damping_ratio))
                except np.linalg.LinAlgError:      # Λ not positive definite (singular pose): keep the last one
                    pass
        self._calls += 1
        (ux, uy, uz), (ox, oy, oz) = r.ee_linear_velocity.tolist(), r.ee_angular_velocity.tolist()
        (kx, ky, kz), kr = self.K.tolist(), self.Kr
        wrench = self._D6 @ np.array([vx - ux, vy - uy, vz - uz, wx - ox, wy - oy, wz - oz])
        wrench += [kx * lx, ky * ly, kz * lz, kr * ex, kr * ey, kr * ez]
        # acceleration feed-forward: the arm accelerates with the command instead of lagging behind the
        # desired pose and overshooting the commanded speed as the spring catches up
        px_, py_, pz_ = self._v_prev
        ax, ay, az = bounded3(((vx - px_) / dt, (vy - py_) / dt, (vz - pz_) / dt), self.max_feedforward_accel)
        wrench += self._Lam_lin @ np.array([ax, ay, az])      # with the coupling: no angular kick
        self._v_prev = (vx, vy, vz)
        tau = p.bias_torques(r) + J.T @ wrench + self._NT @ (self.Kn * (self.posture - r.q) - self.Dn * r.dq)
        return respect_joint_limits(p, r.q, r.dq, tau)

    def hold(self, dt: float, reading: PandaReading | None = None) -> np.ndarray:
        """Torques that stop the arm where it is now (zero command; used when a command misses its deadline)."""
        return self.torques(np.zeros(3), dt, np.zeros(3), reading)
