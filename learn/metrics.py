"""Accuracy and stability metrics: protocol ``lasa-v1`` (DESIGN §3) and the periodic protocol.

Everything is in the demos' own units (LASA: mm, mm/s; recordings: the task frame's units).

Protocol ``lasa-v1``, per demonstration (positions x_k at times t_k, k = 0..T-1):

* **Reproduction** x̂: RK4 from x_0 with the demo's own steps t_{k+1} - t_k, T samples.
* **SEA** (swept error area) = Σ_k area of the quadrilateral (x_k, x_{k+1}, x̂_{k+1}, x̂_k) by the
  shoelace formula. *Self-crossing quads*: when the demo segment x_k→x_{k+1} crosses the
  reproduction segment x̂_k→x̂_{k+1} (or the two "rungs" x_{k+1}→x̂_{k+1} and x̂_k→x_k cross), the
  shoelace formula would subtract one lobe of the bow-tie from the other. We split the quad at the
  crossing point P into its two triangles and add their absolute areas, i.e. the area actually
  swept. For d > 2 the quad is split along the diagonal x_k–x̂_{k+1} and the two triangle areas are
  added (exact for planar convex quads).
* **Vrmse** = sqrt(mean_k ‖v_k − f(x_k)‖²), ``v = np.gradient(x, t, axis=0)``, on the demo states.
* **DTWD** = DTW(x, x̂) / T: dynamic time warping with Euclidean point cost (steps (1,0), (0,1),
  (1,1), both ends matched), divided by the demo's *length*, defined as its number of samples T —
  so DTWD is a mean matched distance in position units (mm for LASA).
* **Final error** = ‖x̂_{T-1} − x_{T-1}‖, the reproduction's last point against the demo's.
* Means over demos, then (in the benchmark) over shapes.
* **Grid convergence**: a 10×10 grid of starts (10 per axis for d ≤ 3, else 1000 seeded uniform
  samples) over the demos' bounding box enlarged by 20% (each side moved out by 10% of the box's
  width along that axis), integrated with RK4 for 5× the mean demo duration with the mean demo
  time step, coarsened to at most 1000 steps; the fraction whose end lies within 1 mm (``tol``) of the target
  (a start that comes within tol/100 is not integrated further: see ``_end_points``).
* ``scale`` (``--scale 100``) multiplies positions by that factor before SEA and Vrmse — the
  convention under which the paper's table appears to be computed (SEA × scale², Vrmse × scale).

Periodic protocol, against a demonstrated cycle C (a reference curve, or the demo samples after
their transient) and the learned cycle L (the model's closed orbit):

* cycle *size* = the larger side of C's bounding box (as ``learn.cycles.cycle_size``);
* **cycle distance** mean = ½(mean_{p∈L} d(p, C) + mean_{q∈C} d(q, L)); max = Hausdorff distance;
  both absolute and as % of size. Curves are resampled densely (spacing ≤ size/4000) so nearest
  point distances are within 0.03% of size of the true point-to-curve distances;
* **period error** = |T_learned − T_demo| (and as % of T_demo);
* **reach**: 100 seeded uniform starts over C's bounding box doubled in width about its centre,
  RK4 with steps T_learned/200 for 10 learned periods; a start "reaches" when it first comes
  within 1% of size of L; we report the fraction and the median / max time taken.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np
from learn.rollout import reproduce_all, rk4, rk4_final

VelocityFn = Callable[[np.ndarray], np.ndarray]
PROTOCOL = "lasa-v1"


# ---------------------------------------------------------------- SEA
def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _tri_area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Absolute triangle areas, any dimension (Gram determinant)."""
    u, v = b - a, c - a
    uu, vv, uv = (u * u).sum(-1), (v * v).sum(-1), (u * v).sum(-1)
    return 0.5 * np.sqrt(np.maximum(uu * vv - uv * uv, 0.0))


