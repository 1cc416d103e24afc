"""Φ, a diffeomorphism of the plane that makes a loop star-shaped: "unbending" maps about bays.

A loop that is not star-shaped about any point (a C, a horseshoe, a deep kidney, an S) bends round
one or more *bays*: regions outside it that it wraps round. Seen from a point O deep in a bay, the
loop occupies a sector of directions wider than a half turn and leaves a free sector (the bay's
mouth). An **angular map** about O squeezes the occupied sector and widens the free one, ray by
ray, without moving anything along the rays::

    y = O + r (cos θ, sin θ)   ↦   A(y) = O + r (cos θ', sin θ'),   θ' = θ + β(r) η(θ)

* ``η`` is the zero-mean part of a circle map h with ``h'(θ) = (P(θ)² + ε) / mean(P² + ε)``, P a
  trigonometric polynomial of degree M stored with the map: ``h' > 0`` by construction and
  η = ∫(h' − 1) is a trigonometric polynomial of degree 2M computed from P exactly
  (``_eta_coefficients``) — a stored map cannot be non-monotone, whatever its numbers;
* ``β(r) ∈ [0, 1]`` is 0 for r ≤ ρ₀ (the map is the identity about O), 1 on [ρ₁, ρ₂] (where the
  bay's loop lies), 0 again for r ≥ ρ₃ (the identity far away; C² quintic steps in log r between).

For every r, ``θ ↦ θ + β η(θ)`` has derivative ``(1 − β) + β h'(θ) > 0``: a diffeomorphism of each
circle about O onto itself, so A is a C² diffeomorphism of the plane onto itself with
``det ∂A/∂y = (1 − β) + β h' > 0``. Compositions of such maps (one per bay) are diffeomorphisms too.
That is all ``learn.periodic`` needs: g = g★∘(Φ − p) with g★ star-shaped about 0 has no critical
point but Φ⁻¹(p) (∇g = Jᵀ∇g★ and J is invertible), whatever the maps are.

:func:`unbend` builds Φ for a given loop greedily: while the loop is not star-shaped with a margin,
try maps about the deepest bay points (several local radii and squeeze targets) and keep the one
that leaves the loop most star-shaped (:func:`best_star_centre`: the largest, over interior points
c, of the smallest sine of the angle between the ray from c and the loop's tangent). The search is
deterministic: no seed, no optimiser.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STAR_GOOD = 0.15       # a loop whose star quality (see star_quality) reaches this is left alone
MAX_MAPS = 4           # bays unbent at most
HARMONICS = 8          # M, degree of P (η has degree 2M)
FLOOR = 0.05           # ε in h' = (P² + ε)/mean(P² + ε): the strongest squeeze is about ε/mean
MAX_CONDITION = 10.0   # Φ's largest condition number over the loop's box doubled (a stiff flow otherwise)


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The C² quintic step 6x⁵ − 15x⁴ + 10x³ on [0, 1] (0 below, 1 above) and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x), 30.0 * x * x * (1.0 - x) ** 2


def _eta_coefficients(P: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin coefficients (k = 1..2M) of η = ∫(h' − 1), h' = (P² + ε)/mean(P² + ε), P given as
    [a0, a1..aM, b1..bM]; exact (the square of a trigonometric polynomial by convolution)."""
    M = (len(P) - 1) // 2
    c = np.zeros(2 * M + 1, dtype=np.complex128)          # P = Σ_{k=-M..M} c_k e^{ikθ}, c at index k + M
    c[M] = P[0]
    c[M + 1:] = 0.5 * (P[1:M + 1] - 1j * P[M + 1:])
    c[:M] = np.conj(c[M + 1:][::-1])
    d = np.convolve(c, c)                                  # P², index k + 2M
    mean = float(d[2 * M].real) + floor
    k = np.arange(1, 2 * M + 1)
    dk = d[2 * M + 1:] / mean                              # e^{ikθ} coefficients of h' − 1, k ≥ 1
    # h' − 1 = Σ_k 2 Re(d_k e^{ikθ}) = Σ_k (2 Re d_k) cos kθ − (2 Im d_k) sin kθ; integrate term by term
    A, B = 2.0 * dk.real, -2.0 * dk.imag
    return -B / k, A / k


