"""The virtual hand that teaches the arm: a spring-damper pulling the end effector along a path.

    F(t) = K (x_ref(t) − x) + D (v_ref(t) − v) + f_tremor(t)

applied at the end effector (``panda.apply_external_force``, every step) while the arm is in
teaching mode. What the recorder stores is what the arm actually did, plus this force.

Human-like, per demonstration (all drawn from the ``rng`` passed in, so a seed reproduces a demo):

* time law along the path's arclength: minimum-jerk (bell-shaped speed, zero velocity and
  acceleration at both ends) for point-to-point paths; for periodic paths a smooth ramp up to a
  steady speed, kept to the end (the demo ends while still going round, as a person would let go);
* speed ±15 % (the whole demo is faster or slower);
* start spread: the hand starts a little off the path's start (σ ≈ 1 cm in the plane) and the
  offset fades out over the first third of the path;
* a smooth lateral deviation across the path (a sum of random sinusoids along arclength,
  perpendicular to the path, vanishing at the end of point-to-point paths), ~3 mm for
  point-to-point paths, ~1.5 mm for loops (``lateral`` overrides);
* physiological tremor: a small force oscillation at 8–12 Hz (≈ 0.5 N), faded out at rest.

For point-to-point paths the reference ends exactly at the path's last point (the target) and
the hand keeps holding there for ``settle`` seconds, so demos end at rest on the target.
"""

from __future__ import annotations

import math

import numpy as np

SPEED_SPREAD = 0.15        # ± fraction of the nominal speed
START_SIGMA = 0.01         # m, start spread (per in-plane axis)
LATERAL_AMPLITUDE = 0.003  # m, rms of the lateral deviation (point-to-point)
LATERAL_AMPLITUDE_PERIODIC = 0.0015   # m: repeated loops are steadier, and a limit cycle is judged in mm
TREMOR_FORCE = 0.5         # N, tremor amplitude
TREMOR_BAND = (8.0, 12.0)  # Hz
RAMP_TIME = 0.8            # s, periodic paths: time to reach the steady speed


def _min_jerk(tau: np.ndarray | float) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def _min_jerk_rate(tau: np.ndarray | float) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return 30.0 * tau ** 2 * (1.0 - tau) ** 2


