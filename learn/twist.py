"""A twist about the target, Φ(z) = Q(c r) z: each sphere r = |z| turned rigidly by an angle that grows with r.

With a rotation generator K (K = [[0, −1], [1, 0]] in 2-D; K = [ω]×, ω a unit axis, in 3-D; either way
K³ = −K), u = z / r and Q(α) = exp(α K) = I + sin α K + (1 − cos α) K²::

    Φ(z)  = Q(c r) z                 a diffeomorphism of Rᵈ: it fixes the origin and every sphere, Φ⁻¹ = Q(−c r)
    J     = Q (I + c K z uᵀ)         its Jacobian; det J = 1
    J⁻¹   = (I − c K z uᵀ) Qᵀ        (Sherman–Morrison: uᵀ K z = 0)
    Jᵀ g  = Qᵀ g + c u (K z · Qᵀ g)

A field f′ fitted to the twisted demos Φ(x) defines ż = J⁻¹ f′(Φ(z)), conjugate to ż′ = f′(z′) through Φ: the
same unique equilibrium at the origin, and V(z) = V′(Φ(z)) is a Lyapunov function of it (∇V = Jᵀ ∇V′, so
V̇ = ∇V′ · f′ < 0 wherever V′ decreases along f′), radially unbounded since |Φ(z)| = |z|.

Why: the discrete field's V′ (learn.discrete) is star-shaped, so a motion must cross each ray from the target
once, moving inwards. A demo that comes round to the target from behind (LASA's BendedLine) meets a ray again
further out, and the projection that keeps V̇ < 0 then bends the motion. In twisted coordinates the rays are
spirals, and such a demo can cross each of them inwards.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

TWIST_RATES = (0.125, 0.25, 0.5, 1.0)   # |c| tried, smallest first (rad per normalised unit of r; the data: r ≤ 1)
MAX_TWIST_RATE = 20.0             # a model file's rate beyond this is refused (a fit chooses from TWIST_RATES)
REVISIT_RATIO = 1.3               # a demo meeting a ray of the target again this much further out asks for a twist
_SAME_RAY = math.cos(math.radians(2.0))
_RAY_POINTS = 300                 # samples per demo compared pairwise (O(n²))


def generator(dim: int, axis: Sequence[float] = ()) -> np.ndarray:
    """K for a twist in the plane (2-D) or about the unit ``axis`` (3-D); a twist exists in no other dimension."""
    if dim == 2:
        return np.array([[0.0, -1.0], [1.0, 0.0]])
    if dim == 3:
        w = np.asarray(axis, dtype=np.float64)
        if w.shape != (3,) or not np.all(np.isfinite(w)) or abs(float(w @ w) - 1.0) > 1e-6:
            raise ValueError(f"a 3-D twist needs a unit axis, got {list(axis)!r}")
        return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    raise ValueError(f"a twist is defined in 2-D and 3-D, not in {dim}-D")


def plane_normal(zs: Sequence[np.ndarray]) -> np.ndarray:
    """The unit normal of the plane through the target that the 3-D demos lie closest to (their least principal axis
    about the target): the axis that turns the demos within their own plane."""
    _, _, vt = np.linalg.svd(np.concatenate(zs), full_matrices=False)   # about the target (the origin), not the mean
    w = vt[-1]
    return w / np.linalg.norm(w) * (1.0 if w[np.argmax(np.abs(w))] > 0 else -1.0)   # a sign fixed by the data


class Twist:
    """Φ and its Jacobian for one rate ``c`` (|c| ≤ :data:`MAX_TWIST_RATE`) in ``dim`` dimensions (about the unit
    ``axis`` in 3-D); batched (N, d) arrays, and one point in plain floats (the serving path)."""

    def __init__(self, c: float, dim: int, axis: Sequence[float] = ()):
        if not (math.isfinite(c) and abs(c) <= MAX_TWIST_RATE):
            raise ValueError(f"twist rate must be a number within ±{MAX_TWIST_RATE}, got {c}")
        self.c, self.K = float(c), generator(dim, axis)
        self.axis = tuple(float(x) for x in axis) if dim == 3 else ()
        self.K2 = self.K @ self.K
        if dim == 2:                         # K p of one point in plain floats: a quarter turn, or ω × p
            self._times_K = lambda p: [-p[1], p[0]]
        else:
            w0, w1, w2 = self.axis
            self._times_K = lambda p: [w1 * p[2] - w2 * p[1], w2 * p[0] - w0 * p[2], w0 * p[1] - w1 * p[0]]

    def _rotations(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Q(c r) for each point (N, d, d), r (N,), u (N, d)."""
        r = np.sqrt((z * z).sum(1))
        a = self.c * r
        Q = (np.eye(len(self.K))[None] + np.sin(a)[:, None, None] * self.K[None]
             + (1.0 - np.cos(a))[:, None, None] * self.K2[None])
        u = z / np.where(r > 0, r, 1.0)[:, None]
        return Q, r, u

    def forward(self, z: np.ndarray) -> np.ndarray:
        """Φ(z)."""
        Q, _, _ = self._rotations(z)
        return np.einsum("nij,nj->ni", Q, z)

    def pull_velocity(self, z: np.ndarray, v_twisted: np.ndarray) -> np.ndarray:
        """J⁻¹ v′ at z: a velocity of the twisted coordinates as one of z's."""
        Q, _, u = self._rotations(z)
        w = np.einsum("nji,nj->ni", Q, v_twisted)             # Qᵀ v′
        return w - self.c * (z @ self.K.T) * (u * w).sum(1)[:, None]

    def pull_gradient(self, z: np.ndarray, g_twisted: np.ndarray) -> np.ndarray:
        """Jᵀ g′ at z: the gradient in z of a function given by its gradient g′ in the twisted coordinates."""
        Q, _, u = self._rotations(z)
        w = np.einsum("nji,nj->ni", Q, g_twisted)
        return w + self.c * u * ((z @ self.K.T) * w).sum(1)[:, None]

    def point(self, z: Sequence[float]) -> tuple[list[float], tuple]:
        """Φ(z) of one point in plain floats (the serving path: numpy's per-call cost on a 3-vector is more than the
        arithmetic), and what :meth:`pull_velocity_point` needs of z. Q z = z + sin α K z + (1 − cos α) K K z."""
        x = [float(a) for a in z]
        r = math.sqrt(sum(a * a for a in x))
        s, m = math.sin(self.c * r), 1.0 - math.cos(self.c * r)
        k = self._times_K
        kz = k(x)
        return [a + s * b + m * e for a, b, e in zip(x, kz, k(kz))], (x, r, s, m, kz)

    def pull_velocity_point(self, at: tuple, v: Sequence[float]) -> tuple[float, ...]:
        """J⁻¹ v′ of one point (``at`` from :meth:`point`): Qᵀ v′ = v′ − sin α K v′ + (1 − cos α) K K v′, then the
        shear."""
        x, r, s, m, kz = at
        k = self._times_K
        kv = k(v)
        w = [a - s * b + m * e for a, b, e in zip(v, kv, k(kv))]
        if r == 0.0:
            return tuple(w)
        shear = self.c * sum(a * b for a, b in zip(x, w)) / r
        return tuple(a - shear * b for a, b in zip(w, kz))