@dataclass(frozen=True)
class AngularMap:
    """One map θ' = θ + β(r) η(θ) about ``O`` (see the module docstring)."""

    O: np.ndarray          # (2,) the bay point
    rho: np.ndarray        # (4,) ρ₀ < ρ₁ ≤ ρ₂ < ρ₃
    P: np.ndarray          # (2M + 1,) [a0, a1..aM, b1..bM]
    shift: float = 0.0     # added to η: which direction the squeeze leaves in place
    floor: float = FLOOR

    def __post_init__(self) -> None:
        O, rho, P = (np.asarray(v, dtype=np.float64) for v in (self.O, self.rho, self.P))
        if O.shape != (2,) or rho.shape != (4,) or P.ndim != 1 or len(P) % 2 != 1:
            raise ValueError("unbending map: O must be (2,), rho (4,), P (2M + 1,)")
        if not (np.isfinite(O).all() and np.isfinite(rho).all() and np.isfinite(P).all()
                and math.isfinite(self.shift) and abs(self.shift) <= 2 * math.pi):
            raise ValueError("unbending map: NaN/inf (or a shift beyond a turn)")
        if not (0 < rho[0] < rho[1] <= rho[2] < rho[3]) or not (self.floor > 0):
            raise ValueError("unbending map: radii must satisfy 0 < ρ0 < ρ1 <= ρ2 < ρ3, floor > 0")
        ea, eb = _eta_coefficients(P, float(self.floor))
        k = np.arange(1, len(ea) + 1)
        w = ea - 1j * eb                                  # η = Re Σ_k w_k e^{ikθ}, η' = Re Σ_k i k w_k e^{ikθ}
        for name, v in (("O", O), ("rho", rho), ("P", P), ("_ea", ea), ("_eb", eb), ("_k", k.astype(np.float64)),
                        ("_kint", k), ("_W2", np.stack([w, 1j * k * w])),
                        ("_one", (float(O[0]), float(O[1]), *(float(r) for r in rho), math.log(rho[0]),
                                  math.log(rho[2]), math.log(rho[1] / rho[0]), math.log(rho[3] / rho[2])))):
            object.__setattr__(self, name, v)

    def beta(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """β(r) and β'(r): quintic steps in log r (so the shear r β' η they add is scale-free,
        at most 1.875 |η| / ln(ρ₁/ρ₀) on the way up and 1.875 |η| / ln(ρ₃/ρ₂) on the way down)."""
        r0, r1, r2, r3 = self.rho
        lr = np.log(np.maximum(r, 1e-300))
        l01, l23 = math.log(r1 / r0), math.log(r3 / r2)
        up, dup = _smoothstep((lr - math.log(r0)) / l01)
        dn, ddn = _smoothstep((lr - math.log(r2)) / l23)
        inv = 1.0 / np.maximum(r, 1e-300)
        return up * (1.0 - dn), (dup / l01 * (1.0 - dn) - up * ddn / l23) * inv

    def eta(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """η(θ) and η'(θ)."""
        kt = theta[:, None] * self._k
        cs, sn = np.cos(kt), np.sin(kt)
        return cs @ self._ea + sn @ self._eb + self.shift, (cs * self._k) @ self._eb - (sn * self._k) @ self._ea

    def apply(self, y: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """A(y) (N, 2) and ∂A/∂y (N, 2, 2)."""
        d = y - self.O
        r = np.sqrt((d * d).sum(1))
        th = np.arctan2(d[:, 1], d[:, 0])
        be, dbe = self.beta(r)
        e, de = self.eta(th)
        t2 = th + be * e
        u2 = np.stack([np.cos(t2), np.sin(t2)], 1)
        x = self.O + r[:, None] * u2
        if not jacobian:
            return x, None
        safe = np.where(r > 0, r, 1.0)
        u = np.where(r[:, None] > 0, d / safe[:, None], np.array([1.0, 0.0]))
        v = np.stack([-u[:, 1], u[:, 0]], 1)
        v2 = np.stack([-u2[:, 1], u2[:, 0]], 1)
        a = u2 + (r * dbe * e)[:, None] * v2                 # ∂A/∂r
        c = (1.0 + be * de)[:, None] * v2                    # ∂A/∂θ / r
        J = a[:, :, None] * u[:, None, :] + c[:, :, None] * v[:, None, :]
        return x, J

    def apply_one(self, y0: float, y1: float) -> tuple[float, float, float, float, float, float]:
        """``apply`` for one point in plain floats: (x0, x1, J00, J01, J10, J11)."""
        o0, o1, r0, r1, r2, r3, lr0, lr2, l01, l23 = self._one
        d0, d1 = y0 - o0, y1 - o1
        r = math.sqrt(d0 * d0 + d1 * d1)
        if r <= r0 or r >= r3:
            return y0, y1, 1.0, 0.0, 0.0, 1.0
        u0, u1 = d0 / r, d1 / r
        e, de = (self._W2 @ (complex(u0, u1) ** self._kint)).real.tolist()    # Σ over e^{ikθ}
        e += self.shift
        lr = math.log(r)
        x = min(max((lr - lr0) / l01, 0.0), 1.0)
        w = min(max((lr - lr2) / l23, 0.0), 1.0)
        up, dup = x * x * x * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2 / (l01 * r)
        dn, ddn = w * w * w * (10 - 15 * w + 6 * w * w), 30 * w * w * (1 - w) ** 2 / (l23 * r)
        be, dbe = up * (1 - dn), dup * (1 - dn) - up * ddn
        t2 = math.atan2(d1, d0) + be * e
        c2, s2 = math.cos(t2), math.sin(t2)
        a0, a1 = c2 - r * dbe * e * s2, s2 + r * dbe * e * c2
        k = 1.0 + be * de
        b0, b1 = -k * s2, k * c2
        # J = a uᵀ + b vᵀ with v = (−u1, u0)
        return (o0 + r * c2, o1 + r * s2, a0 * u0 - b0 * u1, a0 * u1 + b0 * u0, a1 * u0 - b1 * u1, a1 * u1 + b1 * u0)

    def invert(self, x: np.ndarray, iterations: int = 60) -> np.ndarray:
        """A⁻¹(x): r is kept; θ solves θ + β(r) η(θ) = θ' (safeguarded Newton: the left side is
        increasing in θ, by exactly 2π over a turn)."""
        d = x - self.O
        r = np.sqrt((d * d).sum(1))
        t2 = np.arctan2(d[:, 1], d[:, 0])
        be, _ = self.beta(r)
        bound = float(np.abs(self._ea).sum() + np.abs(self._eb).sum()) + abs(self.shift)   # ≥ |βη|
        lo, hi = t2 - bound - 1e-9, t2 + bound + 1e-9        # the root lies in between
        th = t2.copy()
        for _ in range(iterations):
            e, de = self.eta(th)
            f = th + be * e - t2
            done = np.abs(f) < 1e-13
            if done.all():
                break
            lo, hi = np.where(f < 0, th, lo), np.where(f > 0, th, hi)
            step = th - f / np.maximum(1.0 + be * de, 1e-12)
            th = np.where(done, th, np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi)))
        return self.O + r[:, None] * np.stack([np.cos(th), np.sin(th)], 1)


class Unbending:
    """Φ = A_L ∘ … ∘ A_1 (the identity when L = 0), with arrays for a model file."""

    def __init__(self, maps: list[AngularMap]):
        self.maps = list(maps)

    def __len__(self) -> int:
        return len(self.maps)

    def apply(self, y: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        x = np.array(y, dtype=np.float64)
        J = np.broadcast_to(np.eye(2), (len(x), 2, 2)).copy() if jacobian else None
        for m in self.maps:
            x, Jm = m.apply(x, jacobian)
            if jacobian:
                J = Jm @ J
        return x, J

    def apply_one(self, y0: float, y1: float) -> tuple[float, float, float, float, float, float]:
        j00, j01, j10, j11 = 1.0, 0.0, 0.0, 1.0
        for m in self.maps:
            y0, y1, a, b, c, d = m.apply_one(y0, y1)
            j00, j01, j10, j11 = a * j00 + b * j10, a * j01 + b * j11, c * j00 + d * j10, c * j01 + d * j11
        return y0, y1, j00, j01, j10, j11

    def invert(self, x: np.ndarray) -> np.ndarray:
        y = np.array(x, dtype=np.float64)
        for m in reversed(self.maps):
            y = m.invert(y)
        return y

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.maps:
            return {}
        return {"map_O": np.stack([m.O for m in self.maps]), "map_rho": np.stack([m.rho for m in self.maps]),
                "map_P": np.stack([m.P for m in self.maps]), "map_shift": np.array([m.shift for m in self.maps])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], count: int, harmonics: int, floor: float) -> "Unbending":
        if count == 0:
            return cls([])
        want = {"map_O": (count, 2), "map_rho": (count, 4), "map_P": (count, 2 * harmonics + 1), "map_shift": (count,)}
        for k, shape in want.items():
            if k not in arrays:
                raise ValueError(f"periodic model: missing array {k!r}")
            if np.shape(arrays[k]) != shape:
                raise ValueError(f"periodic model: array {k!r} has shape {np.shape(arrays[k])}, expected {shape}")
        return cls([AngularMap(arrays["map_O"][i], arrays["map_rho"][i], arrays["map_P"][i],
                               float(arrays["map_shift"][i]), floor) for i in range(count)])


# ---------------------------------------------------------------- building Φ for a loop
def inside(points: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Which of ``points`` the closed polyline ``loop`` encloses (even-odd rule: a horizontal ray's
    crossings)."""
    x0, y0 = loop[:, 0], loop[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    out = np.zeros(len(points), bool)
    for i in range(0, len(points), 512):
        px, py = points[i:i + 512, :1], points[i:i + 512, 1:]
        straddle = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        out[i:i + 512] = (np.sum(straddle & (xc > px), axis=1) % 2) == 1
    return out


def _grid(loop: np.ndarray, n: int, pad: float = 0.0) -> np.ndarray:
    lo, hi = loop.min(0), loop.max(0)
    p = pad * (hi - lo)
    gx, gy = np.meshgrid(np.linspace(lo[0] - p[0], hi[0] + p[0], n), np.linspace(lo[1] - p[1], hi[1] + p[1], n))
    return np.stack([gx.ravel(), gy.ravel()], 1)


def star_quality(loop: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """For each centre c, the smallest over the loop of the distance from c to the loop's tangent
    line (signed by the loop's orientation), divided by the loop's size (larger side of its box):
    > 0 iff the loop is star-shaped about c (the kernel of a star-shaped loop is where every tangent
    line passes on the same side), and g★'s gradient on the cycle is 2/(that distance) at most —
    the larger it is, the tamer the log-radius and the less stiff the flow."""
    tangent = np.roll(loop, -1, 0) - np.roll(loop, 1, 0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    area = 0.5 * float(np.sum(loop[:, 0] * np.roll(loop[:, 1], -1) - np.roll(loop[:, 0], -1) * loop[:, 1]))
    sign = (1.0 if area >= 0 else -1.0) / float((loop.max(0) - loop.min(0)).max())
    out = np.empty(len(centres))
    for i in range(0, len(centres), 256):                        # bounded memory
        d = loop[None] - centres[i:i + 256, None]
        out[i:i + 256] = sign * (d[..., 0] * tangent[None, :, 1] - d[..., 1] * tangent[None, :, 0]).min(1)
    return out


def best_star_centre(loop: np.ndarray, n: int = 32) -> tuple[float, np.ndarray]:
    """(quality, centre): the interior point of a grid over the loop's box with the largest
    :func:`star_quality`, refined once on a finer grid around it."""
    step = loop[:: max(1, len(loop) // 300)]
    grid = _grid(loop, n)
    within = inside(grid, step)
    if not within.any():
        return -1.0, loop.mean(0)
    cand = grid[within]
    q = star_quality(step, cand)
    c = cand[int(np.argmax(q))]
    h = (loop.max(0) - loop.min(0)) / (n - 1)
    fine = c + np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9)), -1).reshape(-1, 2) * h
    fine = fine[inside(fine, step)]
    qf = star_quality(step, fine)
    i = int(np.argmax(qf))
    return (float(qf[i]), fine[i]) if qf[i] > q.max() else (float(q.max()), c)


def _occupied(loop: np.ndarray, O: np.ndarray, bins: int = 720) -> tuple[float, float] | None:
    """(extent, direction of the free sector's middle) of the directions from O the loop points take;
    None when no direction is free."""
    a = np.arctan2(loop[:, 1] - O[1], loop[:, 0] - O[0])
    occ = np.zeros(bins, bool)
    occ[((a + math.pi) / (2 * math.pi) * bins).astype(int) % bins] = True
    if occ.all() or not occ.any():
        return None
    start = int(np.argmax(occ))                                  # walk the circle from an occupied bin
    r = np.roll(occ, -start)
    free = np.r_[False, ~r, False].astype(int)
    edges = np.flatnonzero(np.diff(free))
    runs = edges.reshape(-1, 2)
    lengths = runs[:, 1] - runs[:, 0]
    j = int(np.argmax(lengths))
    mid_bin = start + 0.5 * (runs[j, 0] + runs[j, 1])
    return 2 * math.pi * (1 - lengths[j] / bins), -math.pi + 2 * math.pi * (mid_bin % bins) / bins


def _extents(loop: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The angle the whole loop spans seen from each of ``points`` outside it (2π: every direction)."""
    out = np.empty(len(points))
    for i in range(0, len(points), 128):
        d = loop[None] - points[i:i + 128, None]
        ang = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
        out[i:i + 128] = np.minimum(ang.max(1) - ang.min(1), 2 * math.pi)
    return out


def _squeeze_map(loop: np.ndarray, O: np.ndarray, reach: float, target: float, hole: float, anchor: int,
                 fade: float = 3.0, harmonics: int = HARMONICS, floor: float = FLOOR,
                 smooth: float = math.radians(12.0)) -> AngularMap | None:
    """The map about O that squeezes the sector the loop's points within ``reach`` of O occupy to
    ``target`` radians (the free sector widened to match), acting between 0.15 and 0.85 × ``hole``
    (O's distance to the loop) and fading out between ``reach`` and ``fade`` × ``reach``. ``anchor``
    says which direction stays in place: 0 the sector's middle, −1 / +1 one of its edges."""
    near = loop[np.linalg.norm(loop - O, axis=1) <= reach]
    occ = _occupied(near, O) if len(near) > 3 else None
    if occ is None:
        return None
    extent, free_mid = occ
    if extent <= target:
        return None
    th = np.linspace(-math.pi, math.pi, 1024, endpoint=False)
    rel = np.angle(np.exp(1j * (th - free_mid - math.pi)))       # 0 opposite the free sector
    dens = np.where(np.abs(rel) < 0.5 * extent, target / extent, (2 * math.pi - target) / (2 * math.pi - extent))
    ker = np.exp(-0.5 * (np.angle(np.exp(1j * (th - th[0]))) / smooth) ** 2)
    dens = np.real(np.fft.ifft(np.fft.fft(dens) * np.fft.fft(ker / ker.sum())))
    # P: the first M harmonics of √(density − ε) (least squares on the even grid = the Fourier sums)
    F = np.fft.rfft(np.sqrt(np.maximum(dens - floor, 0.0))) / len(th) * np.exp(-1j * math.pi * np.arange(len(th) // 2 + 1))
    P = np.r_[F[0].real, 2 * F[1:harmonics + 1].real, -2 * F[1:harmonics + 1].imag]
    r2 = max(reach, 0.85 * hole)
    rho = np.array([0.15 * hole, 0.85 * hole, r2, fade * r2])
    m = AngularMap(O, rho, P, 0.0, floor)
    fixed = free_mid + math.pi + anchor * 0.5 * extent * 0.9          # the direction left in place
    return AngularMap(O, rho, P, float(-m.eta(np.array([fixed]))[0][0]), floor)


def _band_reach(loop: np.ndarray, O: np.ndarray, rays: int = 180) -> float | None:
    """How far from O the band that wraps round it reaches: along the rays from O whose first crossing
    of the loop is near the closest one (the bay's own wall), the largest second crossing."""
    th = np.linspace(-math.pi, math.pi, rays, endpoint=False)
    u = np.stack([np.cos(th), np.sin(th)], 1)
    a = loop - O
    e = np.roll(a, -1, 0) - a
    den = u[:, None, 0] * e[None, :, 1] - u[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / den
        s = (a[None, :, 0] * u[:, None, 1] - a[None, :, 1] * u[:, None, 0]) / den
    t = np.sort(np.where((s >= 0) & (s < 1) & (t > 0) & np.isfinite(t), t, np.inf), axis=1)
    if t.shape[1] < 2:
        return None
    wall = np.isfinite(t[:, 1]) & (t[:, 0] < 1.25 * t[:, 0].min())
    return float(1.1 * t[wall, 1].max()) if wall.any() else None


def _condition(J: np.ndarray) -> np.ndarray:
    """Condition numbers of 2 × 2 matrices (N, 2, 2)."""
    fro = (J * J).sum((1, 2))
    det = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
    s = np.sqrt(np.maximum(fro * fro - 4 * det * det, 0.0))
    return np.sqrt((fro + s) / np.maximum(fro - s, 1e-300))


def unbend(loop: np.ndarray, max_maps: int = MAX_MAPS) -> tuple[Unbending, np.ndarray, float]:
    """Φ for ``loop`` (n, 2, closed, roughly evenly sampled): (Φ, the star centre p in Φ's
    coordinates, the star quality of Φ(loop) about p). Φ is the identity when the loop is already
    star-shaped with quality ≥ ``STAR_GOOD``. A candidate map is kept only if Φ's condition number
    stays below ``MAX_CONDITION`` over the loop's box doubled (where the flow must not be stiff)."""
    from scipy.spatial import cKDTree

    loop = np.asarray(loop, dtype=np.float64)
    lo, hi = loop.min(0), loop.max(0)
    box = np.stack(np.meshgrid(*(np.linspace(m - s, m + s, 21) for m, s in zip(0.5 * (lo + hi), hi - lo))),
                   -1).reshape(-1, 2)
    box_J = np.broadcast_to(np.eye(2), (len(box), 2, 2)).copy()
    maps: list[AngularMap] = []
    P = loop
    q, p = best_star_centre(P)
    while q < STAR_GOOD and len(maps) < max_maps:
        size = float((P.max(0) - P.min(0)).max())
        coarse = P[:: max(1, len(P) // 200)]
        grid = _grid(P, 30, pad=0.1)
        grid = grid[~inside(grid, coarse)]                                 # outside the loop
        hole = cKDTree(P).query(grid)[0]
        extents = _extents(coarse, grid)
        deep = (extents > math.pi) & (hole > 0.05 * size)
        if not deep.any():
            break
        order = np.argsort(-(hole[deep] * (extents[deep] - math.pi)))[:4]
        best = (q, None, None)
        for O, h in zip(grid[deep][order], hole[deep][order]):
            far = 1.15 * float(np.linalg.norm(P - O, axis=1).max())
            band = _band_reach(coarse, O)
            reaches = [(3.0 * h, 3.0), (5.0 * h, 3.0), (far, 20.0)] + ([(band, 3.0), (1.3 * band, 3.0)] if band else [])
            for reach, fade in reaches:
                for target in (math.pi / 3, math.pi / 2, 2 * math.pi / 3):
                    for anchor in (0, -1, 1):
                        m = _squeeze_map(P, O, min(reach, far), target, h, anchor, fade=fade)
                        if m is None:
                            continue
                        q2, _ = best_star_centre(m.apply(coarse, jacobian=False)[0], n=20)
                        if q2 <= best[0]:
                            continue
                        Jm = m.apply(box, jacobian=True)[1] @ box_J
                        if _condition(Jm).max() <= MAX_CONDITION:
                            best = (q2, m, Jm)
        if best[1] is None or best[0] < q + 0.01:
            break
        maps.append(best[1])
        box = best[1].apply(box, jacobian=False)[0]
        box_J = best[2]
        P = best[1].apply(P, jacobian=False)[0]
        q, p = best_star_centre(P)
    return Unbending(maps), p, q


__all__ = ["AngularMap", "Unbending", "unbend", "best_star_centre", "star_quality", "inside",
           "STAR_GOOD", "HARMONICS", "FLOOR"]