def _crossing(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where segments p0→p1 and q0→q1 cross strictly inside both: (mask, crossing point)."""
    r, w = p1 - p0, q1 - q0
    den = _cross(r, w)
    ok = np.abs(den) > 1e-300
    safe = np.where(ok, den, 1.0)
    s = _cross(q0 - p0, w) / safe
    u = _cross(q0 - p0, r) / safe
    mask = ok & (s > 0) & (s < 1) & (u > 0) & (u < 1)
    return mask, p0 + s[:, None] * r


def quad_areas(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Areas of the quads (a, b, c, d), each (n, dim); bow-ties split at the crossing (see top)."""
    a, b, c, d = (np.asarray(v, dtype=np.float64) for v in (a, b, c, d))
    if a.shape[-1] != 2:
        return _tri_area(a, b, c) + _tri_area(a, c, d)
    area = 0.5 * np.abs(_cross(a, b) + _cross(b, c) + _cross(c, d) + _cross(d, a))
    m1, p = _crossing(a, b, d, c)          # demo segment vs reproduction segment
    area = np.where(m1, _tri_area(a, p, d) + _tri_area(p, b, c), area)
    m2, q = _crossing(b, c, a, d)          # rung k+1 vs rung k
    area = np.where(m2 & ~m1, _tri_area(a, b, q) + _tri_area(q, c, d), area)
    return area


def swept_error_area(x: np.ndarray, xh: np.ndarray) -> float:
    """SEA between a demo x (T, d) and its reproduction xh (T, d)."""
    x, xh = np.asarray(x, dtype=np.float64), np.asarray(xh, dtype=np.float64)
    if x.shape != xh.shape:
        raise ValueError(f"demo {x.shape} and reproduction {xh.shape} differ in shape")
    return float(quad_areas(x[:-1], x[1:], xh[1:], xh[:-1]).sum())


# ---------------------------------------------------------------- Vrmse, DTW, final error
def vrmse(velocity: VelocityFn, x: np.ndarray, t: np.ndarray) -> float:
    """sqrt(mean ‖v_k − f(x_k)‖²) with v = np.gradient(x, t)."""
    v = np.gradient(np.asarray(x, dtype=np.float64), np.asarray(t, dtype=np.float64), axis=0)
    err = v - velocity(np.asarray(x, dtype=np.float64))
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Classic DTW with Euclidean cost between the curves ``a`` (n, d) and ``b`` (m, d) (or (n,), (m,))."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim == 1:
        a, b = a[:, None], b[:, None]
    return float(dtw_distances(a[None], b[None])[0])


def dtw_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`dtw_distance` of each pair of a batch: ``a`` (B, n, d), ``b`` (B, m, d) -> (B,).

    One anti-diagonal ``i + j = s`` of the table ``D[i, j] = c(i, j) + min(D[i−1, j], D[i−1, j−1], D[i, j−1])`` at a
    time, for the whole batch at once (the steps, not the arithmetic, are the cost): the cells of a diagonal
    depend only on the two before it, and their costs are one slice of ``a`` against one slice of ``b``
    reversed, so memory is O(n B)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    B, n, m = a.shape[0], a.shape[1], b.shape[1]
    A = np.ascontiguousarray(a.transpose(2, 1, 0))               # (d, n, B)
    R = np.ascontiguousarray(b[:, ::-1].transpose(2, 1, 0))      # (d, m, B): R[:, m − j] = b[:, j − 1]
    # three diagonals by i, reused in turn: a cell a diagonal does not write is inf or never read by the next two
    diag = [np.full((n + 1, B), np.inf) for _ in range(3)]
    diag[0][0] = 0.0                                            # D[0, 0] = 0, diagonal 0
    cost, tmp = np.empty((n, B)), np.empty((n, B))
    for s in range(2, n + m + 1):
        prev2, prev, cur = diag[(s - 2) % 3], diag[(s - 1) % 3], diag[s % 3]     # diagonals s − 2, s − 1, s
        cur[0] = np.inf                         # D[0, s] (diagonal 0's buffer held D[0, 0] = 0)
        lo, hi = max(1, s - m), min(n, s - 1)   # rows i on this diagonal (j = s − i in 1..m)
        k = hi - lo + 1
        c, t = cost[:k], tmp[:k]
        np.subtract(A[0, lo - 1:hi], R[0, m - s + lo:m - s + hi + 1], out=c)
        c *= c
        for q in range(1, A.shape[0]):
            np.subtract(A[q, lo - 1:hi], R[q, m - s + lo:m - s + hi + 1], out=t)
            t *= t
            c += t
        np.sqrt(c, out=c)
        np.minimum(prev[lo - 1:hi], prev2[lo - 1:hi], out=t)
        np.minimum(t, prev[lo:hi + 1], out=t)
        np.add(c, t, out=cur[lo:hi + 1])
    return diag[(n + m) % 3][n].copy()


def dtwd(x: np.ndarray, xh: np.ndarray) -> float:
    """DTW distance divided by the demo's length (its number of samples)."""
    return dtw_distance(x, xh) / len(x)


def dtwds(xs: Sequence[np.ndarray], xhs: Sequence[np.ndarray]) -> list[float]:
    """:func:`dtwd` of each pair, pairs of equal shapes computed as one batch."""
    out = [math.nan] * len(xs)
    groups: dict[tuple, list[int]] = {}
    for i, (x, xh) in enumerate(zip(xs, xhs)):
        groups.setdefault((np.shape(x), np.shape(xh)), []).append(i)
    for (shape, _), idx in groups.items():
        a = np.stack([np.asarray(xs[i], dtype=np.float64).reshape(shape[0], -1) for i in idx])
        b = np.stack([np.asarray(xhs[i], dtype=np.float64).reshape(len(xhs[i]), -1) for i in idx])
        for i, v in zip(idx, dtw_distances(a, b)):
            out[i] = float(v) / shape[0]
    return out


def final_error(x: np.ndarray, xh: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(xh)[-1] - np.asarray(x)[-1]))


