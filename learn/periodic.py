"""Periodic (limit-cycle) dynamical system of eq. (16)-(22), made well-posed (DESIGN §2). Numpy only.

Works in normalised coordinates z (the caller centres and scales the demos; time is not scaled).
Dims 0, 1 are the cycle plane, y = z01.

Lyapunov function (eq. 16) with g = g★∘(Φ − p)::

    x    = Φ(y) − p,   J = ∂Φ/∂y          Φ a diffeomorphism of the plane (``learn.unbend``; the identity
                                          for loops that are star-shaped), p the star centre in its image
    g★(x) = |x|² · exp(−2 F(θ)),  F(θ) = a0 + Σ_k a_k cos kθ + b_k sin kθ,  θ = atan2(x1, x0)
    V    = ½ (g − δ)²,  δ = 1      →  the cycle g = δ is the curve Φ⁻¹(p + r(θ)(cos θ, sin θ)), r = e^F

∇g★·x = 2g★ > 0 and J is invertible, so ∇g = Jᵀ∇g★ vanishes only at c0 = Φ⁻¹(p) (no spurious
critical point of V), and g is proper with every level set a single closed curve (a rescaled copy
of the cycle, mapped by Φ⁻¹). With q = ∇g, m = √(|q|² + ε²) and the proposal f = σ u(θ) τ̂ — a
tangential speed profile over the cycle's phase θ, u(θ) = s0 + Σ_k s_k cos kθ + t_k sin kθ — ::

    τ  = J⊥ q / m                                  unit tangent of the level set (J⊥ = +90° rotation)
    f3 = σ (v_min + softplus(u(θ))) τ              = R3 f with a guaranteed speed ≥ v_min along σ
    f4 = −φ(g − δ) b q/m                           eq. 20 with β = b|∇g|² (α = 0), no division by s;
         φ(e) = e/√(1 + e²) and q/m keep |ż| ≤ v_min + softplus(max|u|) + b everywhere
    V̇  = (g − δ) q·(f3 + f4) = −(g − δ) φ(g − δ) b |q|²/m ≤ 0   (= 0 only on the cycle and at c0)

(f3 → 0 at c0 where θ is undefined, because |τ| ≤ |q|/ε → 0 there: the field is continuous.)

σ = ±1 is the demonstrated direction of travel. On the cycle the flow is f3 ≠ 0: no equilibrium,
direction kept. **Guarantee** (whatever the weights, checked by ``learn check``): V̇ ≤ 0 everywhere;
the only equilibrium is c0 (unstable: V is maximal there among its neighbours); by LaSalle every
other start converges to the set where V̇ = 0 off c0, the cycle, which is therefore the only
attractor, and the only invariant sets are the cycle and c0.

Transverse-contraction correction (eq. 22, 21'), star-shaped g only (Φ = id), with J_v = ∂(f3 + f4)/∂y
and λmax the largest eigenvalue of J_v + J_vᵀ::

    T = q·(f3 + f4) + (λmax − ς) g,    ż01 = (1 − w ξ) f3 + (1 − w) f4
    w = ReLU(T)/T = [T > 0]   ("paper")   |   w = sigmoid(T/τ_c)   ("smooth")   |   w = 0   ("off")

V̇ keeps its sign for any w ∈ [0, 1]; "smooth" keeps w < 1, hence V̇ < 0 off the cycle. Default
"off" (measured in learn v1: the guarantee above already gives a unique attracting cycle; the switch
stalled 1-3 % of random starts and cost 2-4× per query).

Extra dims k ≥ 2 are functions of the plane, h_k(y) = U_kᵀ φ(y) + c_k with RBF units
φ_j(y) = exp(−|y − c_j|² / 2σ²) on the demos::

    ż_k = ∇h_k·ż01 − γ (z_k − h_k),   V_total = ½(g − δ)² + ½ Σ_k (z_k − h_k)²,   V̇_total ≤ 0.

Fitting (``fit_periodic``) is closed form and deterministic: the loop's centre and direction, Φ by
:func:`learn.unbend.unbend` when the loop is not star-shaped, F by ridge least squares of the on-cycle
samples' log-radius in Φ's coordinates, the speed profile u by Gauss-Newton on the demonstrated
speeds (in slowness, so that the period comes out right), U (the surfaces) by ridge regression on the
RBF units, b from the demos' approach.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from learn.demos import DemoError
from learn.metrics import interior_point, resample_closed
from learn.unbend import FLOOR, HARMONICS, Unbending, unbend

CONTRACTION_FORMS = ("paper", "smooth", "off")
_ROT = np.array([[0.0, -1.0], [1.0, 0.0]])          # J⊥: rotation by +90°


@dataclass
class PeriodicConfig:
    dim: int = 2                      # state dimension (2 = planar; extra dims are functions of the plane)
    harmonics: int = 24               # K, Fourier terms of the cycle's log-radius F(θ)
    speed_harmonics: int = 64         # S, Fourier terms of the speed profile u(θ)
    units: int = 160                  # RBF units of the surfaces h_k (extra dims)
    sigma: float = 0.15               # their width (normalised units)
    ridge: float = 1e-4               # ridge λ·N of the surfaces' and the speed profile's fits
    star_centre: tuple[float, float] = (0.0, 0.0)   # p: the star centre of g★, in Φ's coordinates
    direction: int = 1                # σ: +1 counter-clockwise, −1 clockwise (from the demos)
    delta: float = 1.0                # δ, the cycle's level of g
    b: float = 1.0                    # the normal rate of f4 (1/s)
    v_min: float = 0.05               # guaranteed tangential speed (normalised units / s)
    eps: float = 1e-2                 # ε in m = √(|∇g|² + ε²): keeps τ, f4 continuous at the centre
    contraction: str = "off"          # "paper" | "smooth" | "off" (default off: see the docstring)
    xi: float = 0.9                   # ξ of eq. 21'
    varsigma: float | None = None     # ς of eq. 22; None: calibrated by the fit (see fit_periodic)
    temperature: float = 0.1          # τ_c of the smooth switch sigmoid(T/τ_c)
    gamma: float = 5.0                # pull (1/s) of the extra dims onto their surface
    maps: int = 0                     # angular maps of Φ (0: g star-shaped about p, Φ = id)
    map_harmonics: int = HARMONICS    # their degree M
    map_floor: float = FLOOR          # their ε

    def __post_init__(self) -> None:
        self.star_centre = tuple(float(c) for c in self.star_centre)
        if self.dim < 2:
            raise ValueError(f"periodic model: dim must be >= 2, got {self.dim}")
        if self.contraction not in CONTRACTION_FORMS:
            raise ValueError(f"periodic model: contraction must be one of {CONTRACTION_FORMS}, "
                             f"got {self.contraction!r}")
        if self.varsigma is not None:
            self.varsigma = float(self.varsigma)
        if self.direction not in (1, -1):
            raise ValueError(f"periodic model: direction must be +1 or -1, got {self.direction}")
        if self.maps < 0 or (self.maps > 0 and self.contraction != "off"):
            raise ValueError("periodic model: maps must be >= 0, and the contraction correction needs "
                             "the star-shaped g (maps 0)")
        if not (self.sigma > 0 and self.delta > 0 and self.b > 0 and self.v_min > 0 and self.eps > 0
                and self.gamma >= 0 and self.units >= 1 and self.harmonics >= 0 and self.speed_harmonics >= 0
                and self.map_floor > 0):
            raise ValueError("periodic model: config constants out of range")

    @classmethod
    def from_dict(cls, d: dict) -> "PeriodicConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"periodic model: unknown config keys {sorted(unknown)}")
        return cls(**d)


def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _softplus1(x: float) -> float:
    return x + math.log1p(math.exp(-x)) if x > 0 else math.log1p(math.exp(x))


def _sigmoid1(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0


_ARRAYS = ("coef", "speed")
_SURFACE_ARRAYS = ("C", "U", "c")


class PeriodicField:
    """The model (the ``learn.motion.Field`` protocol): closed-form g, ∇g, ż, Hessian and Jacobian."""

    def __init__(self, config: PeriodicConfig, arrays: dict[str, np.ndarray]):
        self._cfg = c = config
        need = _ARRAYS + (_SURFACE_ARRAYS if c.dim > 2 else ())
        missing = [k for k in need if k not in arrays]
        if missing:
            raise ValueError(f"periodic model: missing arrays {missing}")
        A = {k: np.asarray(arrays[k], dtype=np.float64) for k in need}
        K, S, D, m = c.harmonics, c.speed_harmonics, c.units, c.dim - 2
        shapes = {"coef": (2 * K + 1,), "speed": (2 * S + 1,), "C": (D, 2), "U": (D, m), "c": (m,)}
        for k in need:
            if A[k].shape != shapes[k]:
                raise ValueError(f"periodic model: array {k!r} has shape {A[k].shape}, expected {shapes[k]}")
            if not np.isfinite(A[k]).all():
                raise ValueError(f"periodic model: array {k!r} holds NaN/inf")
        if c.contraction != "off" and c.varsigma is None:
            raise ValueError("periodic model: contraction needs a number for varsigma")
        self.phi = Unbending.from_arrays(arrays, c.maps, c.map_harmonics, c.map_floor)
        self.arrays = {**A, **self.phi.arrays()}
        self._k = np.arange(1, K + 1, dtype=np.float64)
        self._ks = np.arange(1, S + 1, dtype=np.float64)
        self._p = np.asarray(c.star_centre, dtype=np.float64)
        coef, sp = A["coef"], A["speed"]
        # F(θ) = a0 + Re Σ_k (a_k − i b_k) e^{ikθ}: one complex dot product for one point; u(θ) the same
        self._Fw = coef[1:K + 1] - 1j * coef[K + 1:]
        self._Fwd = self._Fw * 1j * self._k
        self._powers = np.arange(1, max(K, S) + 1)
        self._M3 = np.zeros((3, max(K, S)), dtype=np.complex128)    # rows F − a0, F', u − s0 over e^{ikθ}
        self._M3[0, :K], self._M3[1, :K] = self._Fw, self._Fwd
        self._M3[2, :S] = sp[1:S + 1] - 1j * sp[S + 1:]
        self._a0, self._s0 = float(coef[0]), float(sp[0])
        if c.dim > 2:
            self._C, self._U, self._c = A["C"], A["U"], A["c"]
            self._isig = 1.0 / (2.0 * c.sigma ** 2)
            self._cc = (self._C * self._C).sum(1) * self._isig
            self._C2 = (2.0 * self._isig) * self._C.T.copy()      # y @ _C2 = 2 y·c_j / 2σ²
        self.centre = self.phi.invert(self._p[None])[0]          # c0 = Φ⁻¹(p): the unstable equilibrium

    dim = property(lambda self: self._cfg.dim)
    config = property(lambda self: asdict(self._cfg))
    settings = property(lambda self: self._cfg)

    @classmethod
    def from_arrays(cls, config: dict, arrays: dict[str, np.ndarray]) -> "PeriodicField":
        return cls(PeriodicConfig.from_dict(dict(config)), arrays)

    # -- g, ∇g, Hessian in closed form
    def _F(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F(θ), F'(θ), F''(θ)."""
        K, c, k = self._cfg.harmonics, self.arrays["coef"], self._k
        kt = theta[:, None] * k
        cs, sn = np.cos(kt), np.sin(kt)
        a, b = c[1:K + 1], c[K + 1:]
        return c[0] + cs @ a + sn @ b, sn @ (-k * a) + cs @ (k * b), -(cs @ (k * k * a) + sn @ (k * k * b))

    def _g(self, y: np.ndarray, hessian: bool):
        """g, ∇g (N, 2) and — star-shaped only (Φ = id) and when asked — the Hessian (N, 2, 2)."""
        if len(self.phi):
            x, J = self.phi.apply(y)
            g, qx, _ = self._star_g(x - self._p, False)
            return g, np.einsum("nji,nj->ni", J, qx), None
        return self._star_g(y - self._p, hessian)

    def _star_g(self, x: np.ndarray, hessian: bool):
        r2 = np.maximum((x * x).sum(-1), 1e-300)
        F, F1, F2 = self._F(np.arctan2(x[:, 1], x[:, 0]))
        E = np.exp(-2.0 * F)
        p = x @ _ROT.T                                   # J⊥ x = r² ∂θ/∂x
        u = x - F1[:, None] * p
        g, q = r2 * E, 2.0 * E[:, None] * u
        if not hessian:
            return g, q, None
        H = (-4.0 * E * F1 / r2)[:, None, None] * u[:, :, None] * p[:, None, :] + 2.0 * E[:, None, None] * (
            np.eye(2) - (F2 / r2)[:, None, None] * p[:, :, None] * p[:, None, :] - F1[:, None, None] * _ROT)
        return g, q, H

    def _units(self, y: np.ndarray) -> np.ndarray:
        """φ(y) (N, D), the surfaces' RBF units."""
        e = y @ self._C2
        e -= self._cc
        e -= (y * y).sum(1)[:, None] * self._isig               # = −|y − c_j|²/2σ²
        np.minimum(e, 0.0, out=e)
        return np.exp(e, out=e)

    def _u(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The speed profile u(θ) and u'(θ)."""
        S, s, k = self._cfg.speed_harmonics, self.arrays["speed"], self._ks
        kt = theta[:, None] * k
        cs, sn = np.cos(kt), np.sin(kt)
        a, b = s[1:S + 1], s[S + 1:]
        return s[0] + cs @ a + sn @ b, sn @ (-k * a) + cs @ (k * b)

    def _surface(self, y: np.ndarray, phi: np.ndarray):
        """h (N, m) and ∇h (N, m, 2)."""
        h = phi @ self._U + self._c
        grad = np.einsum("nj,jm,njk->nmk", phi, self._U, (self._C[None] - y[:, None]) * (2.0 * self._isig))
        return h, grad

    def _uncorrected(self, y: np.ndarray, need_J: bool):
        """f3, f4 (as above), g, q and — when ``need_J`` (star-shaped g) — λmax of J + Jᵀ,
        J = ∂(f3 + f4)/∂y."""
        c = self._cfg
        g, q, H = self._g(y, need_J)
        x = (self.phi.apply(y, jacobian=False)[0] if len(self.phi) else y) - self._p
        theta = np.arctan2(x[:, 1], x[:, 0])
        u, du_dtheta = self._u(theta)
        m = np.sqrt((q * q).sum(-1) + c.eps ** 2)
        tau = (q @ _ROT.T) / m[:, None]
        speed = c.direction * (c.v_min + _softplus(u))
        e = g - c.delta
        phi_e = e / np.sqrt(1 + e * e)
        f3 = speed[:, None] * tau
        f4 = -(phi_e * c.b / m)[:, None] * q
        if not need_J:
            return f3, f4, g, q, None
        # product rule; every (N, 2, 2) tensor is indexed [n, i, j] = ∂(component i)/∂y_j (Φ = id)
        r2 = np.maximum((x * x).sum(1), 1e-300)
        du = (du_dtheta / r2)[:, None] * (x @ _ROT.T)             # ∇θ = J⊥x / |x|²
        dm = np.einsum("ni,nij->nj", q, H) / m[:, None]
        dtau = np.einsum("ik,nkj->nij", _ROT, H) / m[:, None, None] - tau[:, :, None] * dm[:, None, :] / m[:, None, None]
        dspeed = (c.direction * _sigmoid(u))[:, None] * du
        dphi = (1 + e * e) ** -1.5
        n = q / m[:, None]
        dn = H / m[:, None, None] - n[:, :, None] * dm[:, None, :] / m[:, None, None]
        J = (tau[:, :, None] * dspeed[:, None, :] + speed[:, None, None] * dtau
             - n[:, :, None] * (c.b * dphi)[:, None, None] * q[:, None, :] - (phi_e * c.b)[:, None, None] * dn)
        S = J + J.transpose(0, 2, 1)
        lam = 0.5 * (S[:, 0, 0] + S[:, 1, 1]) + np.sqrt(0.25 * (S[:, 0, 0] - S[:, 1, 1]) ** 2 + S[:, 0, 1] ** 2)
        return f3, f4, g, q, lam

    def _planar(self, y: np.ndarray):
        """ż01 (N, 2) with the contraction correction of eq. 21'."""
        c = self._cfg
        f3, f4, g, q, lam = self._uncorrected(y, c.contraction != "off")
        if c.contraction == "off":
            return f3 + f4
        T = (q * (f3 + f4)).sum(-1) + (lam - c.varsigma) * g
        w = (T > 0).astype(np.float64) if c.contraction == "paper" else _sigmoid(T / c.temperature)
        return (1 - w * c.xi)[:, None] * f3 + (1 - w)[:, None] * f4

    def contraction_index(self, z: np.ndarray) -> np.ndarray:
        """(∇g·ż + λmax g)/g of the uncorrected flow: eq. 22 holds (T ≤ 0) where this is ≤ ς."""
        if len(self.phi):
            raise ValueError("periodic model: the contraction index needs the star-shaped g (maps 0)")
        z = self._check(z)
        y = z[:, :2]
        f3, f4, g, q, lam = self._uncorrected(y, True)
        return (q * (f3 + f4)).sum(-1) / g + lam

    def _check(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"periodic field: expected positions (N, {self.dim}), got shape {z.shape}")
        return z

    # -- Field protocol
    def velocity(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        if z.shape[0] == 1 and self._cfg.contraction == "off":
            return self.velocity_one(z[0])[None]
        y = z[:, :2]
        v = self._planar(y)
        if self.dim == 2:
            return v
        h, gh = self._surface(y, self._units(y))
        return np.concatenate([v, np.einsum("nki,ni->nk", gh, v) - self._cfg.gamma * (z[:, 2:] - h)], 1)

    def velocity_one(self, z: np.ndarray) -> np.ndarray:
        """``velocity`` for one point (d,) (contraction "off"): numpy for the units and the harmonics,
        plain floats for the 2-vectors — the serving path."""
        c = self._cfg
        y0, y1 = float(z[0]), float(z[1])
        x0, x1, j00, j01, j10, j11 = self.phi.apply_one(y0, y1)
        x0 -= float(self._p[0])
        x1 -= float(self._p[1])
        r2 = x0 * x0 + x1 * x1
        F, F1, u = self._a0, 0.0, self._s0
        if r2 > 0:
            r = math.sqrt(r2)
            dF, F1, du = (self._M3 @ (complex(x0 / r, x1 / r) ** self._powers)).real.tolist()   # over e^{ikθ}
            F, u = F + dF, u + du
        E = math.exp(-2.0 * F)
        g = r2 * E
        u0, u1 = x0 + F1 * x1, x1 - F1 * x0                   # x − F' J⊥x
        a0, a1 = 2.0 * E * u0, 2.0 * E * u1                   # ∇g★
        q0, q1 = j00 * a0 + j10 * a1, j01 * a0 + j11 * a1     # Jᵀ ∇g★
        m = math.sqrt(q0 * q0 + q1 * q1 + c.eps ** 2)
        t0, t1 = -q1 / m, q0 / m
        s = c.direction * (c.v_min + _softplus1(u))
        err = g - c.delta
        k4 = err / math.sqrt(1.0 + err * err) * c.b / m
        v0, v1 = s * t0 - k4 * q0, s * t1 - k4 * q1
        if self.dim == 2:
            return np.array([v0, v1])
        yv = np.asarray(z[:2], dtype=np.float64)
        e = self._C2.T @ yv
        e -= self._cc
        e -= (y0 * y0 + y1 * y1) * self._isig
        phi = np.exp(e)
        d = (self._C - yv) * (2.0 * self._isig)               # (D, 2)
        h = phi @ self._U + self._c
        gh = (self._U * phi[:, None]).T @ d                   # (m, 2)
        vz = gh @ np.array([v0, v1]) - c.gamma * (np.asarray(z[2:], dtype=np.float64) - h)
        return np.concatenate([[v0, v1], vz])

    def lyapunov(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        y = z[:, :2]
        g, _, _ = self._g(y, False)
        V = 0.5 * (g - self._cfg.delta) ** 2
        if self.dim > 2:
            V = V + 0.5 * ((z[:, 2:] - self._surface(y, self._units(y))[0]) ** 2).sum(-1)
        return V

    def lyapunov_grad(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        y = z[:, :2]
        g, q, _ = self._g(y, False)
        grad = (g - self._cfg.delta)[:, None] * q
        if self.dim == 2:
            return grad
        h, gh = self._surface(y, self._units(y))
        off = z[:, 2:] - h
        return np.concatenate([grad - np.einsum("nk,nki->ni", off, gh), off], 1)

    def g_grad(self, z: np.ndarray) -> np.ndarray:
        """∇g (N, 2) in the plane: zero only at the centre c0 (``learn check`` verifies it)."""
        return self._g(self._check(z)[:, :2], False)[1]

    def warp_jacobian_det(self, z: np.ndarray) -> np.ndarray:
        """det ∂Φ/∂y at the points' planar parts: > 0 everywhere by construction (checked too)."""
        return np.linalg.det(self.phi.apply(self._check(z)[:, :2])[1])

    # -- the learned cycle
    def cycle(self, n: int = 400) -> np.ndarray:
        """(n, d) points of the learned cycle g = δ (on the surfaces h_k), arclength-uniform, in the
        direction of travel. Exact: the cycle is Φ⁻¹ of the curve r = √δ·exp(F(θ)) about p."""
        theta = np.linspace(0.0, 2 * np.pi, 8192, endpoint=False)
        r = math.sqrt(self._cfg.delta) * np.exp(self._F(theta)[0])
        y = self.phi.invert(self._p + r[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1))
        if self._cfg.direction < 0:
            y = y[::-1]
        closed = np.vstack([y, y[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        u = np.linspace(0.0, s[-1], int(n), endpoint=False)
        pts = np.stack([np.interp(u, s, closed[:, j]) for j in range(2)], 1)
        if self.dim > 2:
            pts = np.concatenate([pts, self._surface(pts, self._units(pts))[0]], 1)
        return pts

    def period(self) -> float:
        """Time for one revolution along the learned cycle: ∮ ds / |ż|."""
        p = self.cycle(4096)
        mid = 0.5 * (p + np.roll(p, -1, axis=0))
        ds = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
        return float((ds / np.linalg.norm(self.velocity(mid), axis=1)).sum())


# ===================================================================== fitting
def _fourier_design(theta: np.ndarray, K: int) -> np.ndarray:
    kt = theta[:, None] * np.arange(1, K + 1)
    return np.concatenate([np.ones((len(theta), 1)), np.cos(kt), np.sin(kt)], 1)


def _fit_log_radius(x: np.ndarray, K: int, ridge: float = 1e-6, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least squares of log r = F(θ), a curvature-like ridge on high harmonics (k⁴) against
    ringing. ``weights`` (default 1): e.g. each sample's share of the angle, so that a stretch of
    the loop seen under a wide angle from the centre but sampled sparsely still holds F there."""
    theta, logr = np.arctan2(x[:, 1], x[:, 0]), 0.5 * np.log(np.maximum((x * x).sum(1), 1e-300))
    A = _fourier_design(theta, K)
    w = np.ones(len(x)) if weights is None else weights * (len(x) / weights.sum())
    k = np.arange(1, K + 1, dtype=np.float64)
    reg = ridge * len(x) * np.concatenate([[0.0], k ** 4, k ** 4])
    return np.linalg.solve((A * w[:, None]).T @ A + np.diag(reg), (A * w[:, None]).T @ logr)


def _angle_shares(parts: list[np.ndarray]) -> np.ndarray:
    """For consecutive samples (N_i, 2) of each part, about 0: the angle each sample covers
    (half the turn to each neighbour), floored at a tenth of the median."""
    out = []
    for x in parts:
        th = np.unwrap(np.arctan2(x[:, 1], x[:, 0]))
        step = np.abs(np.diff(th))
        share = 0.5 * (np.r_[step, step[-1:]] + np.r_[step[:1], step]) if len(step) else np.ones(len(x))
        out.append(share)
    w = np.concatenate(out)
    return np.maximum(w, 0.1 * np.median(w) + 1e-300)


def _on_cycle_mask(y: np.ndarray) -> np.ndarray:
    """Samples past the demo's first revolution about the centre (its approach to the cycle excluded);
    a demo with less than 1.5 revolutions keeps its last revolution."""
    ang = np.unwrap(np.arctan2(y[:, 1], y[:, 0]))
    travelled = np.abs(ang - ang[0])
    total = travelled[-1]
    if total >= 3 * np.pi:
        return travelled >= 2 * np.pi
    return travelled >= max(total - 2 * np.pi, 0.0)


def _one_revolution(x: np.ndarray, skip: float = 0.4) -> np.ndarray:
    """One revolution of the demo ``x`` (T, 2) past its first ``skip`` (the approach), found without a
    centre: from the sample at ``skip`` to its first return near it after going away (the whole tail
    if it never returns)."""
    tail = x[int(skip * len(x)):]
    size = float((tail.max(0) - tail.min(0)).max())
    d = np.linalg.norm(tail - tail[0], axis=1)
    away = np.nonzero(d > 0.3 * size)[0]
    if not len(away):
        return tail
    back = np.nonzero(d[away[0]:] < 0.1 * size)[0]
    if not len(back):
        return tail
    i = away[0] + back[0]
    j = i + int(np.argmin(d[i:i + max(3, (i // 4))]))      # the closest point of that return
    return tail[:j]


def _smooth_loop(loop: np.ndarray, n: int = 400, keep: int = 40) -> np.ndarray:
    """The closed polyline ``loop`` resampled by arclength to ``n`` points and low-passed (its first
    ``keep`` harmonics): the demonstrated loop without sensor noise, for Φ's construction."""
    size = float((loop.max(0) - loop.min(0)).max())
    dense = resample_closed(loop, size / 2000.0)
    seg = np.linalg.norm(np.diff(np.vstack([dense, dense[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], n, endpoint=False)
    closed = np.vstack([dense, dense[:1]])
    even = np.stack([np.interp(u, s, closed[:, j]) for j in range(2)], 1)
    spec = np.fft.rfft(even, axis=0)
    spec[keep + 1:] = 0.0
    return np.fft.irfft(spec, n=n, axis=0)


def _validated(z: list[np.ndarray], t: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if not z:
        raise DemoError("periodic fit: no demonstrations")
    d = int(np.asarray(z[0]).shape[1]) if np.asarray(z[0]).ndim == 2 else 0
    for i, (zi, ti) in enumerate(zip(z, t)):
        zi, ti = np.asarray(zi), np.asarray(ti)
        if zi.ndim != 2 or zi.shape[1] != d or d < 2:
            raise DemoError(f"periodic fit: demo {i} has shape {zi.shape}, expected (T, {max(d, 2)})")
        if zi.shape[0] < 3 or ti.shape != (zi.shape[0],):
            raise DemoError(f"periodic fit: demo {i} needs >= 3 samples with matching times")
        if not (np.isfinite(zi).all() and np.isfinite(ti).all()):
            raise DemoError(f"periodic fit: demo {i} holds NaN/inf")
        if (np.diff(ti) <= 0).any():
            raise DemoError(f"periodic fit: demo {i}: time not strictly increasing")
    return [np.asarray(zi, dtype=np.float64) for zi in z], [np.asarray(ti, dtype=np.float64) for ti in t]


def _softplus_inverse(s: np.ndarray) -> np.ndarray:
    return s + np.log(-np.expm1(-s))                 # log(e^s − 1), stable for large s


def fit_periodic(z: list[np.ndarray], t: list[np.ndarray], settings=None, progress: bool = True,
                 config: PeriodicConfig | None = None, max_samples: int = 4000) -> tuple[PeriodicField, dict]:
    """Fit the periodic DS to demos in normalised coordinates ``z`` (list of (T_i, d)), times ``t``.

    1. a point inside the loop, the demos' on-cycle parts (after each demo's first revolution) and
       the loop (the longest demo's last revolution, low-passed);
    2. Φ and the star centre p (``learn.unbend.unbend``: the identity when the loop is star-shaped);
    3. F by ridge least squares of the on-cycle samples' log-radius about p in Φ's coordinates;
    4. the speed floor v_min (a fraction of the slowest on-cycle speed), then the speed profile u(θ)
       so that v_min + softplus(u) is the demonstrated on-cycle speed along the level sets (ridge in u,
       then Gauss-Newton in slowness), and the surfaces h_k by ridge regression of the extra coordinates;
    5. b from the demos' approach: their normal speed ≈ φ(g − δ) b where they are off the cycle;
    6. (contraction requested without ς) ς just above the contraction index on the demos and the cycle.
    At most ``max_samples`` evenly strided samples enter the regressions (neighbouring samples at
    100 Hz carry the same information). ``settings`` is accepted for the common fit signature; the
    fit has no seed (nothing random) and no iterations. Returns the field and a dict of fit figures.
    """
    del settings, progress                      # deterministic and quick: nothing to seed or show
    z, t = _validated(z, t)
    d = z[0].shape[1]
    v = [np.gradient(zi, ti, axis=0) for zi, ti in zip(z, t)]
    wanted = PeriodicConfig.from_dict({**asdict(config or PeriodicConfig()), "dim": d})
    cfg = PeriodicConfig.from_dict({**asdict(wanted), "contraction": "off"})   # the switch comes last (6.)
    t0, c0_cpu = time.monotonic(), time.process_time()

    # 1. a point inside, the on-cycle samples, the loop
    loop = _smooth_loop(_one_revolution(max(z, key=len)[:, :2]))
    hub = interior_point(loop)
    revolutions = max(abs(np.diff(np.unwrap(np.arctan2(*(zi[:, :2] - hub)[:, ::-1].T))[[0, -1]]))[0]
                      for zi in z) / (2 * np.pi)
    masks = [_on_cycle_mask(zi[:, :2] - hub) for zi in z]
    y_on = np.concatenate([zi[m, :2] for zi, m in zip(z, masks)])
    if revolutions < 0.9 or len(y_on) < 2 * cfg.harmonics + 1:
        raise DemoError(f"periodic fit: the demos do not go round their centre ({revolutions:.2f} "
                        "revolutions at most; need at least one)")
    area = 0.5 * float(np.sum(loop[:, 0] * np.roll(loop[:, 1], -1) - np.roll(loop[:, 0], -1) * loop[:, 1]))
    direction = 1 if area >= 0 else -1

    # 2. Φ and the star centre
    phi_map, p, quality = unbend(loop)
    if quality <= 0:
        maps = f"{len(phi_map)} map{'' if len(phi_map) == 1 else 's'}"
        raise DemoError(f"periodic fit: the demonstrated loop could not be made star-shaped (quality "
                        f"{quality:.3f} after {maps}): the maps unbend one bay per side, and a loop with two "
                        "bays on one side (an S, a dumbbell), one that crosses itself or a spiral is beyond them")
    cfg = PeriodicConfig.from_dict({**asdict(cfg), "star_centre": tuple(p), "direction": direction,
                                    "maps": len(phi_map)})
    # 3. the cycle's shape
    parts = [phi_map.apply(zi[m, :2], jacobian=False)[0] - p for zi, m in zip(z, masks) if m.sum() > 1]
    coef = _fit_log_radius(np.concatenate(parts), cfg.harmonics, weights=_angle_shares(parts))

    # 4. speeds: v_min a fraction of the slowest demonstrated on-cycle speed (a floor, not a target)
    Z, Vel = np.concatenate(z), np.concatenate(v)
    on = np.concatenate(masks)
    sp_on = np.linalg.norm(Vel[on, :2], axis=1)
    v_min = float(max(0.3 * np.percentile(sp_on, 5), 1e-3 * np.median(sp_on)))
    stride = max(1, int(math.ceil(len(Z) / max_samples)))
    Zs, Vs, on_s = Z[::stride], Vel[::stride], on[::stride]
    D = min(cfg.units, len(Zs))
    S = cfg.speed_harmonics
    cfg = PeriodicConfig.from_dict({**asdict(cfg), "v_min": v_min, "units": D})
    blank = {"coef": coef, "speed": np.zeros(2 * S + 1), **phi_map.arrays()}
    if d > 2:
        blank.update(C=Zs[np.linspace(0, len(Zs) - 1, D).round().astype(int), :2], U=np.zeros((D, d - 2)),
                     c=np.zeros(d - 2))
    field = PeriodicField(cfg, blank)
    Ys = Zs[:, :2]
    g, q, _ = field._g(Ys, False)
    qn = np.linalg.norm(q, axis=1)
    m = np.sqrt(qn ** 2 + cfg.eps ** 2)
    that = (q @ _ROT.T) / np.maximum(qn, 1e-300)[:, None]            # unit tangent of the level set
    # the speed along the level set the flow must have: |f3| = (v_min + softplus(u)) |q|/m
    along = (direction * (that * Vs[:, :2]).sum(1) * m / np.maximum(qn, 1e-300))[on_s]
    xs = (phi_map.apply(Ys[on_s], jacobian=False)[0] - p)
    A = _fourier_design(np.arctan2(xs[:, 1], xs[:, 0]), S)
    k = np.arange(1, S + 1, dtype=np.float64)
    reg = cfg.ridge * len(A) * np.concatenate([[0.0], k ** 2, k ** 2])      # against ringing between samples
    floor = v_min + 0.02 * float(np.median(sp_on))
    sol = np.linalg.solve(A.T @ A + np.diag(reg), A.T @ _softplus_inverse(np.maximum(along, floor) - v_min))
    # ... then Gauss-Newton on the slowness 1/speed weighted by the speed (= by arclength), so that the
    # period ∮ ds / speed is what comes out right; in u alone the fit is slow (the demos' speeds are
    # finite differences of noisy positions, softplus⁻¹ is concave: Jensen)
    goal = np.maximum(along, floor)
    wt = np.sqrt(goal)
    scale = float(np.median(goal)) ** -3                 # keeps the ridge in the units of the first fit

    def gauss_newton(sol: np.ndarray, goal: np.ndarray, steps: int) -> np.ndarray:
        for _ in range(steps):
            u = A @ sol
            s_hat = v_min + _softplus(u)
            res = wt * (1.0 / goal - 1.0 / s_hat)
            J = (wt * _sigmoid(u) / s_hat ** 2)[:, None] * A             # ∂res/∂sol
            sol = sol - np.linalg.solve(J.T @ J + scale * np.diag(reg), J.T @ res + scale * reg * sol)
        return sol

    sol = gauss_newton(sol, goal, 5)
    # the period itself: where the loop is sharp the profile cannot follow every slow-down, so the
    # speeds are scaled (twice) until the learned period is the demonstrated one, measured from the
    # demos' returns to one point of the loop
    demo_period = _loop_period(z, t, loop)
    for _ in range(2 if math.isfinite(demo_period) else 0):
        ratio = PeriodicField(cfg, {**blank, "speed": sol}).period() / demo_period
        goal = goal * ratio
        sol = gauss_newton(sol, goal, 3)
    arrays = {**blank, "speed": sol}
    if d > 2:
        P = field._units(Ys)
        B = np.concatenate([P, np.ones((len(P), 1))], 1)
        lam = cfg.ridge * len(B)
        Sol = np.linalg.solve(B.T @ B + lam * np.eye(D + 1), B.T @ Zs[:, 2:])
        arrays.update(U=Sol[:D], c=Sol[D])

    # 5. b from the demos' approach: normal speed ≈ −φ(g − δ) b where the demos are off the cycle
    vn = -(Vs[:, :2] * q).sum(1) / np.maximum(qn, 1e-300)
    e = g - cfg.delta
    off = np.abs(e) > 0.1
    est = vn[off] * np.sqrt(1 + e[off] ** 2) / e[off]
    b0 = float(np.clip(np.median(est), 0.05, 50.0)) if off.sum() > 10 else 1.0
    cfg = PeriodicConfig.from_dict({**asdict(cfg), "b": b0})

    # 6. the contraction switch, if asked for; ς = None: just above the contraction index seen on the
    # demos and the cycle, so eq. 22 holds where the data lives and the switch acts only off it
    field = PeriodicField(cfg, arrays)
    if wanted.contraction != "off":
        varsigma = wanted.varsigma
        if varsigma is None:
            index = field.contraction_index(np.concatenate([Z, field.cycle(512)]))
            varsigma = float(np.max(index) + 5.0 * cfg.temperature)
        cfg = PeriodicConfig.from_dict({**asdict(cfg), "contraction": wanted.contraction, "varsigma": varsigma})
        field = PeriodicField(cfg, arrays)

    pred = field.velocity(Z)
    x_on = phi_map.apply(y_on, jacobian=False)[0] - p
    info = {"train_seconds": time.monotonic() - t0, "cpu_seconds": time.process_time() - c0_cpu,
            "iterations": 0, "loss": float(np.mean(((pred - Vel) ** 2).sum(1)) / np.mean((Vel ** 2).sum(1))),
            "vrmse": float(np.sqrt(((pred - Vel) ** 2).sum(1).mean())),
            "cycle_rms": float(np.sqrt(np.mean((0.5 * np.log(field._star_g(x_on, False)[0])) ** 2))),
            "period": field.period(), "demo_period": demo_period,
            "direction": direction, "centre": field.centre.tolist(), "star_quality": quality,
            "maps": len(phi_map), "v_min": v_min, "b": b0,
            "contraction": cfg.contraction, "varsigma": cfg.varsigma}
    return field, info


def _loop_period(z: list[np.ndarray], t: list[np.ndarray], loop: np.ndarray) -> float:
    """The demonstrated period: each demo's samples near the loop (within 5 % of its size, past its
    first half revolution) projected onto the loop's arclength phase, the phase's rate by least squares,
    one period per demo, averaged weighted by the time each demo spent on the loop."""
    from scipy.spatial import cKDTree

    n = len(loop)
    size = float((loop.max(0) - loop.min(0)).max())
    tree = cKDTree(loop)
    periods, weights = [], []
    for zi, ti in zip(z, t):
        dist, idx = tree.query(zi[:, :2])
        revs = np.unwrap(2 * np.pi * idx / n) / (2 * np.pi)
        keep = (dist < 0.05 * size) & (np.abs(revs - revs[0]) >= 0.5)
        if keep.sum() < 10 or np.ptp(revs[keep]) < 0.5:
            continue
        slope = np.polyfit(ti[keep], revs[keep], 1)[0]
        periods.append(1.0 / abs(slope))
        weights.append(float(np.ptp(ti[keep])))
    return float(np.dot(periods, weights) / np.sum(weights)) if periods else math.nan


__all__ = ["PeriodicConfig", "PeriodicField", "fit_periodic", "CONTRACTION_FORMS"]
