"""Point-to-point stable dynamical system (paper eq. 9–15), made well-posed (DESIGN §2).

Coordinates are normalised: target at the origin, data in about [-1, 1]; time is not normalised.
With ``r = |z|`` and the direction ``u = z / r``::

    V(z)  = (G(u) + δ) · r²                  G ≥ 0: softplus output of an MLP on the direction u
    f̃(z)  = A·tanh(F(z)) − A·tanh(F(0))      F: MLP; bounded, and f̃(0) = 0              (hole 2)
    s     = ∇V · f̃
    β(z)  = 2κ V / (1 + r²/ρ²)  (= κ ∇V·z / (1 + r²/ρ²))
    ż     = f̃ − [ s + α s² / (1 + |∇V|) + β ] · ∇Vᵀ / |∇V|²                       (eq. 13–15)

i.e. ``f1 = R1 f̃ = f̃ − s ∇Vᵀ/|∇V|²`` (tangent to the level set) plus
``f2 = −(α' s² + β) ∇Vᵀ/|∇V|²`` with ``α' = α / (1 + |∇V|)``; α > 0 and κ ≥ κ_min are learned
scalars ("adaptively learned"). Hence, for every z ≠ 0,

    V̇ = −α s² / (1 + |∇V|) − 2κ V / (1 + r²/ρ²) < 0.

Hole 1: β vanishes at the target like r², so ż is continuous with ż(0) = 0 (no 1/|z| blow-up).
It is also a *rate floor*: near the target V decays at least like e^(−2κ t) whatever the networks
learned. (A first version used DESIGN's ``β = b|∇V|²``; its floor scales with the learned size of
G, training shrank it, and on LASA 23% of the grid starts of Angle were still > 1 mm from the target
after 5 demo durations; with the κ floor every start converges. A wider floor, ρ = 0.5, costs
accuracy — mean SEA over the 30 shapes 150 vs 131.5 mm² at ρ = 0.3 — because it forces inward
motion across the data.) Bounded speed everywhere:
``|ż| ≤ |f̃| + α |f̃|² + κ ρ / 2`` with ``|f̃_i| ≤ 2A``.

Hole 3 (no spurious critical point of V) is closed by structure: G depends on the direction only,
so ``∇G·z = 0`` and ``∇V·z = 2 (G + δ) r² > 0`` for every z ≠ 0, exactly — no penalty, nothing
left to hope for; ``learn check`` verifies it numerically anyway. V is C¹ with ∇V(0) = 0
(``∇V = 2(G+δ) z + r (I − u uᵀ) ∇_u G``) and V ≥ δ r² is radially unbounded, so the system is
globally asymptotically stable. The price is that all level sets of V are scaled copies of one
star-shaped curve. Measured against an *unconstrained* general g(z) (V = (g(z)+δ)|z|², same
sizes and training; an upper bound on what a penalised general g could reach), SEA in mm² on
LASA: Angle 150 vs 186, Leaf_1 124 vs 258, Snake 213 vs 148 — no loss on average — while the
general g violated ∇V·z > 0 on 0.1–0.2 % of samples in a box 10× the data (spurious equilibria
that a penalty can only make rarer and ``learn check`` would then reject).

∇_u G is written in closed form (a hand-written backward pass of the small MLP), so training needs a
single autograd pass and the numpy twin :class:`DiscreteField` needs no autograd at all.

Training (``fit_discrete``), two phases run by :func:`learn.train.optimise`:
1. eq. (3): mean squared velocity error on the demo states (``v = np.gradient(z, t)``);
2. the same plus ``rollout_weight`` × a shooting position loss: from points along the demos
   (sub-sampled by ``rollout_stride``), integrate the model with RK4 (step = stride·dt) for
   ``rollout_horizon`` steps and penalise the position error against the demo. With the defaults
   (stride 50, horizon 20) each LASA demo is one segment from its first point to its end. Velocity
   error alone lets timing drift accumulate along the rollout (DESIGN §2): on Leaf_1, 1500
   velocity-only iterations give SEA 383 mm², the "fast" preset 189.

Training is bound by PyTorch's per-op overhead (small tensors, a long sequential RK4 graph), so
the field is computed with fused multiply-adds and the z-independent parts (F(0), α, 2κρ²) once per
iteration (:meth:`DiscreteDS.constants`), not once per RK4 stage: a rollout iteration costs ~22%
less for the same numbers. Short multiple-shooting windows (horizon 5 from every sub-sampled demo
point) were measured too and are not used: cheaper, but they lose the drift correction of the full
rollout (hard-subset SEA: Leaf_1 417 vs 176, Sshape 398 vs 363 mm²), as did a coarser RK4 step
(stride 75: WShape 440 vs 134 mm², and a grid start of Line failing to converge).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch import nn

from learn.train import TrainSettings, optimise, set_seed

_TINY = float(np.finfo(np.float64).tiny)  # keeps r and |∇V| smooth at z = 0, where ż = 0 exactly


@dataclass
class DiscreteConfig:
    dim: int = 2
    hidden_f: tuple[int, ...] = (64, 64)   # velocity network F (tanh)
    hidden_g: tuple[int, ...] = (32,)      # Lyapunov shape network G on the direction (tanh)
    delta: float = 0.1                     # δ in V = (G + δ) r²
    speed_bound: float = 2.0               # A: |f̃_i| ≤ 2A (normalised units / s)
    alpha_init: float = 1.0                # α (learned, > 0)
    kappa_init: float = 1.5                # κ (learned, ≥ kappa_min): V decays at least like e^(−2κt) near 0
    kappa_min: float = 1.0
    rho: float = 0.3                       # ρ: the κ-floor fades as 1/(1 + r²/ρ²) away from the target
    learn_alpha_kappa: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden_f"], d["hidden_g"] = list(self.hidden_f), list(self.hidden_g)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DiscreteConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"discrete model config: unknown keys {sorted(unknown)}")
        d = dict(d)
        for key in ("hidden_f", "hidden_g"):
            if key in d:
                d[key] = tuple(int(h) for h in d[key])
        return cls(**d)


def _mlp(sizes: list[int]) -> nn.ModuleList:
    return nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))


def _inv_softplus(y: float) -> float:
    return math.log(math.expm1(y))


class DiscreteDS(nn.Module):
    def __init__(self, config: DiscreteConfig):
        super().__init__()
        self.config = c = config
        self.f_layers = _mlp([c.dim, *c.hidden_f, c.dim])
        self.g_layers = _mlp([c.dim, *c.hidden_g, 1])
        with torch.no_grad():  # start near an isotropic V and a small f̃: a gentle, stable field
            self.g_layers[-1].weight.mul_(0.1)
            self.g_layers[-1].bias.fill_(0.0)
            self.f_layers[-1].weight.mul_(0.1)
        raw_a = torch.tensor(_inv_softplus(c.alpha_init))
        raw_k = torch.tensor(_inv_softplus(max(c.kappa_init - c.kappa_min, 1e-3)))
        if c.learn_alpha_kappa:
            self.raw_alpha, self.raw_kappa = nn.Parameter(raw_a), nn.Parameter(raw_k)
        else:
            self.register_buffer("raw_alpha", raw_a)
            self.register_buffer("raw_kappa", raw_k)

    # -- the two networks -------------------------------------------------------------------
    def F(self, z: torch.Tensor) -> torch.Tensor:
        h = z
        for layer in self.f_layers[:-1]:
            h = torch.tanh(layer(h))
        return self.config.speed_bound * torch.tanh(self.f_layers[-1](h))

    def G_and_grad(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """G(u) = softplus(MLP(u)) (N, 1) and its gradient dG/du (N, k) by a hand-written backward pass."""
        hs, h = [], u
        for layer in self.g_layers[:-1]:
            h = torch.tanh(layer(h))
            hs.append(h)
        pre = self.g_layers[-1](h)                                            # (N, 1)
        grad = torch.sigmoid(pre) * self.g_layers[-1].weight                  # (N, H_last)
        for layer, h in zip(reversed(self.g_layers[:-1]), reversed(hs)):
            grad = (grad * (1 - h * h)) @ layer.weight
        return nn.functional.softplus(pre), grad

    @property
    def alpha(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw_alpha)

    @property
    def kappa(self) -> torch.Tensor:
        return self.config.kappa_min + nn.functional.softplus(self.raw_kappa)

    # -- the Lyapunov function and the field -------------------------------------------------
    def lyapunov_and_grad(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        V, gV, _ = self._lyapunov_terms(z)
        return V[:, 0], gV

    def _lyapunov_terms(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """V (N, 1), ∇V (N, k) and r² (N, 1)."""
        rr = (z * z).sum(1, keepdim=True)
        inv_r = (rr + torch.finfo(z.dtype).tiny).rsqrt()
        u, r = z * inv_r, rr * inv_r            # r = |z|, but exactly 0 with a finite derivative at z = 0
        G, dG = self.G_and_grad(u)
        k = G + self.config.delta
        tangential = torch.addcmul(dG, (dG * u).sum(1, keepdim=True), u, value=-1)   # (I − u uᵀ) ∇_u G
        return k * rr, torch.addcmul(r * tangential, k, z, value=2), rr

    def lyapunov(self, z: torch.Tensor) -> torch.Tensor:
        return self.lyapunov_and_grad(z)[0]

    def constants(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The parts of the field that do not depend on z — F(0), α, 2κρ² — computed once per
        training iteration and shared by every RK4 stage (training is per-op-overhead bound)."""
        return (self.F(self.f_layers[0].weight.new_zeros(1, self.config.dim)), self.alpha,
                2 * self.kappa * self.config.rho ** 2)

    def forward(self, z: torch.Tensor, constants: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        # the equations of the module docstring, with fused multiply-adds (training is bound by per-op cost)
        F0, alpha, two_kappa_rho2 = constants if constants is not None else self.constants()
        V, gV, rr = self._lyapunov_terms(z)
        ft = self.F(z) - F0
        gg = (gV * gV).sum(1, keepdim=True) + torch.finfo(z.dtype).tiny
        s = (gV * ft).sum(1, keepdim=True)
        beta = two_kappa_rho2 * V / (rr + self.config.rho ** 2)             # = 2κV / (1 + r²/ρ²)
        normal = torch.addcdiv(s + beta, alpha * s * s, 1 + gg.sqrt())      # s + α s²/(1 + |∇V|) + β
        return torch.addcmul(ft, normal / gg, gV, value=-1)

    def to_field(self) -> "DiscreteField":
        arrays = {}
        for name, layers in (("f", self.f_layers), ("g", self.g_layers)):
            for i, layer in enumerate(layers):
                arrays[f"{name}.W{i}"] = layer.weight.detach().double().numpy().copy()
                arrays[f"{name}.b{i}"] = layer.bias.detach().double().numpy().copy()
        arrays["alpha"] = np.array(float(self.alpha.detach()), dtype=np.float64)
        arrays["kappa"] = np.array(float(self.kappa.detach()), dtype=np.float64)
        return DiscreteField(self.config.to_dict(), arrays)


class DiscreteField:
    """Numpy twin of :class:`DiscreteDS` (the ``learn.motion.Field`` protocol): no autograd."""

    def __init__(self, config: dict, arrays: dict[str, np.ndarray]):
        self.cfg = DiscreteConfig.from_dict(config)
        self.config = self.cfg.to_dict()
        self.dim = self.cfg.dim
        n_f, n_g = len(self.cfg.hidden_f) + 1, len(self.cfg.hidden_g) + 1
        try:
            Wf = [np.asarray(arrays[f"f.W{i}"], np.float64) for i in range(n_f)]
            bf = [np.asarray(arrays[f"f.b{i}"], np.float64) for i in range(n_f)]
            Wg = [np.asarray(arrays[f"g.W{i}"], np.float64) for i in range(n_g)]
            bg = [np.asarray(arrays[f"g.b{i}"], np.float64) for i in range(n_g)]
            self.alpha, self.kappa = float(arrays["alpha"]), float(arrays["kappa"])
        except KeyError as e:
            raise ValueError(f"discrete model: missing array {e.args[0]!r}") from None
        sizes_f = [self.dim, *self.cfg.hidden_f, self.dim]
        sizes_g = [self.dim, *self.cfg.hidden_g, 1]
        for name, Ws, bs, sizes in (("f", Wf, bf, sizes_f), ("g", Wg, bg, sizes_g)):
            for i, (W, b) in enumerate(zip(Ws, bs)):
                if W.shape != (sizes[i + 1], sizes[i]) or b.shape != (sizes[i + 1],):
                    raise ValueError(f"discrete model: array {name}.W{i}/{name}.b{i} has shape "
                                     f"{W.shape}/{b.shape}, config wants {(sizes[i + 1], sizes[i])}")
                if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                    raise ValueError(f"discrete model: array {name}.W{i} or {name}.b{i} is not finite")
        self.arrays = {**{f"f.W{i}": W for i, W in enumerate(Wf)}, **{f"f.b{i}": b for i, b in enumerate(bf)},
                       **{f"g.W{i}": W for i, W in enumerate(Wg)}, **{f"g.b{i}": b for i, b in enumerate(bg)},
                       "alpha": np.array(self.alpha), "kappa": np.array(self.kappa)}
        # transposed copies for row-batch products, and F(0) once
        self._f = [(W.T.copy(), b) for W, b in zip(Wf, bf)]
        self._g = [(W.T.copy(), b) for W, b in zip(Wg, bg)]
        self._gW = [W for W in Wg]
        self._F0 = self._F(np.zeros((1, self.dim)))[0]
        self._f1 = list(zip(Wf, bf))                                   # for _velocity_one
        self._g1 = list(zip(Wg[:-1], bg[:-1])) + [(Wg[-1][0], float(bg[-1][0]))]
        h = np.zeros(self.dim)
        for W, b in self._f1[:-1]:
            h = np.tanh(W @ h + b)
        self._F0_one = (self.cfg.speed_bound * np.tanh(self._f1[-1][0] @ h + self._f1[-1][1])).tolist()

    @classmethod
    def from_arrays(cls, config: dict, arrays: dict[str, np.ndarray]) -> "DiscreteField":
        return cls(config, arrays)

    def _F(self, z: np.ndarray) -> np.ndarray:
        h = z
        for Wt, b in self._f[:-1]:
            h = np.tanh(h @ Wt + b)
        Wt, b = self._f[-1]
        return self.cfg.speed_bound * np.tanh(h @ Wt + b)

    def _V_grad(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rr = np.einsum("ij,ij->i", z, z)[:, None]
        r_safe = np.sqrt(rr + _TINY)
        u, r = z / r_safe, rr / r_safe
        hs, h = [], u
        for Wt, b in self._g[:-1]:
            h = np.tanh(h @ Wt + b)
            hs.append(h)
        Wt, b = self._g[-1]
        pre = (h @ Wt + b)[:, 0]
        G = np.logaddexp(0.0, pre)
        dG = (0.5 * (1 + np.tanh(0.5 * pre)))[:, None] * self._gW[-1]   # sigmoid, overflow-free
        for W, h in zip(reversed(self._gW[:-1]), reversed(hs)):
            dG = (dG * (1 - h * h)) @ W
        k = (G + self.cfg.delta)[:, None]
        grad = 2 * k * z + r * (dG - np.einsum("ij,ij->i", dG, u)[:, None] * u)
        return k[:, 0] * rr[:, 0], grad

    def _check(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"discrete model: expected points of shape (N, {self.dim}), got {z.shape}")
        return z

    def lyapunov(self, z: np.ndarray) -> np.ndarray:
        return self._V_grad(self._check(z))[0]

    def lyapunov_grad(self, z: np.ndarray) -> np.ndarray:
        return self._V_grad(self._check(z))[1]

    def velocity(self, z: np.ndarray) -> np.ndarray:
        z = self._check(z)
        if z.shape[0] == 1:
            return self._velocity_one(z[0])[None]
        V, gV = self._V_grad(z)
        ft = self._F(z) - self._F0
        ft[~np.any(z, axis=1)] = 0.0   # f̃(0) = 0 exactly (a batched product may round F(0) differently)
        gg, s = np.einsum("ij,ij->i", gV, gV), np.einsum("ij,ij->i", gV, ft)
        beta = 2 * self.kappa * V / (1 + np.einsum("ij,ij->i", z, z) / self.cfg.rho ** 2)
        normal = s + self.alpha * s * s / (1 + np.sqrt(gg + _TINY)) + beta
        return ft - (normal / (gg + _TINY))[:, None] * gV


    def _velocity_one(self, z: np.ndarray) -> np.ndarray:
        """The same equations for one point (the serving path): matrix-vector products in numpy,
        the k-vector algebra on Python floats, which costs far less than numpy's per-call overhead."""
        c = self.cfg
        zl = z.tolist()
        rr = sum(x * x for x in zl)
        inv_r = 1.0 / math.sqrt(rr + _TINY)
        u = z * inv_r
        hs, h = [], u
        for W, b in self._g1[:-1]:
            h = np.tanh(W @ h + b)
            hs.append(h)
        w_last, b_last = self._g1[-1]
        pre = float(w_last @ h) + b_last
        G = pre + math.log1p(math.exp(-pre)) if pre > 0 else math.log1p(math.exp(pre))
        dG = (1.0 / (1.0 + math.exp(-pre)) if pre > -700 else 0.0) * w_last
        for (W, _), h in zip(reversed(self._g1[:-1]), reversed(hs)):
            dG = (dG * (1 - h * h)) @ W
        k, r, dGl = G + c.delta, rr * inv_r, dG.tolist()
        dG_u = sum(d * x for d, x in zip(dGl, zl)) * inv_r
        gV = [2 * k * x + r * (d - dG_u * x * inv_r) for x, d in zip(zl, dGl)]
        h = z
        for W, b in self._f1[:-1]:
            h = np.tanh(W @ h + b)
        W, b = self._f1[-1]
        ft = [c.speed_bound * x - x0 for x, x0 in zip(np.tanh(W @ h + b).tolist(), self._F0_one)]
        gg, s = sum(g * g for g in gV), sum(g * f for g, f in zip(gV, ft))
        beta = 2 * self.kappa * k * rr / (1 + rr / c.rho ** 2)
        normal = s + self.alpha * s * s / (1 + math.sqrt(gg + _TINY)) + beta
        scale = normal / (gg + _TINY)
        return np.array([f - scale * g for f, g in zip(ft, gV)])


# -- training ---------------------------------------------------------------------------------

def _rk4_step(model: "DiscreteDS", z: torch.Tensor, dt: torch.Tensor, half_dt: torch.Tensor,
              sixth_dt: torch.Tensor, constants: tuple[torch.Tensor, ...]) -> torch.Tensor:
    k1 = model(z, constants)
    k2 = model(torch.addcmul(z, half_dt, k1), constants)
    k3 = model(torch.addcmul(z, half_dt, k2), constants)
    k4 = model(torch.addcmul(z, dt, k3), constants)
    return torch.addcmul(z, sixth_dt, k1 + k4 + 2 * (k2 + k3))


@dataclass
class _Segments:
    """Multiple-shooting segments cut from the (sub-sampled) demos."""
    start: torch.Tensor    # (M, k)
    target: torch.Tensor   # (M, H, k)
    dt: torch.Tensor       # (M, H, 1)


def _segments(z: list[np.ndarray], t: list[np.ndarray], horizon: int, stride: int) -> _Segments | None:
    starts, targets, dts = [], [], []
    for zi, ti in zip(z, t):
        keep = np.unique(np.r_[np.arange(0, len(zi), stride), len(zi) - 1])   # keep the end point
        zs, ts = zi[keep], ti[keep]
        if len(zs) < 2:
            continue
        H = min(horizon, len(zs) - 1)
        for j in range(0, len(zs) - H):
            starts.append(zs[j])
            targets.append(zs[j + 1:j + 1 + H])
            dts.append(np.diff(ts[j:j + 1 + H]))
    if not starts:
        return None
    H = min(len(x) for x in targets)   # demos of different lengths: cut segments to a common H
    f32 = torch.float32
    return _Segments(torch.tensor(np.array(starts), dtype=f32),
                     torch.tensor(np.array([x[:H] for x in targets]), dtype=f32),
                     torch.tensor(np.array([d[:H] for d in dts]), dtype=f32)[..., None])


@dataclass
class FitOptions:
    """Model and loss choices for :func:`fit_discrete` that are not optimiser settings."""
    config: DiscreteConfig = field(default_factory=DiscreteConfig)
    rollout_stride: int = 50          # sub-sample the demos by this for the rollout loss (RK4 step = stride·dt)
    velocity_stride: int = 8          # sub-sample the demos by this for the velocity loss (1000-sample demos are redundant)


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


def fit_discrete(z: list[np.ndarray], t: list[np.ndarray], settings: TrainSettings,
                 progress: bool = True, options: FitOptions | None = None) -> tuple[DiscreteField, dict]:
    """Fit the stable point-to-point DS to demos ``z[i]`` (n_i, k) (normalised) at times ``t[i]`` (n_i,)."""
    options = options or FitOptions()
    zs, ts = _checked_demos(z, t)
    dim = zs[0].shape[1]
    cfg = DiscreteConfig(**{**asdict(options.config), "dim": dim})
    set_seed(settings.seed)
    vel = [np.gradient(a, b, axis=0) for a, b in zip(zs, ts)]
    X = np.concatenate([a[::options.velocity_stride] for a in zs])
    Y = np.concatenate([a[::options.velocity_stride] for a in vel])
    keep = np.any(X != 0, axis=1)   # at the target ż = 0 by construction: nothing to learn there
    X, Y = torch.tensor(X[keep], dtype=torch.float32), torch.tensor(Y[keep], dtype=torch.float32)
    v_scale = float((Y ** 2).sum(1).mean())   # normalises the velocity loss to ~1 at the start
    p_scale = float((X ** 2).sum(1).mean())
    segs = (_segments(zs, ts, settings.rollout_horizon, options.rollout_stride)
            if settings.rollout_iterations > 0 else None)
    model = DiscreteDS(cfg)
    gen = torch.Generator().manual_seed(settings.seed)

    def velocity_loss(constants: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        if settings.batch is None or settings.batch >= len(X):
            xb, yb = X, Y
        else:
            idx = torch.randint(len(X), (settings.batch,), generator=gen)
            xb, yb = X[idx], Y[idx]
        return ((model(xb, constants) - yb) ** 2).sum(1).mean() / v_scale

    def rollout_loss(constants: tuple[torch.Tensor, ...]) -> torch.Tensor:
        m = len(segs.start)
        idx = (torch.randperm(m, generator=gen)[:settings.rollout_segments]
               if settings.rollout_segments < m else None)
        start, target, dt = ((segs.start, segs.target, segs.dt) if idx is None
                             else (segs.start[idx], segs.target[idx], segs.dt[idx]))
        half_dt, sixth_dt = 0.5 * dt, dt / 6
        zk, path = start, []
        for steps in zip(dt.unbind(1), half_dt.unbind(1), sixth_dt.unbind(1)):
            zk = _rk4_step(model, zk, *steps, constants)
            path.append(zk)
        return ((torch.stack(path, 1) - target) ** 2).sum(2).mean() / p_scale

    result = optimise(model, lambda k: velocity_loss(), settings, "fit discrete", progress=progress)
    iterations, seconds = result.iterations, result.seconds
    if segs is not None:
        phase2 = replace(settings, lr=settings.rollout_lr, iterations=settings.rollout_iterations)

        def combined_loss() -> torch.Tensor:
            constants = model.constants()
            return velocity_loss(constants) + settings.rollout_weight * rollout_loss(constants)

        result = optimise(model, lambda k: combined_loss(), phase2, "fit discrete (rollout)", progress=progress)
        iterations, seconds = iterations + result.iterations, seconds + result.seconds
    field_ = model.double().to_field()
    info = {"iterations": iterations, "final_loss": result.final_loss, "best_loss": result.best_loss,
            "seconds": seconds, "settings": settings.to_dict(), "config": cfg.to_dict(),
            "rollout_stride": options.rollout_stride}
    return field_, info


__all__ = ["DiscreteConfig", "DiscreteDS", "DiscreteField", "FitOptions", "fit_discrete"]