# ---------------------------------------------------------------- grid convergence
def bbox(xs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    allx = np.concatenate([np.asarray(x, dtype=np.float64) for x in xs])
    return allx.min(axis=0), allx.max(axis=0)


def grid_starts(lo: np.ndarray, hi: np.ndarray, n: int = 10, enlarge: float = 0.2,
                seed: int = 0) -> np.ndarray:
    """Starts over the box [lo, hi] enlarged by ``enlarge`` of its width (half on each side)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    pad = 0.5 * enlarge * (hi - lo)
    lo, hi = lo - pad, hi + pad
    d = lo.shape[0]
    if d <= 3:
        axes = [np.linspace(lo[i], hi[i], n) for i in range(d)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    rng = np.random.default_rng(seed)
    return lo + rng.random((n ** 3, d)) * (hi - lo)


@dataclass
class Convergence:
    fraction: float
    starts: int
    horizon_s: float
    dt_s: float
    max_final_distance: float


def grid_convergence(velocity: VelocityFn, xs: Sequence[np.ndarray], ts: Sequence[np.ndarray],
                     target: np.ndarray, tol: float = 1.0, n: int = 10, workers: int = 1) -> Convergence:
    """Fraction of grid starts ending within ``tol`` of ``target`` (protocol lasa-v1)."""
    lo, hi = bbox(xs)
    duration = float(np.mean([t[-1] - t[0] for t in ts]))
    dt = float(np.mean([np.mean(np.diff(t)) for t in ts]))
    return box_convergence(velocity, lo, hi, duration, dt, target, tol=tol, n=n, workers=workers)


def box_convergence(velocity: VelocityFn, lo: np.ndarray, hi: np.ndarray, duration: float, dt: float,
                    target: np.ndarray, tol: float = 1.0, n: int = 10, max_steps: int = 1000,
                    horizon_factor: float = 5.0, starts: np.ndarray | None = None, workers: int = 1) -> Convergence:
    """Grid starts over [lo, hi] enlarged 20% (or the given ``starts``), RK4 for ``horizon_factor``
    (lasa-v1: 5) × ``duration``; fraction within ``tol``.

    The step is the mean demo step ``dt``, coarsened if needed to at most ``max_steps`` steps per
    5 durations (a 5x-duration horizon is then integrated in 1000 steps — ~5 demo steps each on LASA).
    Each start is integrated on its own (the batch only shares the arithmetic), so a start's verdict
    does not depend on which other starts are integrated with it. That also makes ``workers`` > 1
    safe: the starts are split between that many threads (worth it where ``velocity`` releases the
    GIL, as the compiled discrete field does), with the same verdicts.
    """
    starts = grid_starts(lo, hi, n=n) if starts is None else np.asarray(starts, dtype=np.float64)
    horizon = horizon_factor * float(duration)
    steps = min(int(math.ceil(horizon / dt)), int(max_steps * horizon_factor / 5.0))
    target = np.asarray(target, dtype=np.float64)
    with np.errstate(all="ignore"):
        if workers > 1 and len(starts) >= 2 * workers:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(workers, thread_name_prefix="lfd-convergence") as pool:
                parts = np.array_split(starts, workers)
                end = np.concatenate(list(pool.map(
                    lambda part: _end_points(velocity, part, target, tol, horizon / steps, steps), parts)))
        else:
            end = _end_points(velocity, starts, target, tol, horizon / steps, steps)
        dist = np.linalg.norm(end - target, axis=1)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    return Convergence(fraction=float(np.mean(dist <= tol)), starts=len(starts), horizon_s=horizon,
                       dt_s=horizon / steps, max_final_distance=float(dist.max()))


def _end_points(velocity: VelocityFn, starts: np.ndarray, target: np.ndarray, tol: float, dt: float,
                steps: int) -> np.ndarray:
    """Where each start is after ``steps`` RK4 steps of ``dt``, in chunks of 50 steps. A start already within
    tol/100 of the target stops being integrated: V decreasing, it stays in a sublevel set that lies within
    tol unless V's level sets are elongated more than 100:1 (the models here are far from that); it saves
    most of the work."""
    end, live, done = starts.copy(), np.arange(len(starts)), 0
    while done < steps and len(live):
        k = min(50, steps - done)
        end[live] = rk4_final(velocity, end[live], dt, k)
        done += k
        live = live[~(np.linalg.norm(end[live] - target, axis=1) <= 1e-2 * tol)]
    return end


# ---------------------------------------------------------------- lasa-v1 on a set of demos
@dataclass
class DiscreteMetrics:
    protocol: str
    scale: float
    sea: float                 # mean over demos (units² × scale²)
    vrmse: float               # mean over demos (units/s × scale)
    dtwd: float                # mean over demos (units)
    final_error: float         # mean over demos (units)
    convergence: float         # fraction of grid starts within tol of the target
    per_demo: dict[str, list[float]] = field(default_factory=dict)
    convergence_detail: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def reproductions(velocity: VelocityFn, xs: Sequence[np.ndarray], ts: Sequence[np.ndarray]) -> list[np.ndarray]:
    with np.errstate(all="ignore"):
        return reproduce_all(velocity, list(ts), [x[0] for x in xs])


def discrete_metrics(velocity: VelocityFn, xs: Sequence[np.ndarray], ts: Sequence[np.ndarray],
                     target: np.ndarray, scale: float = 1.0, tol: float = 1.0,
                     repro: Sequence[np.ndarray] | None = None, convergence: bool = True,
                     workers: int = 1) -> DiscreteMetrics:
    """Protocol lasa-v1 for one motion: reproductions, SEA, Vrmse, DTWD, final error, convergence.

    ``tol`` is 1 mm in the demos' units (1.0 for LASA mm, 0.001 for metres).
    """
    repro = list(repro) if repro is not None else reproductions(velocity, xs, ts)
    per: dict[str, list[float]] = {"sea": [], "vrmse": [], "dtwd": [], "final_error": []}
    finite = [i for i, xh in enumerate(repro) if np.isfinite(xh).all()]
    dtw = dict(zip(finite, dtwds([xs[i] for i in finite], [repro[i] for i in finite])))
    for i, (x, t, xh) in enumerate(zip(xs, ts, repro)):
        x = np.asarray(x, dtype=np.float64)
        if i not in dtw:
            for k in per:
                per[k].append(math.inf)
            continue
        per["sea"].append(swept_error_area(scale * x, scale * xh))
        per["vrmse"].append(vrmse(lambda p: scale * velocity(p / scale), scale * x, t))
        per["dtwd"].append(dtw[i])
        per["final_error"].append(final_error(x, xh))
    conv = grid_convergence(velocity, xs, ts, target, tol=tol, workers=workers) if convergence else None
    return DiscreteMetrics(protocol=PROTOCOL, scale=float(scale),
                           sea=float(np.mean(per["sea"])), vrmse=float(np.mean(per["vrmse"])),
                           dtwd=float(np.mean(per["dtwd"])), final_error=float(np.mean(per["final_error"])),
                           convergence=conv.fraction if conv else math.nan, per_demo=per,
                           convergence_detail=asdict(conv) if conv else {})


# ---------------------------------------------------------------- periodic
def cycle_size(cycle: np.ndarray) -> float:
    """Size of a cycle: the larger side of its bounding box."""
    c = np.asarray(cycle, dtype=np.float64)
    return float((c.max(axis=0) - c.min(axis=0)).max())


def resample_closed(curve: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the closed polyline ``curve`` no further than ``spacing`` apart."""
    c = np.asarray(curve, dtype=np.float64)
    closed = np.vstack([c, c[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return c[:1].copy()
    n = max(int(math.ceil(s[-1] / spacing)), len(c))
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(q, s, closed[:, i]) for i in range(c.shape[1])], axis=1)


def curve_distances(points: np.ndarray, curve_dense: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest sample of a densely sampled curve."""
    from scipy.spatial import cKDTree

    return cKDTree(curve_dense).query(np.asarray(points, dtype=np.float64))[0]


def cycle_distance(learned: np.ndarray, reference: np.ndarray, reference_closed: bool = True) -> tuple[float, float]:
    """(mean, max) symmetric distance between two cycles (see the module doc)."""
    size = cycle_size(reference)
    spacing = max(size, 1e-12) / 4000.0
    L = resample_closed(learned, spacing)
    C = resample_closed(reference, spacing) if reference_closed else np.asarray(reference, dtype=np.float64)
    dLC, dCL = curve_distances(L, C), curve_distances(C, L)
    return 0.5 * (float(dLC.mean()) + float(dCL.mean())), float(max(dLC.max(), dCL.max()))


def demo_cycle(xs: Sequence[np.ndarray], skip: float = 0.4) -> np.ndarray:
    """The demonstrated cycle as a point cloud: each demo with its first ``skip`` (transient) dropped."""
    return np.concatenate([np.asarray(x)[int(skip * len(x)):] for x in xs])


def winding_numbers(points: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """How many times the closed polyline ``loop`` (n, 2) winds round each of ``points`` (m, 2)."""
    a = loop[None, :, :2] - np.asarray(points)[:, None, :2]
    b = np.roll(a, -1, axis=1)
    ang = np.arctan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], (a * b).sum(-1))
    return ang.sum(1) / (2 * math.pi)


def interior_point(loop: np.ndarray, n: int = 48) -> np.ndarray:
    """The point inside the closed polyline ``loop`` (first two axes) farthest from it: a centre that
    lies inside the cycle whatever its shape (a C-shaped loop's centroid lies outside it)."""
    loop = np.asarray(loop, dtype=np.float64)[:, :2]
    lo, hi = loop.min(0), loop.max(0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    dense = resample_closed(loop, float((hi - lo).max()) / 2000.0)
    inside = np.abs(winding_numbers(grid, loop[:: max(1, len(loop) // 400)])) > 0.5
    if not inside.any():
        return loop.mean(0)
    cand = grid[inside]
    return cand[int(np.argmax(curve_distances(cand, dense)))]


def demo_period(xs: Sequence[np.ndarray], ts: Sequence[np.ndarray], centre: np.ndarray,
                skip: float = 0.4) -> float:
    """Period from the mean angular rate about ``centre`` (first two axes) after the transient."""
    swept, time = 0.0, 0.0
    for x, t in zip(xs, ts):
        k = int(skip * len(x))
        r = np.asarray(x)[k:, :2] - np.asarray(centre)[:2]
        ang = np.unwrap(np.arctan2(r[:, 1], r[:, 0]))
        swept += ang[-1] - ang[0]
        time += t[-1] - t[k]
    return float(2 * math.pi * time / abs(swept)) if swept != 0 else math.nan


@dataclass
class PeriodicMetrics:
    size: float
    cycle_mean: float
    cycle_max: float
    cycle_mean_pct: float
    cycle_max_pct: float
    period_demo: float
    period_learned: float
    period_error: float
    period_error_pct: float
    reach_fraction: float
    reach_time_median: float
    reach_time_max: float
    starts: int

    def to_dict(self) -> dict:
        return asdict(self)


REACH_CHUNK = 50           # RK4 steps between the reach tests of cycle_reach


def cycle_reach(velocity: VelocityFn, learned: np.ndarray, reference: np.ndarray, period: float,
                n_starts: int = 100, tol_frac: float = 0.01, periods: float = 10.0,
                steps_per_period: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random starts → (reached mask, first time within tol_frac·size of the learned cycle)."""
    size = cycle_size(reference)
    lo, hi = np.asarray(reference).min(axis=0), np.asarray(reference).max(axis=0)
    mid, half = 0.5 * (lo + hi), (hi - lo)        # box doubled in width about the centre
    rng = np.random.default_rng(seed)
    starts = mid + (rng.random((n_starts, lo.shape[0])) - 0.5) * 2.0 * half
    from scipy.spatial import cKDTree

    dt = period / steps_per_period
    steps = int(periods * steps_per_period)
    tree = cKDTree(resample_closed(learned, size / 4000.0))
    reached, first = np.zeros(n_starts, dtype=bool), np.full(n_starts, np.inf)

    def test(rows: np.ndarray, row0: int, idx: np.ndarray) -> np.ndarray:
        """Mark the starts ``idx`` whose states ``rows`` (R, L, d) (steps row0 ...) come within the
        tolerance; returns which of them must go on (not reached, still finite)."""
        flat = rows.reshape(-1, rows.shape[-1])
        finite = np.isfinite(flat).all(axis=1)
        dist = np.full(len(flat), np.inf)
        dist[finite] = tree.query(flat[finite])[0]
        within = dist.reshape(rows.shape[:2]) <= tol_frac * size
        hit = within.any(axis=0)
        first[idx[hit]] = (row0 + within[:, hit].argmax(axis=0)) * dt
        reached[idx[hit]] = True
        return ~hit & np.isfinite(rows[-1]).all(axis=1)

    # integrated in chunks, a start dropped once it has reached the cycle (or left the finite
    # numbers): each start's states are the same as in one long integration, so are its verdict and
    # its first time within — it only saves the steps after it got there
    live = np.arange(n_starts)
    with np.errstate(all="ignore"):
        go = test(starts[None], 0, live)
        x, live, done = starts[go], live[go], 0
        while done < steps and len(live):
            k = min(REACH_CHUNK, steps - done)
            traj = rk4(velocity, x, np.full(k, dt))[1:]
            go = test(traj, done + 1, live)
            x, live, done = traj[-1][go], live[go], done + k
    return reached, first


def periodic_metrics(velocity: VelocityFn, learned_cycle: np.ndarray, learned_period: float,
                     reference: np.ndarray, reference_period: float,
                     reference_closed: bool = True, n_starts: int = 100) -> PeriodicMetrics:
    size = cycle_size(reference)
    mean_d, max_d = cycle_distance(learned_cycle, reference, reference_closed)
    reached, first = cycle_reach(velocity, learned_cycle, reference, learned_period, n_starts=n_starts)
    times = first[reached]
    return PeriodicMetrics(
        size=size, cycle_mean=mean_d, cycle_max=max_d,
        cycle_mean_pct=100 * mean_d / size, cycle_max_pct=100 * max_d / size,
        period_demo=float(reference_period), period_learned=float(learned_period),
        period_error=abs(learned_period - reference_period),
        period_error_pct=100 * abs(learned_period - reference_period) / reference_period,
        reach_fraction=float(reached.mean()),
        reach_time_median=float(np.median(times)) if len(times) else math.inf,
        reach_time_max=float(times.max()) if len(times) else math.inf, starts=n_starts)


__all__ = ["PROTOCOL", "quad_areas", "swept_error_area", "vrmse", "dtw_distance", "dtwd", "final_error",
           "bbox", "grid_starts", "grid_convergence", "box_convergence", "Convergence", "DiscreteMetrics", "reproductions",
           "discrete_metrics", "cycle_size", "resample_closed", "cycle_distance", "demo_cycle",
           "demo_period", "winding_numbers", "interior_point", "cycle_reach", "PeriodicMetrics", "periodic_metrics"]
