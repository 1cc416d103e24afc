"""Point-to-point stable dynamical system (paper eq. 9–15), made well-posed (DESIGN §2). Numpy only.

Coordinates are normalised: target at the origin, data in about [-1, 1]; time is not normalised.
With ``r = |z|``, ``u = z / r`` and the saturation ``S(r) = 1/√(1 + r²/R²)``::

    φ_j(z) = exp(−|z − c_j|² / 2σ_j²)                   RBF units centred on demo samples c_j
    f̃(z)   = Wᵀ (φ(z) − ψ(z) φ(0)) − k S(r) z           proposal network; f̃(0) = 0       (hole 2)
    ψ(z)   = exp(−|z|² / 2L²)                            the offset's reach: local to the target, so far from
                                                         the units and the target f̃ is the linear prior alone
    G(u)   = softplus(aᵀ cos(Ω u + b)),  V = (G(u) + δ) r²    Lyapunov shape on the direction u
    s      = ∇V · f̃,   τ = τ₀ |∇V| |f̃|                  (the switch's softness, scale-free)
    n(s)   = (1 + γ) τ softplus(s / τ)                   ≈ (1 + γ) max(s, 0)
    β(z)   = 2κ V [1/(1 + r²/ρ²) + η S(r) / (1 + Σ_j φ_j(z) / N₀)]
    ż      = f̃ − (n(s) + β) ∇Vᵀ / |∇V|²                                               (eq. 13–15)

i.e. ``f1 = R1 f̃`` (tangent to the level set) plus a normal part whose rate replaces the proposal's
own ``s``: where the proposal already descends V (s ≪ 0) ż ≈ f̃ − β∇V/|∇V|² keeps its speed;
where it would climb (s > 0) the normal part is reflected, ``V̇ ≈ −γ s``. For every z ≠ 0

    V̇ = s − n(s) − β ≤ τ [γ ln γ − (1 + γ) ln(1 + γ)] − β < −β < 0

(the maximum over s of ``s − (1+γ) τ softplus(s/τ)`` is reached at ``σ(s/τ) = 1/(1+γ)``).

Hole 1: β vanishes at the target like r², so ż is continuous with ż(0) = 0. β is also a rate floor:
near the target V decays at least like e^(−2κt); away from the demos (where the units' summed
activation Σφ is small) at least like e^(−2κηS(r)t), so starts the demos never visited still arrive.
Hole 3 (no spurious critical point of V) is closed by structure: G depends on the direction only,
so ``∇V·z = 2 (G + δ) r² > 0`` for every z ≠ 0 (``∇V = 2(G+δ) z + r (I − u uᵀ) ∇_u G``). V is C¹,
∇V(0) = 0, V ≥ δ r² is radially unbounded: globally asymptotically stable. The price is that all
level sets of V are scaled copies of one star-shaped surface: a motion must cross every ray from the
target once, inwards. Where demos do not (they come round to the target from behind), the field is
written in twisted coordinates z′ = Φ(z) = Q(c r) z (``learn.twist``, ``twist`` = c): every formula
above is of z′, and ż = J⁻¹ ż′(Φ(z)), V(z) = V′(Φ(z)), conjugate through the diffeomorphism Φ, with
the same guarantees (|Φ(z)| = |z|; ∇V = Jᵀ∇V′ vanishes only at the target).

Speed is bounded on bounded sets and grows at most like ``k R + Σ|W| + κ(1 + η) R`` far away.

Fitting (``fit_discrete``), all closed form or full-batch quasi-Newton:
1. W by ridge regression (a few λ) of the demo velocities plus ``k S(r) z`` on φ − ψ φ(0) (k from a
   least-squares linear fit, floored), with "pull-back" samples: demo points displaced across the motion by
   ``aug`` whose target velocity steers back with gain ``pull`` (a tube that contracts onto the demos);
2. a by L-BFGS (analytic gradient) on ``mean max(cos(∇V, v) + m, 0)² + λ|a|²``: the level sets of V
   are cut across by the demonstrated velocities v with a margin m, so the projection rarely acts;
   one a per frequency scale of Ω and margin m;
3. of the (λ, Ω scale, m) candidates, the one whose RK4 reproductions from the demos' starts stay
   closest to the demos (mean squared position error) is kept;
4. its W is polished by a few Gauss-Newton steps on the reproductions' position error (the
   sensitivities ∂x̂/∂W carried through the rollout by the linearised step) plus the ridge objective
   of 1, from the demos' starts and from jittered copies of them (so starts beside the demos
   improve too, not only the demos' own).
5. demos that meet a ray of the target again further out are fitted once more (1–4) in the least
   twisted coordinates in which they do not; the twisted field is kept if its reproductions (in z)
   track the demos clearly better (rms error at most ``TWIST_GAIN`` of the star field's).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from operator import mul
from typing import Callable, Sequence

import numpy as np

from learn import lbfgs
from learn.twist import Twist, candidate_twists

try:
    from learn._discrete_point import PointQuery     # built from learn/discrete_point.c by `pip install`
except ImportError:                                  # no C compiler where it was installed: the numpy path
    PointQuery = None

COMPILED_QUERY = PointQuery is not None   # whether velocity_point and velocity run compiled
_TINY = float(np.finfo(np.float64).tiny)
TWIST_GAIN = 0.9     # a twisted field is kept when its reproductions' rms error is at most this share of the star one's


@dataclass
class DiscreteConfig:
    dim: int = 2
    centres: tuple[int, ...] = (400, 60)       # RBF units of the proposal network, per width ...
    sigmas: tuple[float, ...] = (0.07, 0.3)    # ... (normalised units): fine detail and a smooth flow around it
    ridges: tuple[float, ...] = (1e-5, 3e-5)   # ridge λ·N on W: one candidate each
    aug: float = 0.02             # pull-back samples: displacement across the motion (normalised units)
    pull: float = 5.0             # ... and their steering gain back onto the demo (1/s)
    aug_copies: int = 2
    k: float = 1.0                # linear prior gain k (1/s); set by the fit
    k_min: float = 0.1
    R: float = 2.0                # saturation radius of the far field
    g_features: int = 32          # cosine units of G
    g_bandwidths: tuple[float, ...] = (2.0, 3.0)   # std of their frequencies Ω: one candidate V each
    g_margins: tuple[float, ...] = (0.5, 0.2)   # m: wanted cos(∇V, v) ≤ −m on the demos; one candidate V each
    g_ridge: float = 1e-4
    g_iterations: int = 200       # L-BFGS iterations for G
    delta: float = 0.1            # δ in V = (G + δ) r²
    tau: float = 0.01             # τ₀: softness of the normal switch
    gamma: float = 0.1            # γ: reflection of an ascending proposal
    kappa: float = 1.0            # κ: rate floor (1/s)
    rho: float = 0.1              # ρ: width of the floor at the target
    eta: float = 1.0              # η: floor away from the demos ...
    n0: float = 0.3               # ... where Σφ ≪ N₀
    offset_width: float = 0.2     # L: the offset W^T φ(0) that pins f̃(0) = 0 fades as ψ = exp(−|z|²/2L²)
                                  # (inf: it acts everywhere, as in model files written before the key existed)
    polish: int = 3               # Gauss-Newton steps of W on the RK4 reproductions' position error ...
    polish_alpha: float = 10.0    # ... plus this weight × the ridge objective of step 1
    polish_stride: int = 8        # ... reproductions compared with every polish_stride-th demo sample
    polish_jitter: float = 0.02   # ... also from each demo's start moved this far (normalised) ...
    polish_copies: int = 2        # ... this many times (held-out starts: not only the demos' own)
    twist: float = 0.0            # c of the twist Φ(z) = Q(c r) z the field is written in (learn.twist); 0: none
    twist_axis: tuple[float, ...] = ()   # ... its unit axis in 3-D (chosen by the fit from the demos)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("g_bandwidths", "g_margins", "centres", "sigmas", "ridges", "twist_axis"):
            d[k] = list(d[k])
        if math.isinf(d["offset_width"]):
            d["offset_width"] = None            # JSON has no infinity
        if d["twist"] == 0.0:                   # untwisted: the keys of model files written before the twist
            del d["twist"], d["twist_axis"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DiscreteConfig":
        d = dict(d)
        if "g_margin" in d and "g_margins" not in d:    # model files written before the margin had candidates
            d["g_margins"] = [d.pop("g_margin")]
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"discrete model config: unknown keys {sorted(unknown)}")
        if d.get("offset_width", None) is None:     # absent (older model files) or written as None: everywhere
            d["offset_width"] = math.inf
        for k, typ in (("g_bandwidths", float), ("g_margins", float), ("centres", int), ("sigmas", float),
                       ("ridges", float), ("twist_axis", float)):
            if k in d:
                d[k] = tuple(typ(x) for x in d[k])
        return cls(**d)


def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class DiscreteField:
    """The model (the ``learn.motion.Field`` protocol): closed-form V, ∇V and ż, no autograd."""

    ARRAYS = ("C", "S", "W", "Om", "b", "a")

    def __init__(self, config: DiscreteConfig, arrays: dict[str, np.ndarray]):
        self.cfg = c = config
        self.dim = d = c.dim
        try:
            A = {k: np.asarray(arrays[k], np.float64) for k in self.ARRAYS}
        except KeyError as e:
            raise ValueError(f"discrete model: missing array {e.args[0]!r}") from None
        D, Dg = len(A["C"]), len(A["Om"])
        want = {"C": (D, d), "S": (D,), "W": (D, d), "Om": (Dg, d), "b": (Dg,), "a": (Dg,)}
        for k, shape in want.items():
            if A[k].shape != shape:
                raise ValueError(f"discrete model: array {k!r} has shape {A[k].shape}, expected {shape}")
            if not np.isfinite(A[k]).all():
                raise ValueError(f"discrete model: array {k!r} holds NaN/inf")
        if not (np.all(A["S"] > 0) and c.delta > 0 and c.tau > 0 and c.gamma >= 0 and c.kappa > 0 and c.rho > 0
                and c.R > 0 and c.n0 > 0 and c.eta >= 0 and c.k >= 0):
            raise ValueError("discrete model: config constants out of range")
        self.arrays = A
        self.config = c.to_dict()
        self._C, self._W, self._Om, self._b, self._a = A["C"], A["W"], A["Om"], A["b"], A["a"]
        self._cc = (self._C * self._C).sum(1)
        self._isig = 1.0 / (2.0 * A["S"] ** 2)              # per unit
        self._phi0 = np.exp(-self._cc * self._isig)
        if not c.offset_width > 0:                          # NaN, 0 or negative: a tampered or foreign file
            raise ValueError(f"discrete model: offset_width must be > 0 (or null), got {c.offset_width}")
        self._offset_rate = 0.0 if math.isinf(c.offset_width) else 0.5 / c.offset_width ** 2   # ψ = exp(−r² rate)
        self._aOm = self._a[:, None] * self._Om           # (Dg, d): ∇_u a = (a ⊙ χ')ᵀ Ω
        self._cc1 = self._cc * self._isig                  # the batch path: e = z C2 − cc1 − |z|² isig
        self._C2 = ((2.0 * self._isig)[:, None] * self._C).T.copy()
        # one point (the serving path): three products give every unit layer, the d-vectors are plain floats
        #   [e; arg; arg − π/2] = P · [z, r², 1, u]     e_j = −|z − c_j|²/2σ_j², arg = Ω u + b, cos(arg − π/2) = sin(arg)
        #   [Wᵀ(φ − ψ φ(0)); Σφ] = [W 1]ᵀ φ − [ψ Wᵀφ(0); 0]
        #   [aᵀ cos(arg); −∇_u a] = Q · cos([arg; arg − π/2])
        D, F = len(self._C), len(self._b)
        self._D = D
        P = np.zeros((D + 2 * F, 2 * d + 2))
        P[:D, :d] = self._C2.T                                  # 2 z·c_j / 2σ_j²
        P[:D, d] = -self._isig                                  # − |z|² / 2σ_j²
        P[:D, d + 1] = -self._cc1                               # − |c_j|² / 2σ_j²
        P[D:, d + 1] = np.concatenate([self._b, self._b - 0.5 * np.pi])
        P[D:, d + 2:] = np.vstack([self._Om, self._Om])
        self._P = P
        self._Wsum = np.hstack([self._W, np.ones((D, 1))])
        self._ft0 = (self._phi0 @ self._W).tolist()
        Q = np.zeros((1 + d, 2 * F))
        Q[0, :F], Q[1:, F:] = self._a, self._aOm.T
        self._Q = Q.T.copy()
        self.compiled = PointQuery is not None and d <= 64   # whether velocity_point runs compiled (C arrays: d ≤ 64)
        self._star_point = self.velocity_point_numpy
        if self.compiled:
            self._star_point = PointQuery(d, D, F, self._P.tobytes(), self._Wsum.tobytes(), self._Q.tobytes(),
                                          np.asarray(self._ft0).tobytes(),
                                          (c.k, c.delta, c.tau, c.gamma, c.kappa, c.rho, c.eta, c.n0, c.R,
                                           self._offset_rate))
        # the twist (learn.twist): every formula above is of the twisted coordinates z′ = Φ(z); the Field
        # protocol's methods below answer in z. A bad rate or axis in a model file raises ValueError here.
        self.twist = None if c.twist == 0.0 else Twist(c.twist, d, c.twist_axis)
        self._point = self._star_point if self.twist is None else self._twisted_point

    @classmethod
    def from_arrays(cls, config: dict, arrays: dict[str, np.ndarray]) -> "DiscreteField":
        return cls(DiscreteConfig.from_dict(dict(config)), arrays)

    def __reduce__(self):
        """Pickled (the figure's process) as its config and arrays; the compiled query is rebuilt from them."""
        return DiscreteField.from_arrays, (self.config, self.arrays)

    # -- pieces, batched (N, d)
    def _units(self, z: np.ndarray) -> np.ndarray:
        """φ(z) (N, D); in place on one (N, D) buffer (this is most of the batch cost)."""
        e = z @ self._C2                                    # 2 z·c_j / 2σ²
        e -= self._cc1
        e -= (z * z).sum(1)[:, None] * self._isig          # = −|z − c_j|² / 2σ_j²
        np.minimum(e, 0.0, out=e)
        return np.exp(e, out=e)

    def _features(self, phi: np.ndarray, rr: np.ndarray) -> np.ndarray:
        """φ(z) − ψ(z) φ(0) (N, D), ψ = exp(−|z|²/2L²): what W multiplies in f̃ (and ∂ż/∂W, and step 1's rows)."""
        return phi - np.exp(-rr * self._offset_rate)[:, None] * self._phi0

    def _proposal(self, z: np.ndarray, features: np.ndarray, rr: np.ndarray) -> np.ndarray:
        sat = 1.0 / np.sqrt(1.0 + rr / self.cfg.R ** 2)
        return features @ self._W - (self.cfg.k * sat)[:, None] * z

    def _V_grad(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """V (N,), ∇V (N, d), r² (N,)."""
        rr = (z * z).sum(1)
        inv_r = 1.0 / np.sqrt(rr + _TINY)
        u, r = z * inv_r[:, None], rr * inv_r              # r exactly 0 at z = 0
        arg = u @ self._Om.T + self._b
        pre = np.cos(arg) @ self._a
        G = _softplus(pre)
        gu = (-np.sin(arg)) @ self._aOm                    # ∇_u (aᵀ cos(Ω u + b)), (N, d)
        gu -= (gu * u).sum(1)[:, None] * u                 # (I − u uᵀ)
        k = G + self.cfg.delta
        grad = 2.0 * k[:, None] * z + (r * _sigmoid(pre))[:, None] * gu
        return k * rr, grad, rr

    def _velocity(self, z: np.ndarray, with_dW: bool = False):
        """ż (N, d); ``with_dW`` also ∂ż/∂W[j, :] = (φ_j − ψ φ_j(0)) M as (ż, φ − ψ φ(0), M), with
        M = I − n'(s) ∇V∇Vᵀ/|∇V|² (N, d, d) (the switch's softness τ held fixed)."""
        c = self.cfg
        V, gV, rr = self._V_grad(z)
        phi = self._units(z)
        features = self._features(phi, rr)
        ft = self._proposal(z, features, rr)
        gg = (gV * gV).sum(1) + _TINY
        s = (gV * ft).sum(1)
        tau = c.tau * np.sqrt(gg) * np.sqrt((ft * ft).sum(1)) + _TINY
        n = (1.0 + c.gamma) * tau * _softplus(s / tau)
        sat = 1.0 / np.sqrt(1.0 + rr / c.R ** 2)
        beta = 2.0 * c.kappa * V * (1.0 / (1.0 + rr / c.rho ** 2) + c.eta * sat / (1.0 + phi.sum(1) / c.n0))
        zdot = ft - ((n + beta) / gg)[:, None] * gV
        if not with_dW:
            return zdot
        dn = (1.0 + c.gamma) * _sigmoid(s / tau)
        M = np.eye(self.dim)[None] - (dn / gg)[:, None, None] * gV[:, :, None] * gV[:, None, :]
        return zdot, features, M

    def velocity_point(self, z: Sequence[float]) -> tuple[float, ...]:
        """ż for one point given and returned as plain floats: the serving path. ``_velocity`` runs compiled
        (``learn/discrete_point.c``, the same arithmetic on the same matrices) where that extension was built
        (:data:`COMPILED_QUERY`), else :meth:`velocity_point_numpy`; a twisted field wraps it in Φ and J⁻¹."""
        return self._point(z)

    def _twisted_point(self, z: Sequence[float]) -> tuple[float, ...]:
        zt, at = self.twist.point(z)
        return self.twist.pull_velocity_point(at, self._star_point(zt))

    def velocity_point_numpy(self, z: Sequence[float]) -> tuple[float, ...]:
        """``_velocity`` of one point of the field's own (twisted) coordinates, in numpy: the unit layers in three
        products (see ``__init__``), the d-vectors in plain floats (a numpy call on a 3-vector costs more than its
        arithmetic)."""
        c, D = self.cfg, self._D
        zl = [float(x) for x in z]
        r = math.hypot(*zl)
        if r == 0.0:
            return (0.0,) * self.dim
        rr = r * r
        m = self._P @ np.array([*zl, rr, 1.0, *(x / r for x in zl)])
        phi = np.exp(m[:D])                                  # e ≤ 0 up to round-off
        *ft, sum_phi = (phi @ self._Wsum).tolist()
        pre, *gu = (np.cos(m[D:]) @ self._Q).tolist()        # aᵀ cos(arg), −∇_u a
        gu_u = sum(map(mul, gu, zl)) / rr                    # (gu·u)/r
        G = pre + math.log1p(math.exp(-pre)) if pre > 0 else math.log1p(math.exp(pre))
        k = G + c.delta
        sg = r / (1.0 + math.exp(-pre)) if pre > -700 else 0.0
        sat = 1.0 / math.sqrt(1.0 + rr / c.R ** 2)
        lin = c.k * sat
        grad = [2.0 * k * x - sg * (g - gu_u * x) for x, g in zip(zl, gu)]
        psi = math.exp(-rr * self._offset_rate)
        ft = [f - psi * f0 - lin * x for f, f0, x in zip(ft, self._ft0, zl)]
        gg = sum(map(mul, grad, grad)) + _TINY
        s = sum(map(mul, grad, ft))
        tau = c.tau * math.sqrt(gg) * math.hypot(*ft) + _TINY
        x = s / tau
        n = (1.0 + c.gamma) * tau * (x + math.log1p(math.exp(-x)) if x > 0 else math.log1p(math.exp(x)))
        beta = 2.0 * c.kappa * k * rr * (1.0 / (1.0 + rr / c.rho ** 2) + c.eta * sat / (1.0 + sum_phi / c.n0))
        scale = (n + beta) / gg
        return tuple(f - scale * g for f, g in zip(ft, grad))

    def velocity_one(self, z: np.ndarray) -> np.ndarray:
        """``_velocity`` for one point (d,) as an array."""
        return np.array(self._point(z.tolist()))

    def _check(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"discrete model: expected points of shape (N, {self.dim}), got {z.shape}")
        return z

    # -- Field protocol (in z: through the twist, if any)
    def velocity(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        if z.shape[0] == 1:
            return self.velocity_one(z[0])[None]
        if self.twist is None:
            return self._star_velocity(z)
        return self.twist.pull_velocity(z, self._star_velocity(self.twist.forward(z)))

    def _star_velocity(self, z: np.ndarray) -> np.ndarray:
        if self.compiled:           # ~2 µs a point (460 units), numpy 2.5–10 µs a point at every batch size
            out = np.empty_like(z, order="C")
            self._star_point.many(np.ascontiguousarray(z), out)
            return out
        return self._velocity(z)

    def lyapunov(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        return self._V_grad(z if self.twist is None else self.twist.forward(z))[0]

    def lyapunov_grad(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        if self.twist is None:
            return self._V_grad(z)[1]
        return self.twist.pull_gradient(z, self._V_grad(self.twist.forward(z))[1])

    def radial_cosine(self, z: np.ndarray) -> np.ndarray:
        """cos(∇V′(z′), z′) at z′ = Φ(z) (cos(∇V, z) without a twist): positive off the target, because V′ grows
        along every ray of the field's own coordinates; with Φ a diffeomorphism, ∇V = Jᵀ∇V′ ≠ 0 there, so the target
        is V's only critical point (hole 3). A twisted V need not grow along the rays of z itself."""
        z = self._check(z)
        zt = z if self.twist is None else self.twist.forward(z)
        g = self._V_grad(zt)[1]
        return np.einsum("ij,ij->i", g, zt) / np.maximum(np.linalg.norm(g, axis=1) * np.linalg.norm(zt, axis=1), 1e-300)

    def proposal(self, z: np.ndarray) -> np.ndarray:
        """f̃(z): the proposal network alone (before the Lyapunov projection)."""
        z = self._check(z)
        zt = z if self.twist is None else self.twist.forward(z)
        rr = (zt * zt).sum(1)
        ft = self._proposal(zt, self._features(self._units(zt), rr), rr)
        return ft if self.twist is None else self.twist.pull_velocity(z, ft)


# -- fitting ----------------------------------------------------------------------------------

def _checked_demos(z: list[np.ndarray], t: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if len(z) == 0:
        raise ValueError("fit_discrete: no demonstrations")
    if len(z) != len(t):
        raise ValueError(f"fit_discrete: {len(z)} position arrays but {len(t)} time arrays")
    zs = [np.asarray(a, np.float64) for a in z]
    ts = [np.asarray(a, np.float64).reshape(-1) for a in t]
    dim = zs[0].shape[1] if zs[0].ndim == 2 else -1
    for i, (a, b) in enumerate(zip(zs, ts)):
        if a.ndim != 2 or a.shape[1] != dim or dim < 1:
            raise ValueError(f"fit_discrete: demo {i} has shape {a.shape}, expected (n, {dim})")
        if len(a) < 2 or len(b) != len(a):
            raise ValueError(f"fit_discrete: demo {i} needs >= 2 samples with one time each "
                             f"(got {len(a)} positions, {len(b)} times)")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ValueError(f"fit_discrete: demo {i} contains NaN or infinite values")
        if np.any(np.diff(b) <= 0):
            raise ValueError(f"fit_discrete: demo {i} times are not strictly increasing")
    return zs, ts


def _pull_back_samples(X: np.ndarray, Y: np.ndarray, c: DiscreteConfig,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Demo points displaced across the motion by ~aug, with velocities that steer back (gain pull)."""
    vhat = Y / (np.linalg.norm(Y, axis=1, keepdims=True) + 1e-12)
    xs, ys = [X], [Y]
    for _ in range(c.aug_copies):
        e = rng.normal(size=X.shape) * c.aug
        e -= (e * vhat).sum(1)[:, None] * vhat                 # across the motion only
        xs.append(X + e)
        ys.append(Y - c.pull * e)
    return np.concatenate(xs), np.concatenate(ys)


def _ridge_normal_equations(field: DiscreteField, Xa: np.ndarray, Ya: np.ndarray,
                            block: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """PᵀP and PᵀT of step 1's ridge regression: rows P = φ(x) − ψ(x) φ(0) and targets T = y + k S(r) x over the
    samples (x, y), summed over blocks of rows so that P (samples × units) is never held whole."""
    k, R = field.cfg.k, field.cfg.R
    D, d = len(field._phi0), field.dim
    PtP, PtY = np.zeros((D, D)), np.zeros((D, d))
    for i in range(0, len(Xa), block):
        x, y = Xa[i:i + block], Ya[i:i + block]
        rr = (x * x).sum(1)
        P = field._features(field._units(x), rr)
        sat = 1.0 / np.sqrt(1.0 + rr / R ** 2)
        PtP += P.T @ P
        PtY += P.T @ (y + (k * sat)[:, None] * x)
    return PtP, PtY


def _fit_shape(X: np.ndarray, Y: np.ndarray, c: DiscreteConfig, Om: np.ndarray, b: np.ndarray, margin: float,
               max_iter: int) -> tuple[np.ndarray, int, float]:
    """L-BFGS on mean max(cos(∇V, v) + m, 0)² + λ|a|² over a (analytic gradient)."""
    rr = (X * X).sum(1)
    r = np.sqrt(rr)
    u = X / r[:, None]
    vhat = Y / (np.linalg.norm(Y, axis=1, keepdims=True) + 1e-12)
    arg = u @ Om.T + b
    chi, chid = np.cos(arg), -np.sin(arg)                       # (N, Dg)
    n = len(X)

    def objective(a: np.ndarray) -> tuple[float, np.ndarray]:
        pre = chi @ a
        G, sg = _softplus(pre), _sigmoid(pre)
        Mc = (chid * a) @ Om                                    # Ωᵀ(a ⊙ χ'), (N, d)
        Mc -= (Mc * u).sum(1)[:, None] * u                      # P_u
        g = 2 * (G + c.delta)[:, None] * X + (r * sg)[:, None] * Mc
        gn = np.linalg.norm(g, axis=1) + 1e-300
        cos = (g * vhat).sum(1) / gn
        h = np.maximum(cos + margin, 0.0)
        e = (2.0 / n) * h[:, None] * (vhat - cos[:, None] * g / gn[:, None]) / gn[:, None]   # dL/d∇V
        Pe = e - (e * u).sum(1)[:, None] * u
        grad = (chi.T @ ((e * X).sum(1) * 2 * sg + (e * Mc).sum(1) * r * sg * (1 - sg))
                + (chid * (Pe @ Om.T)).T @ (r * sg) + 2 * c.g_ridge * a)
        return float((h * h).mean() + c.g_ridge * a @ a), grad

    res = lbfgs.minimize(objective, np.zeros(len(Om)), max_iter=max_iter, ftol=1e-12, gtol=1e-9)
    return res.x, res.nit, res.fun


def _every(ts: list[np.ndarray], stride: int) -> list[np.ndarray]:
    """Indices of every ``stride``-th sample of each demo, its last sample always kept."""
    return [np.unique(np.r_[np.arange(0, len(t), stride), len(t) - 1]) for t in ts]


def _reproduction_error(field: DiscreteField, zs: list[np.ndarray], ts: list[np.ndarray],
                        stride: int = 8) -> float:
    """Mean squared position error of RK4 reproductions from the demos' starts (every stride-th sample)."""
    from learn.rollout import reproduce_all

    sub = _every(ts, stride)
    with np.errstate(all="ignore"):
        rep = reproduce_all(field.velocity, [t[i] for t, i in zip(ts, sub)], [z[0] for z in zs])
    err = np.mean([((r - z[i]) ** 2).sum(1).mean() for r, z, i in zip(rep, zs, sub)])
    return float(err) if math.isfinite(err) else math.inf


def _masked_error(field: DiscreteField, starts: np.ndarray, h: np.ndarray, targets: np.ndarray,
                  mask: np.ndarray) -> float:
    """Σ|x̂_k − target_k|² over ``mask`` (K, n) of RK4 rollouts (K steps h (K, n)) from ``starts`` (n, d)."""
    from learn.rollout import rk4

    r = (rk4(field.velocity, starts, h)[1:] - targets) * mask[..., None]
    return float((r * r).sum())


class _NormalEquations:
    """Σ JᵀJ and Σ Jᵀr of row blocks of a Jacobian J, summed on one worker thread while the caller makes the
    next blocks. BLAS releases the GIL, so on a second core the products overlap the rollout; the one worker
    adds the blocks in the order they were given (the sums do not depend on the timing)."""

    def __init__(self, pool: ThreadPoolExecutor, width: int):
        self._pool, self._pending = pool, []
        self.JtJ, self.Jtr = np.zeros((width, width)), np.zeros(width)

    def add(self, J: np.ndarray, r: np.ndarray) -> None:
        self._pending.append(self._pool.submit(self._accumulate, J, r))

    def _accumulate(self, J: np.ndarray, r: np.ndarray) -> None:
        self.JtJ += J.T @ J
        self.Jtr += J.T @ r

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        for f in self._pending:
            f.result()
        return self.JtJ, self.Jtr


_BLOCK_STEPS = 16     # rollout steps per block of sensitivity rows handed to the worker


def _rollout_sensitivity(field: DiscreteField, starts: np.ndarray, h: np.ndarray, targets: np.ndarray,
                         mask: np.ndarray, pool: ThreadPoolExecutor):
    """``_masked_error`` and the Gauss-Newton terms Σ SᵀS, Σ Sᵀr of the sensitivity S = ∂x̂/∂vec(W)
    (propagated by the linearised Euler step S ← S + h (∂ż/∂x S + ∂ż/∂W)) along the same RK4 rollouts;
    the sums are taken on ``pool`` (one worker) while the rollout goes on."""
    n, d = starts.shape
    D = field._D
    x = starts.copy()
    S = np.zeros((n, d, D * d))
    normal = _NormalEquations(pool, D * d)
    rows: list[np.ndarray] = []
    res: list[np.ndarray] = []
    err, eps = 0.0, 1e-6
    shifts = np.concatenate([eps * np.eye(d), -eps * np.eye(d)])[:, None, :]   # +εe_j, −εe_j
    B = np.empty((n, d, D, d))
    for k in range(len(h)):
        hk = h[k][:, None]
        k1, dphi, M = field._velocity(x, with_dW=True)
        v = field.velocity((x[None] + shifts).reshape(-1, d)).reshape(2 * d, n, d)     # ż at x ± εe_j, in one batch
        A = ((v[:d] - v[d:]) / (2 * eps)).transpose(1, 2, 0)    # ∂ż/∂x (n, d, d), central differences
        for l in range(d):                                      # ∂ż_i/∂W[j, l] = (φ_j − ψ φ_j(0)) M[i, l]
            np.multiply(M[:, :, None, l], dphi[:, None, :], out=B[..., l])
        S = S + h[k][:, None, None] * (A @ S + B.reshape(n, d, D * d))
        k2 = field.velocity(x + 0.5 * hk * k1)
        k3 = field.velocity(x + 0.5 * hk * k2)
        k4 = field.velocity(x + hk * k3)
        x = x + hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        m = mask[k]
        r = (x - targets[k]) * m[:, None]
        err += float((r * r).sum())
        live = m > 0
        rows.append(S[live].reshape(-1, D * d))
        res.append(r[live].reshape(-1))
        if len(rows) == _BLOCK_STEPS or k == len(h) - 1:
            normal.add(np.concatenate(rows), np.concatenate(res))
            rows, res = [], []
    return (err, *normal.result())


def _polish(field: DiscreteField, zs: list[np.ndarray], ts: list[np.ndarray], PtP: np.ndarray, PtY: np.ndarray,
            lam: float, n_fit: int, rng: np.random.Generator,
            stepped: Callable[[], None] = lambda: None) -> DiscreteField:
    """Gauss-Newton steps on vec(W) for  Σ|x̂_k − x_k|²/K + α (|PW − Y|² + λN|W|²)/N  (N = n_fit):
    RK4 reproductions x̂ from the demos' starts (and from jittered copies of them) compared with
    every polish_stride-th demo sample, plus step 1's ridge objective. A step is kept only if that
    objective decreases (halved twice before giving up): the result is never worse than the ridge fit
    by this measure, and V̇ < 0 holds whatever W is."""
    cfg = field.cfg
    D, d = field._D, field.dim
    sub = _every(ts, cfg.polish_stride)
    K, n = max(len(i) for i in sub) - 1, len(zs)
    h, targets, mask = np.zeros((K, n)), np.zeros((K, n, d)), np.zeros((K, n))
    for i, (z, t, ix) in enumerate(zip(zs, ts, sub)):
        m = len(ix) - 1
        h[:m, i] = np.diff(t[ix])
        targets[:m, i] = z[ix[1:]]
        targets[m:, i] = z[ix[-1]]
        mask[:m, i] = 1.0
    starts = np.stack([z[0] for z in zs])
    if cfg.polish_copies:
        e = rng.normal(size=(cfg.polish_copies * n, d))
        e *= cfg.polish_jitter / np.linalg.norm(e, axis=1, keepdims=True)
        starts = np.concatenate([starts, np.tile(starts, (cfg.polish_copies, 1)) + e])
        h, targets, mask = (np.concatenate([a] * (cfg.polish_copies + 1), axis=1) for a in (h, targets, mask))
    nk = float(mask.sum())
    Hr = PtP + lam * n_fit * np.eye(D)
    alpha = cfg.polish_alpha / n_fit
    Hr_big = np.kron(Hr, np.eye(d))

    def ridge(W):                      # step 1's objective, up to a constant
        return float(np.sum(W * (Hr @ W)) - 2 * np.sum(W * PtY))

    W = field.arrays["W"]
    with ThreadPoolExecutor(1, thread_name_prefix="lfd-polish") as pool:    # the sensitivities' Σ JᵀJ
        err, H, g = _rollout_sensitivity(field, starts, h, targets, mask, pool)
        E = err / nk + alpha * ridge(W)
        for it in range(cfg.polish):
            grad = g / nk + alpha * (Hr @ W - PtY).reshape(-1)
            step = -np.linalg.solve(H / nk + alpha * Hr_big + 1e-12 * np.eye(D * d), grad).reshape(D, d)
            for frac in (1.0, 0.5, 0.25):
                Wn = W + frac * step
                cand = DiscreteField(cfg, {**field.arrays, "W": Wn})
                with np.errstate(all="ignore"):
                    if it + 1 < cfg.polish:
                        errn, Hn, gn = _rollout_sensitivity(cand, starts, h, targets, mask, pool)
                    else:              # the last step needs no sensitivities
                        errn, Hn, gn = _masked_error(cand, starts, h, targets, mask), None, None
                En = errn / nk + alpha * ridge(Wn)
                if math.isfinite(En) and En < E:
                    field, W, E, H, g = cand, Wn, En, Hn, gn
                    break
            else:
                break
            stepped()
    return field


def fit_discrete(z: list[np.ndarray], t: list[np.ndarray], settings, progress: bool = True,
                 config: DiscreteConfig | None = None) -> tuple[DiscreteField, dict]:
    """Fit the stable point-to-point DS to demos ``z[i]`` (n_i, k) (normalised) at times ``t[i]``.

    ``settings`` (a ``learn.train.TrainSettings``) gives the seed; ``settings.iterations`` caps the
    L-BFGS iterations of the Lyapunov shape. Demos that a star-shaped V cannot follow (they meet a ray of the
    target again further out: ``learn.twist.candidate_twists``) are fitted a second time in twisted coordinates;
    the twisted field is kept if its reproductions track the demos clearly better (:data:`TWIST_GAIN`).
    """
    t0, c0 = time.monotonic(), time.process_time()
    zs, ts = _checked_demos(z, t)
    dim = zs[0].shape[1]
    cfg = DiscreteConfig(**{**asdict(config or DiscreteConfig()), "dim": dim, "twist": 0.0, "twist_axis": ()})
    fits = [_fit_star(zs, ts, cfg, settings, progress, "fit discrete")]      # (field, iterations, loss, error)
    for tw in candidate_twists(zs):
        star, nit, loss, _ = _fit_star([tw.forward(z) for z in zs], ts, cfg, settings, progress,
                                       f"fit discrete, twisted (c = {tw.c:g})")
        twisted = DiscreteField(replace(star.cfg, twist=tw.c, twist_axis=tw.axis), star.arrays)
        fits.append((twisted, nit, loss, _reproduction_error(twisted, zs, ts)))   # in z, as the first's
    # a twist shears the demos and gives up V's growth along z's rays: it is kept for a clear gain only
    field, _, loss, err = min(fits, key=lambda f: f[3] / (1.0 if f[0].twist is None else TWIST_GAIN ** 2))
    X, Y = _velocity_samples(zs, ts)
    gV = field.lyapunov_grad(X)
    info = {"iterations": sum(f[1] for f in fits), "loss": loss, "reproduction_rms": math.sqrt(err),
            "seconds": time.monotonic() - t0, "cpu_seconds": time.process_time() - c0,
            "violations": float(np.mean((gV * Y).sum(1) > 0)),
            "vrmse_normalised": float(np.sqrt(((field.velocity(X) - Y) ** 2).sum(1).mean())),
            "twist": {"tried": [f[0].cfg.twist for f in fits], "reproduction_rms": [math.sqrt(f[3]) for f in fits],
                      "kept": field.cfg.twist},
            "settings": settings.to_dict(), "config": field.cfg.to_dict()}
    return field, info


def _velocity_samples(zs: list[np.ndarray], ts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The demos' positions X and velocities Y (finite differences), stacked, without the samples at the target
    (there ż = 0 by construction: nothing to learn)."""
    X = np.concatenate(zs)
    Y = np.concatenate([np.gradient(a, b, axis=0) for a, b in zip(zs, ts)])
    keep = np.any(X != 0, axis=1)
    return X[keep], Y[keep]


def _fit_star(zs: list[np.ndarray], ts: list[np.ndarray], cfg: DiscreteConfig, settings,
              progress: bool, label: str) -> tuple[DiscreteField, int, float, float]:
    """Steps 1–4 of the module's docstring on (checked, normalised, maybe twisted) demos: the field, the L-BFGS
    iterations, the kept shape's loss and the reproductions' mean squared error. One progress bar (``label``):
    a step per candidate V, one for the choice, one per polish step."""
    from learn.progress import Progress

    cfg = replace(cfg)                     # this fit's own: k is set below
    dim = cfg.dim
    rng = np.random.default_rng(settings.seed)
    X, Y = _velocity_samples(zs, ts)
    if len(X) < 2:
        raise ValueError("fit_discrete: the demonstrations do not move")
    k = max(-float((X * Y).sum()) / float((X * X).sum()), cfg.k_min)
    C = np.concatenate([X[np.linspace(0, len(X) - 1, min(n, len(X))).round().astype(int)] for n in cfg.centres])
    S = np.concatenate([np.full(min(n, len(X)), sig) for n, sig in zip(cfg.centres, cfg.sigmas)])
    D = len(C)
    cfg.k = k
    Om0 = rng.normal(size=(cfg.g_features, dim))
    b = rng.uniform(0.0, 2 * np.pi, cfg.g_features)
    field = DiscreteField(cfg, {"C": C, "S": S, "W": np.zeros((D, dim)), "Om": Om0, "b": b, "a": np.zeros(len(Om0))})

    steps = len(cfg.g_bandwidths) * len(cfg.g_margins) + 1 + cfg.polish
    with Progress(steps, label, enabled=progress) as bar:
        # 1. the proposal's output layer, closed form: one solution per ridge λ. Its normal equations are summed
        #    on a worker thread (big numpy products, the GIL released) while step 2 runs here.
        Xa, Ya = _pull_back_samples(X, Y, cfg, rng)
        with ThreadPoolExecutor(1, thread_name_prefix="lfd-ridge") as pool:
            normal = pool.submit(_ridge_normal_equations, field, Xa, Ya)
            # 2. the Lyapunov shape, one per (bandwidth, margin)
            stride = max(1, len(X) // 2000)
            pairs = [(bw, m) for bw in cfg.g_bandwidths for m in cfg.g_margins]
            shapes = []
            for bw, m in pairs:
                shapes.append(_fit_shape(X[::stride], Y[::stride], cfg, Om0 * bw, b, m,
                                         min(cfg.g_iterations, settings.iterations)))
                bar.update(1, postfix=f"V at bandwidth {bw:g}, margin {m:g}")
            PtP, PtY = normal.result()
        Ws = [np.linalg.solve(PtP + lam * len(Xa) * np.eye(D), PtY) for lam in cfg.ridges]
        # 3. of all (λ, bandwidth, margin) triples, the one whose RK4 reproductions from the demos' starts track
        #    them best
        best, nit = (math.inf, None, math.nan, None), 0
        for (bw, _), (a, it, loss) in zip(pairs, shapes):
            nit += it
            for W, lam in zip(Ws, cfg.ridges):
                candidate = DiscreteField(cfg, {"C": C, "S": S, "W": W, "Om": Om0 * bw, "b": b, "a": a})
                err = _reproduction_error(candidate, zs, ts)
                if err < best[0] or best[1] is None:
                    best = (err, candidate, loss, lam)
        field = best[1]
        bar.update(1, postfix="polish")
        # 4. the kept candidate's W polished on its reproductions (and on starts beside the demos')
        err = best[0]
        if cfg.polish:
            field = _polish(field, zs, ts, PtP, PtY, best[3], len(Xa), rng, stepped=lambda: bar.update(1))
            err = _reproduction_error(field, zs, ts)
        bar.update(steps)                  # a polish that stopped early (no step improved) is done too
        return field, nit, best[2], err


__all__ = ["DiscreteConfig", "DiscreteField", "fit_discrete"]
