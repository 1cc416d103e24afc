"""Numerical verification of a learned motion's stability (``learn check MODEL``).

The models are stable by construction; this is the independent check a user runs before putting a
model on a robot. All tests run on the numpy field in normalised coordinates (z = (x − target)/scale),
where the stability conditions are scale-free, over a box 10× the data's extent about its centre.

Point-to-point: on ≥ 10⁵ uniform samples plus 2000 samples close to the target (|z| from 1e-6 to 1e-2):
V > 0, V̇ = ∇V·ż < 0 and ∇V·z > 0 (no spurious critical point of V; a field written in twisted coordinates
z′ = Φ(z), ``learn.twist``, is asked ∇V′·z′ > 0 instead, its ``radial_cosine``); ż(target) = 0; speed finite
and at most ``SPEED_LIMIT``× the fastest demonstrated speed; every start of the lasa-v1 grid ends within
1 mm of the target after ``CHECK_HORIZON`` (20) mean demo durations, integrated with lasa-v1's step.

Periodic: V̇ ≤ 0 on the samples; ∇g ≠ 0 on them (no equilibrium but the centre) and, when g is
warped, det ∂Φ/∂y > 0 (Φ a diffeomorphism: the guarantee of ``learn.periodic``); no equilibrium on
the learned cycle (minimum speed along it at least 5% of its mean speed); 100 random starts reach
the cycle (1% of its size) within 10 periods. The largest speed in the box is reported for both
kinds; it is judged (``SPEED_LIMIT``) only for point-to-point models, whose speed is bounded by
construction — a periodic model's pull towards the cycle is bounded too, but serving clamps anyway.

``fast=True`` is what a policy runs before it swaps a model in: a **sound subset** of the full
check, so that a model the full check passes (at its default 100 000 samples, or any number from
10 000 up) is never refused by it. Every test it makes, the full check makes too, the same way: its
box samples are the first 10 000 of the full check's stream (its near-target samples are the same
2000), its grid starts are every third of the full 10-per-axis grid (4 per axis, corners included),
integrated with the same step and horizon, and its 20 random cycle starts are the first 20 of the
full check's 100. It stops at the first batch of 2000 samples
that fails a row, and skips the rollouts once refused: a bad model is refused in milliseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from learn.fitting import learned_cycle, one_mm
from learn.metrics import box_convergence, cycle_reach, cycle_size, grid_starts
from learn.motion import LearnedMotion
from learn.rollout import task_velocity

SPEED_LIMIT = 50.0          # max speed in the box, relative to the fastest demonstrated speed
CYCLE_MIN_SPEED = 0.05      # min speed on the cycle, relative to its mean speed
CHECK_HORIZON = 20.0        # grid starts integrated for this many mean demo durations (lasa-v1 uses 5:
                            # the check asks whether every start gets there, the benchmark how soon)


NEAR_TARGET = 2000          # samples close to the target (point-to-point), both forms
GRID = 10                   # grid starts per axis (point-to-point), the full form
MAX_STEPS = 1000            # RK4 steps per 5 demo durations of the grid rollout, both forms: lasa-v1's
                            # step (at 500, RK4's step of 10 LASA demo steps left one JShape_2 start
                            # oscillating 7 mm from the target; it converges at this step and finer)


@dataclass(frozen=True)
class CheckSize:
    samples: int            # uniform samples over the 10x box (cap)
    grid_stride: int        # every grid_stride-th start of the GRID-per-axis grid along each axis
    cycle_starts: int       # random starts that must reach the cycle (periodic)


FULL = CheckSize(samples=100_000, grid_stride=1, cycle_starts=100)
FAST = CheckSize(samples=10_000, grid_stride=3, cycle_starts=20)


@dataclass
class CheckRow:
    name: str
    value: str
    limit: str
    ok: bool


@dataclass
class CheckReport:
    kind: str
    samples: int
    rows: list[CheckRow] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.rows)

    def add(self, name: str, value: str, limit: str, ok: bool) -> None:
        self.rows.append(CheckRow(name, value, limit, bool(ok)))

    def table(self) -> str:
        w = max(len(r.name) for r in self.rows)
        wv = max(len(r.value) for r in self.rows)
        lines = [f"{r.name:<{w}}  {r.value:>{wv}}  {r.limit:<18}  {'ok' if r.ok else 'FAIL'}" for r in self.rows]
        verdict = "PASS" if self.ok else "FAIL"
        return "\n".join(lines + [f"{verdict}: {self.kind} model, {self.samples} samples over a box 10x the data extent"])


def _data_box(motion: LearnedMotion) -> tuple[np.ndarray, np.ndarray]:
    """The data's bounding box in task coordinates (from the metadata; else the unit ball's box)."""
    data = motion.metadata.get("data") or {}
    k = motion.field.dim
    if "bbox_lo" in data and "bbox_hi" in data:
        lo, hi = np.asarray(data["bbox_lo"], float), np.asarray(data["bbox_hi"], float)
        if lo.shape == (k,) and hi.shape == (k,):
            return lo, hi
    return motion.target_task - motion.scale, motion.target_task + motion.scale


def _samples(motion: LearnedMotion, n: int, seed: int) -> np.ndarray:
    """Uniform samples (normalised) over the data box scaled 10× about its centre; a stream of its
    own (seeded), so that the first n of a longer draw are the same n points."""
    lo, hi = _data_box(motion)
    lo, hi = (lo - motion.target_task) / motion.scale, (hi - motion.target_task) / motion.scale
    mid, half = 0.5 * (lo + hi), 0.5 * np.maximum(hi - lo, 1e-3)
    return mid + 10.0 * half * (2.0 * np.random.default_rng(seed).random((n, len(lo))) - 1.0)


def _near_target(k: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 1])
    u = rng.normal(size=(n, k))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * 10.0 ** rng.uniform(-6, -2, size=(n, 1))


def _chunks(z: np.ndarray, size: int = 5000):        # small batches: a bounded memory peak
    for i in range(0, len(z), size):
        yield z[i:i + size]


def check(motion: LearnedMotion, samples: int = FULL.samples, seed: int = 0, fast: bool = False) -> CheckReport:
    """Verify the stability conditions of ``motion`` numerically (see the module doc)."""
    size = FAST if fast else FULL
    samples = min(samples, size.samples) if fast else samples
    field_ = motion.field
    k = field_.dim
    z = _samples(motion, samples, seed)
    if motion.kind == "discrete":
        z = np.vstack([z, _near_target(k, NEAR_TARGET, seed)])
    z = z[np.linalg.norm(z, axis=1) > 1e-9]          # the target itself is not a test point
    report = CheckReport(kind=motion.kind, samples=len(z))
    vdot_bad = radial_bad = v_bad = grad_bad = det_bad = 0
    worst_vdot, worst_radial, max_speed, finite = -math.inf, math.inf, 0.0, True
    demo_speed = float((motion.metadata.get("data") or {}).get("speed_max") or 0.0)
    speed_bound = SPEED_LIMIT * demo_speed if motion.kind == "discrete" and demo_speed > 0 else math.inf
    twisted = getattr(field_, "twist", None) is not None
    n = 0
    with np.errstate(all="ignore"):
        for zc in _chunks(z, 2000 if fast else 5000):
            n += len(zc)
            v = field_.velocity(zc)
            g = field_.lyapunov_grad(zc)
            V = field_.lyapunov(zc)
            finite &= bool(np.isfinite(v).all() and np.isfinite(g).all() and np.isfinite(V).all())
            speed = np.linalg.norm(v, axis=1)
            gn = np.linalg.norm(g, axis=1)
            vdot_rel = np.einsum("ij,ij->i", g, v) / np.maximum(gn * speed, 1e-300)
            if motion.kind == "discrete":
                vdot_bad += int(np.sum(~(np.einsum("ij,ij->i", g, v) < 0)))
                if twisted:
                    radial = field_.radial_cosine(zc)
                else:
                    radial = np.einsum("ij,ij->i", g, zc) / np.maximum(gn * np.linalg.norm(zc, axis=1), 1e-300)
                radial_bad += int(np.sum(~(radial > 0)))
                worst_radial = min(worst_radial, float(np.nanmin(radial)))
                v_bad += int(np.sum(~(V > 0)))
            else:
                # V̇ ≤ 0 up to round-off (V̇ = 0 on the cycle itself)
                vdot_bad += int(np.sum(~(vdot_rel <= 1e-9)))
                grad_g = getattr(field_, "g_grad", None)
                if grad_g is not None:          # ∇g ≠ 0 away from the centre: no other equilibrium
                    off = np.linalg.norm(zc[:, :2] - field_.centre, axis=1) > 1e-6
                    grad_bad += int(np.sum(~(np.linalg.norm(grad_g(zc[off]), axis=1) > 0)))
                det = getattr(field_, "warp_jacobian_det", None)
                if det is not None:
                    det_bad += int(np.sum(~(det(zc) > 0)))
            worst_vdot = max(worst_vdot, float(np.nanmax(vdot_rel)))
            max_speed = max(max_speed, float(np.nanmax(speed)) * motion.scale)
            if fast and (not finite or vdot_bad or radial_bad or v_bad or grad_bad or det_bad
                         or max_speed > speed_bound):
                break                  # refused already: the other samples would only cost time
    report.samples = n
    units = motion.metadata.get("units") or "units"
    if motion.kind == "discrete":
        report.add("V > 0", f"{n - v_bad}/{n}", "all samples", v_bad == 0)
        report.add("dV/dt < 0", f"{n - vdot_bad}/{n}", "all samples", vdot_bad == 0 and finite)
        report.add("  worst cos(gradV, xdot)", f"{worst_vdot:.3g}", "< 0", worst_vdot < 0)
        x = "x' (twisted)" if twisted else "x"
        report.add(f"gradV . {x} > 0", f"{n - radial_bad}/{n}", "all samples", radial_bad == 0 and finite)
        report.add(f"  worst cos(gradV, {x})", f"{worst_radial:.3g}", "> 0", worst_radial > 0)
        v0 = float(np.linalg.norm(field_.velocity(np.zeros((1, k))))) * motion.scale
        report.add("|xdot(target)|", f"{v0:.2e} {units}/s", "<= 1e-9 x scale", v0 <= 1e-9 * motion.scale)
    else:
        report.add("dV/dt <= 0", f"{n - vdot_bad}/{n}", "all samples", vdot_bad == 0 and finite)
        if getattr(field_, "g_grad", None) is not None:
            report.add("grad g != 0 off the centre", f"{n - grad_bad}/{n}", "all samples", grad_bad == 0 and finite)
        if getattr(field_, "warp_jacobian_det", None) is not None:
            report.add("det dPhi/dy > 0", f"{n - det_bad}/{n}", "all samples", det_bad == 0 and finite)
    if motion.kind == "periodic":
        # the normal pull grows with the distance from the cycle (f4 ∝ (g − δ)∇g); far from the data
        # the speed is large by design and the serving side clamps it: reported, not judged
        report.add("max speed (info)", f"{max_speed:.3g} {units}/s", "finite", finite and math.isfinite(max_speed))
    elif demo_speed > 0:
        report.add("max speed", f"{max_speed:.3g} {units}/s", f"<= {SPEED_LIMIT:g} x {demo_speed:.3g}",
                   finite and max_speed <= SPEED_LIMIT * demo_speed)
    else:
        report.add("max speed", f"{max_speed:.3g} {units}/s", "finite", finite and math.isfinite(max_speed))
    if fast and not report.ok:
        return report                  # refused already: the rollouts would only cost time
    if motion.kind == "discrete":
        _grid_row(motion, report, size)
    else:
        _cycle_rows(motion, report, size)
    return report


def check_starts(lo: np.ndarray, hi: np.ndarray, size: CheckSize) -> np.ndarray:
    """The grid starts of the convergence row: the lasa-v1 grid of ``GRID`` per axis over the data box,
    or — ``grid_stride`` > 1 — the sub-grid of every ``grid_stride``-th start along each axis (the last
    one always kept, so the corners are in), i.e. the same points as in the full grid."""
    starts = grid_starts(lo, hi, n=GRID)
    if size.grid_stride == 1:
        return starts
    k = len(lo)
    keep = np.unique(np.r_[np.arange(0, GRID, size.grid_stride), GRID - 1])
    if k > 3:                              # seeded uniform starts (grid_starts for d > 3): the first ones
        return starts[: len(keep) ** 3]
    idx = np.stack(np.meshgrid(*([keep] * k), indexing="ij"), -1).reshape(-1, k)
    return starts[np.ravel_multi_index(idx.T, (GRID,) * k)]


def _grid_row(motion: LearnedMotion, report: CheckReport, size: CheckSize) -> None:
    data = motion.metadata.get("data") or {}
    lo, hi = _data_box(motion)
    duration = float(data.get("duration_mean") or 5.0)
    dt = float(data.get("dt_mean") or duration / 1000)
    tol = one_mm(motion.metadata.get("units"), motion.scale)
    conv = box_convergence(task_velocity(motion), lo, hi, duration, dt, motion.target_task, tol=tol,
                           horizon_factor=CHECK_HORIZON, max_steps=MAX_STEPS,
                           starts=check_starts(lo, hi, size))   # 4000 RK4 steps at most
    report.add("grid convergence", f"{100 * conv.fraction:.1f}% of {conv.starts}",
               f"100% within {tol:g} {motion.metadata.get('units') or ''}".rstrip(), conv.fraction == 1.0)


def _cycle_rows(motion: LearnedMotion, report: CheckReport, size: CheckSize) -> None:
    cycle, period = learned_cycle(motion)
    f = task_velocity(motion)
    speed = np.linalg.norm(f(cycle), axis=1)
    rel = float(speed.min() / max(speed.mean(), 1e-300))
    report.add("min speed on cycle", f"{100 * rel:.1f}% of mean", f">= {100 * CYCLE_MIN_SPEED:g}%",
               bool(np.isfinite(speed).all()) and rel >= CYCLE_MIN_SPEED)
    ok_period = math.isfinite(period) and period > 0
    report.add("period", f"{period:.3g} s", "finite, > 0", ok_period)
    if not ok_period:
        return
    reached, _ = cycle_reach(f, cycle, cycle, period, n_starts=size.cycle_starts)
    report.add("random starts reach cycle", f"{int(reached.sum())}/{len(reached)}",
               f"all, within 1% of {cycle_size(cycle):.3g}", bool(reached.all()))


__all__ = ["check", "check_starts", "CheckReport", "CheckRow", "CheckSize", "FULL", "FAST", "SPEED_LIMIT"]