def ray_revisits(zs: Sequence[np.ndarray]) -> float:
    """How far out a demo comes back to a ray of the target: the largest r_later / r_earlier over pairs of samples of
    one demo within 2° of each other in direction (ignoring the innermost 5 % of its radii). 1 for a demo that crosses
    every ray once, inwards; a star-shaped V can follow nothing above 1 without bending the motion."""
    worst = 1.0
    for z in zs:
        r = np.sqrt((z * z).sum(1))
        keep = r > 0.05 * r.max()
        z, r = z[keep], r[keep]
        if len(r) < 2:
            continue
        idx = np.unique(np.linspace(0, len(r) - 1, min(len(r), _RAY_POINTS)).round().astype(int))
        u, rr = z[idx] / r[idx, None], r[idx]
        same = np.triu(u @ u.T > _SAME_RAY, 1)               # i earlier than j, nearly the same direction
        if same.any():
            worst = max(worst, float((rr[None, :] / rr[:, None])[same].max()))
    return worst


def candidate_twists(zs: Sequence[np.ndarray]) -> list[Twist]:
    """The twists worth a fit for these (normalised) demos: none when they cross the target's rays inwards (up to
    :data:`REVISIT_RATIO`) or are not 2-D or 3-D; else the least twist that makes them do so: the smallest rate of
    :data:`TWIST_RATES` (the better sign) under which they revisit rays by at most that ratio, or, if none does, the
    rate under which they revisit rays least. The least: a twist also shears the demos (by up to c r), which the
    field's units then have to follow (measured on LASA: bench/results/experiments.md, "A twist")."""
    dim = zs[0].shape[1]
    if dim not in (2, 3) or ray_revisits(zs) <= REVISIT_RATIO:
        return []
    axis = tuple(plane_normal(zs)) if dim == 3 else ()
    scored = []
    for rate in TWIST_RATES:
        for c in (-rate, rate):
            t = Twist(c, dim, axis)
            scored.append((ray_revisits([t.forward(z) for z in zs]), t))
        if min(scored[-2:], key=lambda s: s[0])[0] <= REVISIT_RATIO:
            return [min(scored[-2:], key=lambda s: s[0])[1]]
    return [min(scored, key=lambda s: s[0])[1]]


__all__ = ["MAX_TWIST_RATE", "REVISIT_RATIO", "TWIST_RATES", "Twist", "candidate_twists", "generator", "plane_normal",
           "ray_revisits"]
