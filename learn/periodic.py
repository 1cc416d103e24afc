"""Periodic (limit-cycle) dynamical system of eq. (16)-(22), made well-posed (DESIGN §2).

Works in normalised coordinates z (the caller centres and scales the demos; time is not scaled).
Dims 0, 1 are the cycle plane; y = z01 − c0 with c0 an internal centre (stored in the config).

Lyapunov function (eq. 16) with a *star-shaped* g, homogeneous of degree 2 about c0::

    g(y) = |y|² · exp(−2 F(θ)),   F(θ) = a0 + Σ_k a_k cos kθ + b_k sin kθ,   θ = atan2(y1, y0)
    V    = ½ (g − δ)²,  δ = 1      →  the cycle g = δ is the curve r = ρ(θ) = exp(F(θ))

so ∇g·y = 2g > 0: ∇g vanishes only at the centre (no spurious critical point of V), and every
ray from c0 crosses each level set once. With q = ∇g, m = √(|q|² + ε²), f a tanh MLP::

    τ  = J⊥ q / m                                  unit tangent of the level set (J⊥ = +90° rotation)
    f3 = σ (v_min + softplus(σ τ·f)) τ             = R3 f with a guaranteed speed ≥ v_min along σ
    f4 = −φ(g − δ) (α (q·f)²/m² + b) q/m           eq. 20, β = b|∇g|², no division by s;
         φ(e) = e/√(1 + e²) and q/m (unit normal) keep |ż| bounded far from the cycle
    V̇  = (g − δ) q·(f3 + f4) = −(g − δ) φ(g − δ) (α (q·f)²/m² + b) |q|²/m ≤ 0   (= 0 only on the cycle)

σ = ±1 is the demonstrated direction of travel. On the cycle the flow is f3 ≠ 0: no equilibrium,
direction kept. In the plane the only equilibrium is the centre (unstable: V is maximal there).

Transverse-contraction correction (eq. 22, 21'), with J = ∂(f3 + f4)/∂y and λmax the largest
eigenvalue of J + Jᵀ::

    T = q·(f3 + f4) + (λmax − ς) g,    ż01 = (1 − w ξ) f3 + (1 − w) f4
    w = ReLU(T)/T = [T > 0]   ("paper")   |   w = sigmoid(T/τ_c)   ("smooth")   |   w = 0   ("off")

V̇ keeps its sign for any w ∈ [0, 1]; "smooth" keeps w < 1, hence V̇ < 0 off the cycle.
The correction uses J of the planar flow only (the extra dims below are a stable cascade on it).

Default "off", measured (3 synthetic cycles + a lifted one, fast preset): the star-shaped g already
gives what eq. 22 was for — a unique cycle that attracts every start but the centre, since V̇ < 0
wherever g ≠ δ. With the paper's literal ς = 0 the switch is active on most of the cycle: the flow
there drops to (1 − ξ) f3, the period grows 2-5× and 14-21 % of random starts stall where f4 is
switched off (V̇ = 0). With ς calibrated by the fit (just above the contraction index seen on the
demos and the cycle) "smooth" and "paper" leave the fit unchanged and act on 3-15 % of the box,
yet 1-3 random starts in 100 still stall there within 8 periods (paper: 3 of 4 shapes, smooth: the
3-D one), and both cost 2-4× per query. Training with the switch in the loop (ς given)
differentiates through J (autograd): about 6× slower per step.

Loops that are not star-shaped about any point (``warp_layers`` L > 0): g = g★∘Φ with g★ the g above
and Φ(y) = Φ̃(y) − Φ̃(0) a diffeomorphism of the plane: L coupling layers, layer l acting in the frame
turned by l·π/L as (a, b) → (a, b·e^{s(a)} + t(a)), |s| ≤ smax, s and t tanh networks of a. Each
layer is exactly invertible with det J = e^{s} > 0, so ∇g = Jᵀ∇g★(Φ(y)) vanishes only where
∇g★ does: the same guarantee holds in Φ's image — the level set g = δ (the curve Φ⁻¹(r = ρ(θ))) is
the cycle and attracts every start but one, the point c0 = Φ⁻¹(0), the only other invariant set
(an unstable equilibrium). The fit keeps Φ near-conformal off the data (see ``fit_periodic``); that
is a property of the trained Φ, not part of the guarantee. The contraction correction needs the
Hessian of g and is not offered with Φ.

Extra dims k ≥ 2 are functions of the plane, h_k(y) (a tanh MLP each)::

    ż_k = ∇h_k·ż01 − γ (z_k − h_k),   V_total = ½(g − δ)² + ½ Σ_k (z_k − h_k)²,   V̇_total ≤ 0.

``PeriodicDS`` is the torch model (closed-form ∇g, ∇h; J by autograd; for training);
``PeriodicField`` is its numpy twin (closed-form gradients, Hessian and Jacobian, no autograd) for
serving. The tests hold the two to 1e-6 and the closed forms to autograd of V.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from learn.demos import DemoError
from learn.metrics import demo_cycle, interior_point
from learn.train import TrainSettings, optimise, set_seed

CONTRACTION_FORMS = ("paper", "smooth", "off")
_ROT = np.array([[0.0, -1.0], [1.0, 0.0]])          # J⊥: rotation by +90°


@dataclass
class PeriodicConfig:
    dim: int = 2                      # state dimension (2 = planar; extra dims are functions of the plane)
    harmonics: int = 24               # K, Fourier terms of the cycle's log-radius F(θ)
    hidden: int = 32                  # width of the two tanh layers of f
    surface_hidden: int = 32          # width of each h_k (extra dims)
    centre: tuple[float, float] = (0.0, 0.0)   # c0, the star centre in the plane (normalised units)
    direction: int = 1                # σ: +1 counter-clockwise, −1 clockwise (from the demos)
    delta: float = 1.0                # δ, the cycle's level of g
    alpha: float = 1.0                # α, weight of (q·f)²/m² in the normal rate
    v_min: float = 0.05               # guaranteed tangential speed (normalised units / s)
    eps: float = 1e-2                 # ε in m = √(|∇g|² + ε²): keeps τ, f4 continuous at the centre
    contraction: str = "off"          # "paper" | "smooth" | "off" (default off: measured, see docstring)
    xi: float = 0.9                   # ξ of eq. 21'
    varsigma: float | None = None     # ς of eq. 22; None: calibrated by the fit (see fit_periodic)
    temperature: float = 0.1          # τ_c of the smooth switch sigmoid(T/τ_c)
    gamma: float = 5.0                # pull (1/s) of the extra dims onto their surface
    warp_layers: int = 0              # L coupling layers of the diffeomorphism Φ (0: g star-shaped about c0)
    warp_hidden: int = 32             # width of each layer's tanh network
    warp_smax: float = 2.0            # |s| ≤ smax: each layer stretches by at most e^smax

    def __post_init__(self) -> None:
        self.centre = tuple(float(c) for c in self.centre)
        if self.dim < 2:
            raise ValueError(f"periodic model: dim must be >= 2, got {self.dim}")
        if self.contraction not in CONTRACTION_FORMS:
            raise ValueError(f"periodic model: contraction must be one of {CONTRACTION_FORMS}, "
                             f"got {self.contraction!r}")
        if self.varsigma is not None:
            self.varsigma = float(self.varsigma)
        if self.direction not in (1, -1):
            raise ValueError(f"periodic model: direction must be +1 or -1, got {self.direction}")
        if self.warp_layers < 0 or (self.warp_layers > 0 and self.contraction != "off"):
            raise ValueError("periodic model: warp_layers must be >= 0, and the contraction correction "
                             "needs the star-shaped g (warp_layers 0)")

    @classmethod
    def from_dict(cls, d: dict) -> "PeriodicConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"periodic model: unknown config keys {sorted(unknown)}")
        return cls(**d)


def _rotation(l: int, layers: int) -> np.ndarray:
    """The frame of coupling layer l: the axes turned by l·π/layers (so the layers bend every way)."""
    a = math.pi * l / max(layers, 1)
    return np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])


def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


# ===================================================================== torch model (training)
class PeriodicDS(torch.nn.Module):
    def __init__(self, config: PeriodicConfig, coef: np.ndarray | None = None):
        super().__init__()
        self.config = c = config
        K, H, m = c.harmonics, c.hidden, c.dim - 2
        dt = torch.get_default_dtype()

        def lin(n_out, n_in, gain=1.0):
            return torch.nn.Parameter(torch.randn(n_out, n_in, dtype=dt) * gain / math.sqrt(n_in))

        init = np.zeros(2 * K + 1) if coef is None else np.asarray(coef, dtype=np.float64)
        if coef is None:
            init[0] = math.log(0.5)
        self.coef = torch.nn.Parameter(torch.tensor(init, dtype=dt))     # [a0, a1..aK, b1..bK]
        self.W1, self.b1 = lin(H, 2), torch.nn.Parameter(torch.zeros(H, dtype=dt))
        self.W2, self.b2 = lin(H, H), torch.nn.Parameter(torch.zeros(H, dtype=dt))
        self.W3, self.b3 = lin(2, H, 0.5), torch.nn.Parameter(torch.zeros(2, dtype=dt))
        self.raw_b = torch.nn.Parameter(torch.tensor(0.0, dtype=dt))     # b = softplus(raw_b)
        S = c.surface_hidden
        self.U1 = torch.nn.Parameter(torch.randn(m, S, 2, dtype=dt) / math.sqrt(2))
        self.c1 = torch.nn.Parameter(torch.zeros(m, S, dtype=dt))
        self.U2 = torch.nn.Parameter(torch.randn(m, S, dtype=dt) * 0.1 / math.sqrt(S))
        self.c2 = torch.nn.Parameter(torch.zeros(m, dtype=dt))
        L, Hw = c.warp_layers, c.warp_hidden                              # Φ starts as the identity
        self.vW1 = torch.nn.Parameter(torch.randn(L, Hw, dtype=dt))
        self.vb1 = torch.nn.Parameter(torch.randn(L, Hw, dtype=dt) * 0.5)
        self.vW2 = torch.nn.Parameter(torch.zeros(L, 2, Hw, dtype=dt))
        self.vb2 = torch.nn.Parameter(torch.zeros(L, 2, dtype=dt))

    def warp(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x = Φ̃(y) − Φ̃(0) and J = ∂x/∂y (N, 2, 2): the coupling layers of the module docstring."""
        c = self.config
        xs = torch.cat([y, torch.zeros(1, 2, dtype=y.dtype)])
        J = torch.eye(2, dtype=y.dtype).expand(len(xs), 2, 2)
        for l in range(c.warp_layers):
            R = torch.tensor(_rotation(l, c.warp_layers), dtype=y.dtype)
            w = xs @ R.T                                               # layer frame: w = R x
            a, b = w[:, 0], w[:, 1]
            h = torch.tanh(a[:, None] * self.vW1[l] + self.vb1[l])
            st = h @ self.vW2[l].T + self.vb2[l]
            th = torch.tanh(st[:, 0] / c.warp_smax)
            es = torch.exp(c.warp_smax * th)
            dh = (1 - h * h) * self.vW1[l]
            ds, dt = (1 - th * th) * (dh @ self.vW2[l][0]), dh @ self.vW2[l][1]
            ones, zeros = torch.ones_like(es), torch.zeros_like(es)
            Jl = torch.stack([torch.stack([ones, zeros], -1), torch.stack([b * es * ds + dt, es], -1)], 1)
            J = R.T @ Jl @ R @ J
            xs = torch.stack([a, b * es + st[:, 1]], 1) @ R
        return xs[:-1] - xs[-1:], J[:-1]

    def warp_distortion(self, y: torch.Tensor) -> torch.Tensor:
        """mean(|J|²_F / (2 det J) − 1) = mean((κ + 1/κ)/2 − 1), κ Φ's condition number: 0 iff Φ is
        conformal at every point of ``y``; what keeps Φ from squeezing space off the data."""
        J = self.warp(y)[1]
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        return ((J * J).sum((1, 2)) / (2 * det) - 1).mean()

    # -- pieces
    def log_radius(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """F(θ) and F'(θ)."""
        K = self.config.harmonics
        k = torch.arange(1, K + 1, dtype=theta.dtype)
        kt = theta[:, None] * k
        cs, sn = torch.cos(kt), torch.sin(kt)
        a, b = self.coef[1:K + 1], self.coef[K + 1:]
        return self.coef[0] + cs @ a + sn @ b, sn @ (-k * a) + cs @ (k * b)

    def g(self, y: torch.Tensor) -> torch.Tensor:
        if self.config.warp_layers:
            y = self.warp(y)[0]
        return (y * y).sum(-1) * torch.exp(-2.0 * self.log_radius(torch.atan2(y[:, 1], y[:, 0]))[0])

    def g_and_grad(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g and ∇g = 2 e^{−2F} (x − F' J⊥x) (Jᵀ of Φ applied when warped) in closed form (one
        backward pass less in training; the tests check it against autograd of V)."""
        if self.config.warp_layers:
            x, J = self.warp(y)
            g, qx = self._star_g_and_grad(x)
            return g, torch.einsum("nji,nj->ni", J, qx)
        return self._star_g_and_grad(y)

    def _star_g_and_grad(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        F, F1 = self.log_radius(torch.atan2(y[:, 1], y[:, 0]))
        E = torch.exp(-2.0 * F)
        p = torch.stack([-y[:, 1], y[:, 0]], -1)
        return (y * y).sum(-1) * E, 2.0 * E[:, None] * (y - F1[:, None] * p)

    def f(self, y: torch.Tensor) -> torch.Tensor:
        h = torch.tanh(y @ self.W1.T + self.b1)
        h = torch.tanh(h @ self.W2.T + self.b2)
        return h @ self.W3.T + self.b3

    def surface(self, y: torch.Tensor) -> torch.Tensor:
        """h_k(y) for every extra dim, (N, d − 2)."""
        a = torch.tanh(torch.einsum("ksi,ni->nks", self.U1, y) + self.c1)
        return (a * self.U2).sum(-1) + self.c2

    def surface_grad(self, y: torch.Tensor) -> torch.Tensor:
        """∇h_k(y), (N, d − 2, 2), in closed form."""
        a = torch.tanh(torch.einsum("ksi,ni->nks", self.U1, y) + self.c1)
        return torch.einsum("nks,ksi->nki", (1 - a * a) * self.U2, self.U1)

    def _planar(self, y: torch.Tensor) -> tuple[torch.Tensor, ...]:
        c = self.config
        g, q = self.g_and_grad(y)
        f = self.f(y)
        m = torch.sqrt((q * q).sum(-1) + c.eps ** 2)
        tau = torch.stack([-q[:, 1], q[:, 0]], -1) / m[:, None]
        speed = c.direction * (c.v_min + torch.nn.functional.softplus(c.direction * (tau * f).sum(-1)))
        f3 = speed[:, None] * tau
        k = c.alpha * ((q * f).sum(-1) / m) ** 2 + torch.nn.functional.softplus(self.raw_b)
        e = g - c.delta
        f4 = -(e / torch.sqrt(1 + e * e) * k / m)[:, None] * q
        return g, q, f3, f4

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """ż (N, d) at z (N, d); differentiable (training builds the graph through ∇g and J)."""
        c = self.config
        y = z[:, :2] - torch.tensor(c.centre, dtype=z.dtype)
        if c.contraction != "off" and not y.requires_grad:      # J = ∂ż/∂y by autograd
            y = y.detach().requires_grad_(True)
        g, q, f3, f4 = self._planar(y)
        if c.contraction == "off":
            v = f3 + f4
        elif c.varsigma is None:
            raise ValueError("periodic model: contraction needs a number for varsigma")
        else:
            v0 = f3 + f4
            J = torch.stack([torch.autograd.grad(v0[:, i].sum(), y, create_graph=True)[0]
                             for i in range(2)], 1)                       # J[n, i, j] = ∂v_i/∂y_j
            S = J + J.transpose(1, 2)
            lam = 0.5 * (S[:, 0, 0] + S[:, 1, 1]) + torch.sqrt(
                0.25 * (S[:, 0, 0] - S[:, 1, 1]) ** 2 + S[:, 0, 1] ** 2 + 1e-300)
            T = (q * v0).sum(-1) + (lam - c.varsigma) * g
            w = (T > 0).to(T.dtype) if c.contraction == "paper" else torch.sigmoid(T / c.temperature)
            v = (1 - w * c.xi)[:, None] * f3 + (1 - w)[:, None] * f4
        if c.dim == 2:
            return v
        h, grad_h = self.surface(y), self.surface_grad(y)
        vz = (grad_h * v[:, None, :]).sum(-1) - c.gamma * (z[:, 2:] - h)
        return torch.cat([v, vz], -1)

    def lyapunov(self, z: torch.Tensor) -> torch.Tensor:
        c = self.config
        y = z[:, :2] - torch.tensor(c.centre, dtype=z.dtype)
        V = 0.5 * (self.g(y) - c.delta) ** 2
        if c.dim > 2:
            V = V + 0.5 * ((z[:, 2:] - self.surface(y)) ** 2).sum(-1)
        return V

    def to_field(self) -> "PeriodicField":
        arrays = {k: v.detach().cpu().double().numpy().copy() for k, v in self.named_parameters()}
        drop = (("U1", "c1", "U2", "c2") if self.config.dim == 2 else ()) + \
            (_WARP_ARRAYS if not self.config.warp_layers else ())
        return PeriodicField(self.config, {k: v for k, v in arrays.items() if k not in drop})


# ===================================================================== numpy twin (serving)
_ARRAYS = ("coef", "W1", "b1", "W2", "b2", "W3", "b3", "raw_b")
_SURFACE_ARRAYS = ("U1", "c1", "U2", "c2")
_WARP_ARRAYS = ("vW1", "vb1", "vW2", "vb2")


class PeriodicField:
    """Closed-form numpy twin of :class:`PeriodicDS` (the ``learn.motion.Field`` protocol)."""

    def __init__(self, config: PeriodicConfig, arrays: dict[str, np.ndarray]):
        self._cfg = config
        need = _ARRAYS + (_SURFACE_ARRAYS if config.dim > 2 else ()) + (_WARP_ARRAYS if config.warp_layers else ())
        missing = [k for k in need if k not in arrays]
        if missing:
            raise ValueError(f"periodic model: missing arrays {missing}")
        self.arrays = {k: np.asarray(arrays[k], dtype=np.float64) for k in need}
        a = self.arrays
        K, H, m = config.harmonics, config.hidden, config.dim - 2
        shapes = {"coef": (2 * K + 1,), "W1": (H, 2), "b1": (H,), "W2": (H, H), "b2": (H,), "W3": (2, H),
                  "b3": (2,), "raw_b": (), "U1": (m, config.surface_hidden, 2),
                  "c1": (m, config.surface_hidden), "U2": (m, config.surface_hidden), "c2": (m,),
                  "vW1": (config.warp_layers, config.warp_hidden), "vb1": (config.warp_layers, config.warp_hidden),
                  "vW2": (config.warp_layers, 2, config.warp_hidden), "vb2": (config.warp_layers, 2)}
        for k in need:
            if a[k].shape != shapes[k]:
                raise ValueError(f"periodic model: array {k!r} has shape {a[k].shape}, expected {shapes[k]}")
            if not np.isfinite(a[k]).all():
                raise ValueError(f"periodic model: array {k!r} holds NaN/inf")
        if config.contraction != "off" and config.varsigma is None:
            raise ValueError("periodic model: contraction needs a number for varsigma")
        self._k = np.arange(1, K + 1, dtype=np.float64)
        self._b = float(_softplus(a["raw_b"]))
        self._c0 = np.asarray(config.centre, dtype=np.float64)
        self._x0 = self._warp_raw(np.zeros((1, 2)), False)[0][0] if config.warp_layers else None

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

    def _layer(self, l: int, a: np.ndarray):
        """Layer l's log-stretch s, shift t and their derivatives in a."""
        A, smax = self.arrays, self._cfg.warp_smax
        h = np.tanh(a[:, None] * A["vW1"][l] + A["vb1"][l])
        st = h @ A["vW2"][l].T + A["vb2"][l]
        th = np.tanh(st[:, 0] / smax)
        dh = (1 - h * h) * A["vW1"][l]
        return smax * th, st[:, 1], (1 - th * th) * (dh @ A["vW2"][l][0]), dh @ A["vW2"][l][1]

    def _warp_raw(self, y: np.ndarray, jacobian: bool):
        """Φ̃(y) and its Jacobian (N, 2, 2)."""
        x = np.array(y, dtype=np.float64)
        J = np.broadcast_to(np.eye(2), (len(x), 2, 2)).copy() if jacobian else None
        L = self._cfg.warp_layers
        for l in range(L):
            R = _rotation(l, L)
            w = x @ R.T
            s, t, ds, dt = self._layer(l, w[:, 0])
            es = np.exp(s)
            if jacobian:
                Jl = np.zeros_like(J)
                Jl[:, 0, 0], Jl[:, 1, 1], Jl[:, 1, 0] = 1.0, es, w[:, 1] * es * ds + dt
                J = R.T @ Jl @ R @ J
            w[:, 1] = w[:, 1] * es + t
            x = w @ R
        return x, J

    def warp(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x = Φ(y) = Φ̃(y) − Φ̃(0) and ∂x/∂y."""
        x, J = self._warp_raw(y, True)
        return x - self._x0, J

    def unwarp(self, x: np.ndarray) -> np.ndarray:
        """Φ⁻¹(x) in closed form (each layer: b = (b' − t(a)) e^{−s(a)})."""
        y = np.array(x, dtype=np.float64) + self._x0
        L = self._cfg.warp_layers
        for l in reversed(range(L)):
            R = _rotation(l, L)
            w = y @ R.T
            s, t, _, _ = self._layer(l, w[:, 0])
            w[:, 1] = (w[:, 1] - t) * np.exp(-s)
            y = w @ R
        return y

    def _g(self, y: np.ndarray, hessian: bool):
        if self._cfg.warp_layers:           # g = g★(Φ(y)), ∇g = Jᵀ ∇g★ (no Hessian: contraction is off)
            x, J = self.warp(y)
            g, qx, _ = self._star_g(x, False)
            return g, np.einsum("nji,nj->ni", J, qx), None
        return self._star_g(y, hessian)

    def _star_g(self, y: np.ndarray, hessian: bool):
        r2 = np.maximum((y * y).sum(-1), 1e-300)
        F, F1, F2 = self._F(np.arctan2(y[:, 1], y[:, 0]))
        E = np.exp(-2.0 * F)
        p = y @ _ROT.T                                   # J⊥ y = r² ∂θ/∂y
        u = y - F1[:, None] * p
        g, q = r2 * E, 2.0 * E[:, None] * u
        if not hessian:
            return g, q, None
        H = (-4.0 * E * F1 / r2)[:, None, None] * u[:, :, None] * p[:, None, :] + 2.0 * E[:, None, None] * (
            np.eye(2) - (F2 / r2)[:, None, None] * p[:, :, None] * p[:, None, :] - F1[:, None, None] * _ROT)
        return g, q, H

    def _f(self, y: np.ndarray, jacobian: bool):
        a = self.arrays
        h1 = np.tanh(y @ a["W1"].T + a["b1"])
        h2 = np.tanh(h1 @ a["W2"].T + a["b2"])
        f = h2 @ a["W3"].T + a["b3"]
        if not jacobian:
            return f, None
        # Jf = W3 diag(1 − h2²) W2 diag(1 − h1²) W1
        A = (1 - h1 * h1)[:, :, None] * a["W1"]                          # (N, H, 2)
        B = np.einsum("ij,njk->nik", a["W2"], A) * (1 - h2 * h2)[:, :, None]
        return f, np.einsum("ij,njk->nik", a["W3"], B)

    def _uncorrected(self, y: np.ndarray, need_J: bool):
        """f3, f4 (eq. 19-20 as above), g, q and — when ``need_J`` — λmax of J + Jᵀ, J = ∂(f3 + f4)/∂y."""
        c = self._cfg
        g, q, H = self._g(y, need_J)
        f, Jf = self._f(y, need_J)
        m = np.sqrt((q * q).sum(-1) + c.eps ** 2)
        tau = (q @ _ROT.T) / m[:, None]
        a = (tau * f).sum(-1)
        speed = c.direction * (c.v_min + _softplus(c.direction * a))
        s = (q * f).sum(-1)
        k = c.alpha * (s / m) ** 2 + self._b
        e = g - c.delta
        phi = e / np.sqrt(1 + e * e)
        f3 = speed[:, None] * tau
        f4 = -(phi * k / m)[:, None] * q
        if not need_J:
            return f3, f4, g, q, None
        # product rule; every (N, 2, 2) tensor is indexed [n, i, j] = ∂(component i)/∂y_j
        dm = np.einsum("ni,nij->nj", q, H) / m[:, None]
        dtau = np.einsum("ik,nkj->nij", _ROT, H) / m[:, None, None] - tau[:, :, None] * dm[:, None, :] / m[:, None, None]
        da = np.einsum("ni,nij->nj", f, dtau) + np.einsum("ni,nij->nj", tau, Jf)
        dspeed = _sigmoid(c.direction * a)[:, None] * da
        ds = np.einsum("ni,nij->nj", f, H) + np.einsum("ni,nij->nj", q, Jf)
        dk = c.alpha * (2 * s / m ** 2)[:, None] * ds - c.alpha * (2 * s ** 2 / m ** 3)[:, None] * dm
        dphi = (1 + e * e) ** -1.5
        n = q / m[:, None]
        dn = H / m[:, None, None] - n[:, :, None] * dm[:, None, :] / m[:, None, None]
        J = (tau[:, :, None] * dspeed[:, None, :] + speed[:, None, None] * dtau
             - n[:, :, None] * ((k * dphi)[:, None] * q + phi[:, None] * dk)[:, None, :] - (phi * k)[:, None, None] * dn)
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
        z = self._check(z)
        f3, f4, g, q, lam = self._uncorrected(z[:, :2] - self._c0, True)
        return (q * (f3 + f4)).sum(-1) / g + lam

    def _surface(self, y: np.ndarray):
        """h (N, m) and ∇h (N, m, 2)."""
        a = self.arrays
        act = np.tanh(np.einsum("ksi,ni->nks", a["U1"], y) + a["c1"])
        h = (act * a["U2"]).sum(-1) + a["c2"]
        grad = np.einsum("nks,ksi->nki", (1 - act * act) * a["U2"], a["U1"])
        return h, grad

    def _check(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"periodic field: expected positions (N, {self.dim}), got shape {z.shape}")
        return z

    # -- Field protocol
    def velocity(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        y = z[:, :2] - self._c0
        v = self._planar(y)
        if self.dim == 2:
            return v
        h, gh = self._surface(y)
        return np.concatenate([v, np.einsum("nki,ni->nk", gh, v) - self._cfg.gamma * (z[:, 2:] - h)], 1)

    def lyapunov(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        y = z[:, :2] - self._c0
        g, _, _ = self._g(y, False)
        V = 0.5 * (g - self._cfg.delta) ** 2
        if self.dim > 2:
            V = V + 0.5 * ((z[:, 2:] - self._surface(y)[0]) ** 2).sum(-1)
        return V

    def lyapunov_grad(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        y = z[:, :2] - self._c0
        g, q, _ = self._g(y, False)
        grad = (g - self._cfg.delta)[:, None] * q
        if self.dim == 2:
            return grad
        h, gh = self._surface(y)
        off = z[:, 2:] - h
        return np.concatenate([grad - np.einsum("nk,nki->ni", off, gh), off], 1)

    # -- the learned cycle
    def cycle(self, n: int = 400) -> np.ndarray:
        """(n, d) points of the learned cycle g = δ (on the surfaces h_k), arclength-uniform, in the
        direction of travel. Exact: the cycle is the curve r = √δ·exp(F(θ)) about the centre."""
        theta = np.linspace(0.0, 2 * np.pi, 8192, endpoint=False)
        r = math.sqrt(self._cfg.delta) * np.exp(self._F(theta)[0])
        y = r[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
        if self._cfg.warp_layers:
            y = self.unwarp(y)
        if self._cfg.direction < 0:
            y = y[::-1]
        closed = np.vstack([y, y[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        u = np.linspace(0.0, s[-1], int(n), endpoint=False)
        pts = np.stack([np.interp(u, s, closed[:, j]) for j in range(2)], 1) + self._c0
        if self.dim > 2:
            pts = np.concatenate([pts, self._surface(pts - self._c0)[0]], 1)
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


def _fit_log_radius(y: np.ndarray, K: int, ridge: float = 1e-6) -> np.ndarray:
    """Least squares of log r = F(θ), a curvature-like ridge on high harmonics (k⁴) against ringing."""
    theta, logr = np.arctan2(y[:, 1], y[:, 0]), 0.5 * np.log(np.maximum((y * y).sum(1), 1e-300))
    A = _fourier_design(theta, K)
    k = np.arange(1, K + 1, dtype=np.float64)
    reg = ridge * len(y) * np.concatenate([[0.0], k ** 4, k ** 4])
    return np.linalg.solve(A.T @ A + np.diag(reg), A.T @ logr)


def _area_centroid(pts: np.ndarray) -> np.ndarray:
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    A = cr.sum() / 2
    return np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6 * A)


def _on_cycle_mask(y: np.ndarray) -> np.ndarray:
    """Samples past the demo's first revolution about the centre (its approach to the cycle excluded);
    a demo with less than 1.5 revolutions keeps its last revolution."""
    ang = np.unwrap(np.arctan2(y[:, 1], y[:, 0]))
    travelled = np.abs(ang - ang[0])
    total = travelled[-1]
    if total >= 3 * np.pi:
        return travelled >= 2 * np.pi
    return travelled >= max(total - 2 * np.pi, 0.0)


def _cycle_parts(z: list[np.ndarray], c0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ys = [zi[:, :2] - c0 for zi in z]
    masks = [_on_cycle_mask(y) for y in ys]
    return np.concatenate([y[m] for y, m in zip(ys, masks)]), np.concatenate(masks)


def fit_periodic(z: list[np.ndarray], t: list[np.ndarray], settings: TrainSettings,
                 progress: bool = True, config: PeriodicConfig | None = None,
                 max_samples: int = 4000, warp_layers: int = 8,
                 distortion: float = 0.05) -> tuple[PeriodicField, dict]:
    """Fit a :class:`PeriodicDS` to demos in normalised coordinates ``z`` (list of (T_i, d)), times ``t``.

    1. centre, direction and the demos' on-cycle part (after each demo's first revolution);
    2. the cycle's log-radius by ridge least squares (then c0 moved to the cycle's area centroid, refit).
       Demos that are not star-shaped about their mean get ``warp_layers`` coupling layers instead:
       c0 inside the loop, Φ fitted to map the on-cycle samples onto a circle by arclength phase
       (``_fit_warp``), the log-radius fitted in Φ's coordinates;
       (warped only) both this pre-fit and step 3 add ``distortion`` × Φ's mean distortion
       (``PeriodicDS.warp_distortion``) on a grid over the samples' box doubled: unheld by samples, Φ
       would squeeze space there (condition numbers in the hundreds), and the flow is stiff there;
    3. AdamW on  mean|ż − v|²/mean|v|²  (eq. 3, v by finite differences)  +  mean(½ log g)² on the
       on-cycle samples (keeps them on g = δ while f and b learn speed and convergence).
    A full-batch step (``settings.batch`` None) uses at most ``max_samples`` evenly strided samples:
    at 100 Hz neighbouring samples carry the same information, and each step costs a double backward.
    Returns the numpy field and a dict of fit figures.
    """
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
    z = [np.asarray(zi, dtype=np.float64) for zi in z]
    t = [np.asarray(ti, dtype=np.float64) for ti in t]
    v = [np.gradient(zi, ti, axis=0) for zi, ti in zip(z, t)]
    cfg = config or PeriodicConfig()
    cfg = PeriodicConfig.from_dict({**asdict(cfg), "dim": d})
    t0 = time.monotonic()

    # 1-2. centre, direction, cycle shape
    Z, Vel = np.concatenate(z), np.concatenate(v)
    c0 = Z[:, :2].mean(0)
    warp = cfg.warp_layers or (0 if _star_shaped(z, c0) else warp_layers)
    if warp:           # not star-shaped about the samples' mean: a centre inside the loop, and Φ
        c0 = interior_point(demo_cycle([zi[:, :2] for zi in z][:1]))
        cfg = PeriodicConfig.from_dict({**asdict(cfg), "warp_layers": warp})
    revolutions = max(abs(np.diff(np.unwrap(np.arctan2(*(zi[:, :2] - c0)[:, ::-1].T))[[0, -1]]))[0]
                      for zi in z) / (2 * np.pi)
    y_on, _ = _cycle_parts(z, c0)
    if revolutions < 0.9 or len(y_on) < 2 * cfg.harmonics + 1:
        raise DemoError(f"periodic fit: the demos do not go round their centre ({revolutions:.2f} "
                        "revolutions at most; need at least one)")
    set_seed(settings.seed)
    if warp:
        y_on, on_mask = _cycle_parts(z, c0)
        Y = Z[:, :2] - c0
        warp_model = PeriodicDS(cfg).double()
        box = _box_points(Z[:, :2], c0)
        direction = _fit_warp(warp_model, z, c0, y_on, progress, box, distortion)
        with torch.no_grad():
            coef = _fit_log_radius(warp_model.warp(torch.tensor(y_on))[0].numpy(), cfg.harmonics)
    else:
        coef = _fit_log_radius(y_on, cfg.harmonics)
        th = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
        curve = np.exp(_fourier_design(th, cfg.harmonics) @ coef)[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
        c0 = c0 + _area_centroid(curve)
        y_on, on_mask = _cycle_parts(z, c0)
        coef = _fit_log_radius(y_on, cfg.harmonics)
        Y = Z[:, :2] - c0
        direction = 1 if np.sum(Y[:, 0] * Vel[:, 1] - Y[:, 1] * Vel[:, 0]) >= 0 else -1
    # speeds: v_min a fraction of the slowest demonstrated on-cycle speed (a floor, not a target)
    sp_on = np.linalg.norm(Vel[on_mask, :2], axis=1)
    v_min = float(max(0.3 * np.percentile(sp_on, 5), 1e-3 * np.median(sp_on)))
    cfg = PeriodicConfig.from_dict({**asdict(cfg), "centre": tuple(c0), "direction": direction, "v_min": v_min})

    # ς = None: train without the correction, then place ς just above the contraction index seen on
    # the demos and the cycle, so eq. 22 holds where the data lives and the switch acts only off it
    calibrate = cfg.contraction != "off" and cfg.varsigma is None
    final_cfg = cfg
    if calibrate:
        cfg = PeriodicConfig.from_dict({**asdict(cfg), "contraction": "off"})
    model = PeriodicDS(cfg, coef).double()
    if warp:
        with torch.no_grad():
            for k in _WARP_ARRAYS:
                getattr(model, k).copy_(getattr(warp_model, k))
    # b from the demos' approach: normal speed ≈ −φ(g − δ) b where the demos are off the cycle
    with torch.no_grad():
        fld = model.to_field()
        g, q, _ = fld._g(Y, False)
        vn = -(Vel[:, :2] * q).sum(1) / np.linalg.norm(q, axis=1)
        e = g - cfg.delta
        off = np.abs(e) > 0.1
        est = vn[off] * np.sqrt(1 + e[off] ** 2) / e[off]
        b0 = float(np.clip(np.median(est), 0.05, 50.0)) if off.sum() > 10 else 1.0
        model.raw_b.fill_(math.log(math.expm1(b0)))

    stride = max(1, int(math.ceil(len(Z) / max_samples))) if not settings.batch else 1
    Zt, Vt = torch.tensor(Z[::stride]), torch.tensor(Vel[::stride])
    Yon = torch.tensor(y_on)
    Box = torch.tensor(box) if warp else None
    v_scale = float((Vel ** 2).sum(1).mean())
    n = len(Zt)
    gen = torch.Generator().manual_seed(settings.seed)
    z_var = float(Z[:, 2:].var(0).mean()) + 1e-12 if d > 2 else 1.0
    if d > 2:
        with torch.no_grad():
            model.c2.copy_(torch.tensor(Z[:, 2:].mean(0)))

    def loss_fn(it: int) -> torch.Tensor:
        if settings.batch and settings.batch < n:
            idx = torch.randint(0, n, (settings.batch,), generator=gen)
            zb, vb = Zt[idx], Vt[idx]
        else:
            zb, vb = Zt, Vt
        vel = ((model(zb) - vb) ** 2).sum(1).mean() / v_scale
        cyc = (0.5 * torch.log(model.g(Yon))).pow(2).mean()
        loss = vel + 10.0 * cyc
        if warp:
            loss = loss + distortion * model.warp_distortion(Box)
        if d > 2:          # the extra dims' surfaces fitted to the demos' positions
            yb = zb[:, :2] - torch.tensor(cfg.centre, dtype=zb.dtype)
            loss = loss + ((model.surface(yb) - zb[:, 2:]) ** 2).mean() / z_var
        return loss

    result = optimise(model, loss_fn, settings, "periodic fit", progress=progress)
    field = model.to_field()
    if calibrate:
        index = field.contraction_index(np.concatenate([Z, field.cycle(512)]))
        varsigma = float(np.max(index) + 5.0 * final_cfg.temperature)
        model.config = PeriodicConfig.from_dict({**asdict(final_cfg), **{k: v for k, v in asdict(cfg).items()
                                                 if k not in ("contraction", "varsigma")}, "varsigma": varsigma})
        field = model.to_field()
    seconds = time.monotonic() - t0
    with torch.no_grad():
        pred = field.velocity(Z)
    info = {"train_seconds": seconds, "iterations": result.iterations, "loss": result.best_loss,
            "vrmse": float(np.sqrt(((pred - Vel) ** 2).sum(1).mean())),
            "cycle_rms": float(np.sqrt(np.mean((0.5 * np.log(field._g(y_on, False)[0])) ** 2))),
            "period": field.period(), "demo_period": _demo_period(z, t, c0),
            "direction": direction, "centre": list(c0), "v_min": v_min,
            "contraction": model.config.contraction, "varsigma": model.config.varsigma}
    return field, info


def _star_shaped(z: list[np.ndarray], c0: np.ndarray, back: float = 0.1, stride: int = 5) -> bool:
    """Do the demos go round c0, their angle about it moving backwards on at most ``back`` of the
    on-cycle steps (a ray from c0 crossing the loop more than twice makes it move backwards)?
    Steps of ``stride`` samples, so that sensor noise on slow stretches does not count."""
    fractions = []
    for zi in z:
        y = zi[:, :2] - c0
        m = _on_cycle_mask(y)
        dth = np.diff(np.unwrap(np.arctan2(y[m, 1], y[m, 0]))[::stride])
        if len(dth) < 10 or abs(dth.sum()) < 1.8 * np.pi:
            return False
        fractions.append(np.mean(np.sign(dth) == -np.sign(dth.sum())))
    return float(np.mean(fractions)) <= back


def _box_points(xy: np.ndarray, c0: np.ndarray, n: int = 20) -> np.ndarray:
    """An n × n grid over the samples' bounding box doubled in width about its middle, relative to c0:
    where starts come from, and where Φ is not held by any sample."""
    lo, hi = xy.min(0), xy.max(0)
    mid, half = 0.5 * (lo + hi), hi - lo
    u = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(mid[0] + u * half[0], mid[1] + u * half[1])
    return np.stack([gx.ravel(), gy.ravel()], 1) - c0


def _fit_warp(model: "PeriodicDS", z: list[np.ndarray], c0: np.ndarray, y_on: np.ndarray, progress: bool,
              box: np.ndarray, distortion: float, iterations: int = 600) -> int:
    """Fit Φ (``model``'s coupling layers) so that the on-cycle samples land on a circle of the loop's
    area, at the phase of their nearest point along one demonstrated revolution (arclength), with
    Φ(c0) = 0 by construction, plus ``distortion`` × Φ's mean distortion on the ``box`` points.
    Returns the direction of travel (Φ preserves orientation: det J > 0)."""
    from scipy.spatial import cKDTree

    longest = max(z, key=len)[:, :2] - c0
    ang = np.unwrap(np.arctan2(longest[:, 1], longest[:, 0]))
    start = np.nonzero(np.abs(ang[-1] - ang) >= 2 * np.pi)[0]
    loop = longest[start[-1]:] if len(start) else longest
    seg = np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    area = 0.5 * float(np.sum(loop[:, 0] * np.roll(loop[:, 1], -1) - np.roll(loop[:, 0], -1) * loop[:, 1]))
    direction = 1 if area >= 0 else -1
    phase = 2 * np.pi * direction * s[cKDTree(loop).query(y_on)[1]]
    r0 = math.sqrt(abs(area) / math.pi)
    Yt = torch.tensor(y_on)
    target = torch.tensor(r0 * np.stack([np.cos(phase), np.sin(phase)], 1))
    params = [model.vW1, model.vb1, model.vW2, model.vb2]
    settings = TrainSettings(lr=1e-2, iterations=iterations, lr_decay=0.995, lr_decay_every=1, patience=iterations)
    Box = torch.tensor(box)

    def loss(k: int) -> torch.Tensor:
        fit = ((model.warp(Yt)[0] - target) ** 2).sum(1).mean() / r0 ** 2
        return fit + distortion * model.warp_distortion(Box)

    optimise(params, loss, settings, "periodic fit (warp)", progress=progress)
    return direction


def _demo_period(z: list[np.ndarray], t: list[np.ndarray], c0: np.ndarray) -> float:
    """Mean time per revolution over the demos' on-cycle parts."""
    periods = []
    for zi, ti in zip(z, t):
        y = zi[:, :2] - c0
        m = _on_cycle_mask(y)
        ang = np.unwrap(np.arctan2(y[m, 1], y[m, 0]))
        if len(ang) > 2 and abs(ang[-1] - ang[0]) > np.pi:
            periods.append((ti[m][-1] - ti[m][0]) * 2 * np.pi / abs(ang[-1] - ang[0]))
    return float(np.mean(periods)) if periods else float("nan")


__all__ = ["PeriodicConfig", "PeriodicDS", "PeriodicField", "fit_periodic", "CONTRACTION_FORMS"]