class Teacher:
    """A scripted human hand guiding the end effector along ``path`` in about ``duration`` seconds.

    ``path``: positions (M, 3) or a ``(ts, positions)`` pair (only the positions are used; the hand
    has its own time law). ``plane_axes`` (3, 2): the plane in which start spread and lateral
    deviation happen (default horizontal), so a drawing on the table stays on the table.
    ``stiffness``/``damping``: the hand's grip (N/m, N·s/m); ``variability=False`` gives the
    nominal hand (no speed change, spread, deviation or tremor).
    """

    def __init__(self, path, duration: float, rng: np.random.Generator, periodic: bool = False,
                 plane_axes: np.ndarray | None = None, stiffness: float = 1000.0, damping: float = 60.0,
                 settle: float = 0.6, variability: bool = True, lateral: float | None = None):
        pts = np.asarray(path[1] if isinstance(path, tuple) else path, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.all(np.isfinite(pts)):
            raise ValueError(f"teacher path must be finite positions (M >= 2, 3), got shape {pts.shape}")
        if not duration > 0:
            raise ValueError(f"teacher duration must be > 0, got {duration}")
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])               # drop repeated points
        self.points = pts[keep]
        self.s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
        self.length = float(self.s[-1])
        if self.length <= 0:
            raise ValueError("teacher path has zero length")
        self.periodic = periodic
        self.K, self.D = float(stiffness), float(damping)
        axes = np.eye(3)[:, :2] if plane_axes is None else np.asarray(plane_axes, dtype=float)
        self.plane_axes = axes
        v = variability
        speed = 1.0 + (rng.uniform(-SPEED_SPREAD, SPEED_SPREAD) if v else 0.0)
        self.motion_time = float(duration) / speed
        self.settle = 0.0 if periodic else float(settle)
        self.start_offset = axes @ (rng.normal(0.0, START_SIGMA, 2) if v else np.zeros(2))
        # lateral deviation: 3 sinusoids along arclength per plane axis (wavelengths 8-30 cm)
        self._wave_k = 2 * np.pi / rng.uniform(0.08, 0.3, (3, 2))
        self._wave_phase = rng.uniform(0, 2 * np.pi, (3, 2))
        if lateral is None:
            lateral = LATERAL_AMPLITUDE_PERIODIC if periodic else LATERAL_AMPLITUDE
        self._wave_amp = (lateral / np.sqrt(1.5)) * rng.uniform(0.5, 1.0, (3, 2)) if v else np.zeros((3, 2))
        self._tremor_f = rng.uniform(*TREMOR_BAND)
        self._tremor_dir = axes @ rng.normal(0.0, 1.0, 2) + rng.normal(0.0, 0.3) * np.cross(axes[:, 0], axes[:, 1])
        self._tremor_dir *= (TREMOR_FORCE / np.linalg.norm(self._tremor_dir)) if v else 0.0
        self._tremor_phase = rng.uniform(0, 2 * np.pi)
        if periodic:   # ramp up smoothly to the steady speed that covers the path in motion_time
            ramp = min(RAMP_TIME, 0.5 * self.motion_time)
            self._ramp = ramp
            self._v_ss = self.length / (self.motion_time - ramp / 2)

        # The whole reference is computed once, vectorised, on a 1 ms grid; force() only
        # interpolates (the per-step cost must stay far below the 1 ms physics step).
        self._grid_dt = 1e-3
        t = np.arange(0.0, self.duration + 2 * self._grid_dt, self._grid_dt)
        self._X, self._V = self._reference_vectorised(t)

    # ------------------------------------------------------------ time law
    @property
    def duration(self) -> float:
        """Total time of the demo (motion plus the final hold of point-to-point demos)."""
        return self.motion_time + self.settle

    def done(self, t: float) -> bool:
        return t >= self.duration

    def _arclength(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, ds/dt) of the reference at times t."""
        T = self.motion_time
        if not self.periodic:
            tau = t / T
            return self.length * _min_jerk(tau), self.length * _min_jerk_rate(tau) / T
        r = self._ramp
        tc = np.clip(t, 0.0, T)
        ramp_s = self._v_ss * (tc / 2 - r / (2 * np.pi) * np.sin(np.pi * tc / r))   # raised-cosine speed ramp
        ramp_ds = self._v_ss * (1 - np.cos(np.pi * tc / r)) / 2
        s = np.where(tc < r, ramp_s, self._v_ss * (tc - r / 2))
        ds = np.where(tc < r, ramp_ds, self._v_ss) * (t < T)
        return np.minimum(s, self.length), ds

    def _points(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Path points (N, 3) and unit tangents at arclengths s."""
        i = np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2)
        a = ((s - self.s[i]) / (self.s[i + 1] - self.s[i]))[:, None]
        d = self.points[i + 1] - self.points[i]
        return self.points[i] + a * d, d / np.linalg.norm(d, axis=1, keepdims=True)

    def _deviation(self, s: np.ndarray, tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (N, 3) from the path at arclengths s and their derivatives d/ds."""
        arg = self._wave_k[None] * s[:, None, None] + self._wave_phase[None]           # (N, 3, 2)
        lat = (self._wave_amp * np.sin(arg)).sum(axis=1)                                 # (N, 2)
        dlat = (self._wave_amp * self._wave_k * np.cos(arg)).sum(axis=1)
        # fade in at the start; point-to-point: fade out at the end (the target is reached exactly)
        s_in = 0.05 * self.length
        win, dwin = _min_jerk(s / s_in), _min_jerk_rate(s / s_in) / s_in
        if not self.periodic:
            s_out = 0.25 * self.length
            u = (self.length - s) / s_out
            wo, dwo = _min_jerk(u), -_min_jerk_rate(u) / s_out
            win, dwin = win * wo, dwin * wo + win * dwo
        off = (win[:, None] * lat) @ self.plane_axes.T
        doff = (dwin[:, None] * lat + win[:, None] * dlat) @ self.plane_axes.T
        off -= (off * tangent).sum(axis=1, keepdims=True) * tangent          # across the path only
        doff -= (doff * tangent).sum(axis=1, keepdims=True) * tangent
        # start spread fades out over the first third of the path
        s_start = max(self.length / 3, 1e-6)
        w, dw = 1.0 - _min_jerk(s / s_start), -_min_jerk_rate(s / s_start) / s_start
        return off + w[:, None] * self.start_offset, doff + dw[:, None] * self.start_offset

    def _reference_vectorised(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, ds = self._arclength(t)
        p, tangent = self._points(s)
        off, doff = self._deviation(s, tangent)
        return p + off, (tangent + doff) * ds[:, None]

    def reference_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hand position and velocity (3,) at time t (interpolated on the 1 ms grid)."""
        g = min(max(t, 0.0), self.duration) / self._grid_dt
        i = min(int(g), len(self._X) - 2)
        a = g - i
        X, V = self._X, self._V
        return X[i] + a * (X[i + 1] - X[i]), V[i] + a * (V[i + 1] - V[i])

    def reference(self, t: float) -> np.ndarray:
        """Where the hand is at time t (3,)."""
        return self.reference_state(t)[0]

    @property
    def start(self) -> np.ndarray:
        """Where the demo starts: put the end effector here before the first step."""
        return self._X[0].copy()

    # ------------------------------------------------------------ the hand's force
    def force(self, t: float, ee_pos: np.ndarray, ee_vel: np.ndarray) -> np.ndarray:
        """Force (3,) N the hand applies at the end effector at time t."""
        x, v = self.reference_state(t)
        # tremor: fades in over 0.2 s, and out while the hand holds still at the end
        fade = min(1.0, t / 0.2)
        if not self.periodic:
            fade *= max(0.0, min(1.0, (self.motion_time - t) / 0.3 + 1.0))
        tremor = fade * math.sin(2 * math.pi * self._tremor_f * t + self._tremor_phase)
        return self.K * (x - ee_pos) + self.D * (v - ee_vel) + tremor * self._tremor_dir
