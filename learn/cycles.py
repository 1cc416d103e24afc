"""Synthetic periodic demonstrations made in code: planar closed curves and demos that converge onto them.

Shapes (``CYCLES``), all in metres, about 0.15-0.2 m across, centred away from the origin on purpose:

- ``ellipse``: a tilted ellipse (convex, smooth);
- ``bean``: a kidney shape, non-convex (its curvature changes sign on the dent) but star-shaped;
- ``square``: a square with rounded, near-sharp corners (corner radius 8 % of the side);
- ``horseshoe``: the outline of a 270° C-shaped band — *not* star-shaped about any point (every
  interior point sees some ray cross the outline four times), the case a star-shaped g cannot hold;
- ``thick_c``, ``kidney``, ``crescent``: more loops without a star centre (a fat C with a narrow
  hole, a kidney whose dent is too deep, a moon with rounded tips) — ``NOT_STAR_SHAPED`` with the
  horseshoe, the loops ``learn.unbend`` makes star-shaped;
- ``s_band``, ``dumbbell``: loops with two bays (an S, two lobes and a waist), ``BEYOND_UNBENDING``:
  the unbending maps do not reliably make them star-shaped and the periodic fit then refuses them
  with a clear error (the S always, the dumbbell on some seeds; ``bench/results/experiments.md``).

:func:`reference_cycle` gives the exact curve, arclength-sampled; :func:`make_cycle_demos` gives
demonstrations as a human would record them: each starts off the cycle (alternately inside and
outside), converges onto it within about half a revolution, then goes round for 2-3 revolutions in
total, slowing down in tight turns, with per-demo speed variation, a smooth few-mm wobble, sensor
noise and 100 Hz time stamps with jitter. ``lifted=True`` puts the planar loop on the curved surface
``z = dome_height(x, y)`` (the massage-like 3-D case).
"""

from __future__ import annotations

import math

import numpy as np

from learn.demos import Demos, validate

CYCLES = ("ellipse", "bean", "square", "horseshoe", "thick_c", "kidney", "crescent", "s_band", "dumbbell")
NOT_STAR_SHAPED = ("horseshoe", "thick_c", "kidney", "crescent")     # no star centre; learn.unbend unbends them
BEYOND_UNBENDING = ("s_band", "dumbbell")                           # no star centre; the fit refuses them

_CENTRE = np.array([0.45, 0.05])      # where the shapes sit (m), like a spot on a table
_PERIOD = 4.0                         # nominal time for one revolution (s)
_RATE = 100.0                         # nominal sample rate (Hz)


# ---------------------------------------------------------------- exact shapes
def _ellipse(u: np.ndarray) -> np.ndarray:
    a, b, tilt = 0.10, 0.06, np.deg2rad(25.0)
    p = np.stack([a * np.cos(u), b * np.sin(u)], axis=1)
    c, s = np.cos(tilt), np.sin(tilt)
    return p @ np.array([[c, s], [-s, c]])


def _bean(u: np.ndarray) -> np.ndarray:
    # polar r(u) with a dent at the top: curvature changes sign there (non-convex), r > 0 (star-shaped)
    r = 0.08 * (1.0 + 0.18 * np.cos(2 * u) - 0.22 * np.exp(-((np.angle(np.exp(1j * (u - np.pi / 2)))) ** 2) / 0.25))
    return np.stack([1.15 * r * np.cos(u), r * np.sin(u)], axis=1)


def _square(u: np.ndarray) -> np.ndarray:
    # rounded square by arclength: 4 straight sides + 4 quarter circles of radius rc
    half, rc = 0.08, 0.08 * 2 * 0.08          # side 0.16 m, corner radius 8 % of the side
    straight = 2 * (half - rc)
    seg = np.array([straight, np.pi / 2 * rc] * 4)
    total = seg.sum()
    s = np.mod(u / (2 * np.pi), 1.0) * total
    ends = np.cumsum(seg)
    k = np.searchsorted(ends, s, side="right").clip(0, 7)
    local = s - (ends[k] - seg[k])
    out = np.empty((len(u), 2))
    for side in range(4):
        rot = np.array([[np.cos(side * np.pi / 2), -np.sin(side * np.pi / 2)],
                        [np.sin(side * np.pi / 2), np.cos(side * np.pi / 2)]])
        m = k == 2 * side                       # straight side x = half, y from -(half-rc) up
        p = np.stack([np.full(m.sum(), half), -(half - rc) + local[m]], axis=1)
        out[m] = p @ rot.T
        m = k == 2 * side + 1                   # corner arc centred at (half-rc, half-rc)
        ang = local[m] / rc
        p = np.stack([(half - rc) + rc * np.cos(ang), (half - rc) + rc * np.sin(ang)], axis=1)
        out[m] = p @ rot.T
    return out


def _band(centreline: np.ndarray, w: float) -> np.ndarray:
    """The outline of a band of half-width ``w`` about an open, smooth ``centreline`` (n, 2), with
    round caps, counter-clockwise: the left offset forward, a cap, the right offset backward, a cap.
    (Each offset is a curve as long as the centreline's radius of curvature exceeds ``w``.)"""
    d = np.gradient(centreline, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    normal = d @ np.array([[0.0, 1.0], [-1.0, 0.0]])         # +90°: the left of the direction of travel
    n = len(centreline)
    cap = np.linspace(0, np.pi, n // 4)

    def end_cap(p: np.ndarray, out: np.ndarray) -> np.ndarray:   # half circle from p + w·out turning left
        a0 = np.arctan2(out[1], out[0])
        return p + w * np.stack([np.cos(a0 + cap), np.sin(a0 + cap)], 1)

    return np.concatenate([centreline - w * normal, end_cap(centreline[-1], -normal[-1]),
                           (centreline + w * normal)[::-1], end_cap(centreline[0], normal[0])])


def _smoothed(outline: np.ndarray, u: np.ndarray, turn: np.ndarray | None = None, blur: int = 20) -> np.ndarray:
    """The closed ``outline`` resampled, smoothed by a periodic Gaussian of ``blur`` 4096ths of its
    length (so the curvature is continuous: a hand would round the joins too), optionally turned by
    ``turn``, its bounding box centred on 0, and read at the parameters ``u`` (by arclength)."""
    curve = _resample(outline, 4096)
    h = 3 * blur
    k = np.exp(-0.5 * (np.arange(-h, h + 1) / blur) ** 2)
    k /= k.sum()
    curve = np.stack([np.convolve(np.r_[c[-h:], c, c[:h]], k, mode="valid") for c in curve.T], 1)
    if turn is not None:
        curve = curve @ turn
    curve -= 0.5 * (curve.max(0) + curve.min(0))
    q = np.vstack([curve, curve[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    frac = np.mod(u / (2 * np.pi), 1.0) * s[-1]
    return np.stack([np.interp(frac, s, q[:, j]) for j in range(2)], 1)


def _arc(radius: float, half: float, n: int = 4000) -> np.ndarray:
    a = np.linspace(-half, half, n)
    return radius * np.stack([np.cos(a), np.sin(a)], 1)


_DOWN = np.array([[0.0, 1.0], [-1.0, 0.0]])                 # turns an opening on the left to point down


def _horseshoe(u: np.ndarray) -> np.ndarray:
    # outline of a band of half-width 25 mm about the arc of radius 70 mm over ±135°
    return _smoothed(_band(_arc(0.07, np.deg2rad(135.0)), 0.025), u, _DOWN)


def _thick_c(u: np.ndarray) -> np.ndarray:
    # a fat C: half-width 35 mm about an arc of radius 68 mm over ±135° (its hole 66 mm across)
    return _smoothed(_band(_arc(0.068, np.deg2rad(135.0)), 0.035), u, _DOWN)


def _kidney(u: np.ndarray) -> np.ndarray:
    # a kidney whose dent is too deep for any point to see all of it: half-width 40 mm about an arc
    # of radius 70 mm over ±100°
    return _smoothed(_band(_arc(0.07, np.deg2rad(100.0)), 0.04), u, _DOWN)


def _crescent(u: np.ndarray) -> np.ndarray:
    # a moon: the disc of radius 100 mm less a disc of radius 78 mm whose centre is 50 mm to the right
    # — 72 mm thick on the left, tapering to two tips a hand rounds (radius ~1 cm): no star centre
    # (each tip hides behind the other)
    R1, R2, off = 0.10, 0.078, 0.05
    a = math.acos((R1 * R1 + off * off - R2 * R2) / (2 * R1 * off))      # the tips, seen from the big centre
    b = math.pi - math.acos((R2 * R2 + off * off - R1 * R1) / (2 * R2 * off))   # ... from the small one
    outer = np.linspace(a, 2 * np.pi - a, 4000)
    inner = np.linspace(2 * np.pi - b, b, 4000)[1:-1]          # back along the bite, clockwise
    outline = np.concatenate([R1 * np.stack([np.cos(outer), np.sin(outer)], 1),
                              np.array([off, 0.0]) + R2 * np.stack([np.cos(inner), np.sin(inner)], 1)])
    return _smoothed(outline, u, _DOWN.T, blur=100)


def _dumbbell(u: np.ndarray) -> np.ndarray:
    # two round lobes (radius 50 mm, 150 mm apart) joined by a waist 40 mm wide and 58 mm long: from
    # any point, one lobe's shoulder hides behind the waist's corner — no star centre exists
    R, c, w = 0.05, 0.075, 0.02
    j = math.asin(w / R)                                      # where a lobe meets the waist, seen from its centre
    right = np.linspace(-(np.pi - j), np.pi - j, 3000)
    left = np.linspace(j, 2 * np.pi - j, 3000)
    xj = c - R * math.cos(j)
    waist = np.linspace(xj, -xj, 600)[1:-1]
    outline = np.concatenate([np.stack([c + R * np.cos(right), R * np.sin(right)], 1),
                              np.stack([waist, np.full(len(waist), w)], 1),
                              np.stack([-c + R * np.cos(left), R * np.sin(left)], 1),
                              np.stack([waist[::-1], np.full(len(waist), -w)], 1)])
    return _smoothed(outline, u)


def _s_band(u: np.ndarray) -> np.ndarray:
    # the outline of an S: a band of half-width 20 mm along two arcs of radius 45 mm, 240° each, bending
    # opposite ways — no point sees the whole loop (a C has one bay to hide behind, an S has two)
    R = 0.045
    up = np.linspace(np.pi / 6, 1.5 * np.pi, 2000)                  # the top bowl, counter-clockwise ...
    down = np.linspace(0.5 * np.pi, -5 * np.pi / 6, 2000)[1:]       # ... into the bottom one, clockwise
    line = np.concatenate([np.stack([R * np.cos(up), R + R * np.sin(up)], 1),
                           np.stack([R * np.cos(down), -R + R * np.sin(down)], 1)])
    return _smoothed(_band(line, 0.02), u)


_SHAPES = {"ellipse": _ellipse, "bean": _bean, "square": _square, "horseshoe": _horseshoe,
           "thick_c": _thick_c, "kidney": _kidney, "s_band": _s_band,
           "dumbbell": _dumbbell, "crescent": _crescent}


def _check(name: str) -> None:
    if name not in _SHAPES:
        raise ValueError(f"unknown cycle {name!r} (known: {', '.join(CYCLES)})")


def dome_height(xy: np.ndarray) -> np.ndarray:
    """Height (m) of the curved surface the lifted loops lie on: a dome of radius 0.2 m over the shapes."""
    R, top = 0.20, 0.30
    d2 = ((np.asarray(xy) - _CENTRE) ** 2).sum(axis=-1)
    return top + np.sqrt(np.maximum(R * R - d2, 0.0)) - R


def _dense(name: str, n: int = 20000) -> np.ndarray:
    """The curve sampled finely in its own parameter, counter-clockwise, no repeated end point."""
    return _CENTRE + _SHAPES[name](np.linspace(0.0, 2 * np.pi, n, endpoint=False))


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    """Arclength-uniform resampling of the closed polyline ``p`` to ``n`` points."""
    q = np.vstack([p, p[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    u = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(u, s, q[:, j]) for j in range(p.shape[1])], axis=1)


def reference_cycle(name: str, n: int = 400, lifted: bool = False) -> np.ndarray:
    """The exact closed curve ``name`` as (n, 2) points (or (n, 3) on the dome), arclength-sampled,
    in the demonstrated direction of travel (counter-clockwise), first point not repeated."""
    _check(name)
    if n < 3:
        raise ValueError(f"reference_cycle: need n >= 3 points, got {n}")
    p = _resample(_dense(name), n)
    return np.column_stack([p, dome_height(p)]) if lifted else p


def cycle_size(name: str) -> float:
    """The size the periodic benchmark measures errors against: the larger side of the bounding box (m)."""
    p = reference_cycle(name, 2000)
    return float((p.max(axis=0) - p.min(axis=0)).max())


# ---------------------------------------------------------------- demonstrations
def make_cycle_demos(name: str, n_demos: int = 3, loops: tuple[float, float] = (2.0, 3.0),
                     noise: float = 0.0005, seed: int = 0, lifted: bool = False) -> Demos:
    """``n_demos`` demonstrations of cycle ``name`` (kind="periodic", metres, seconds).

    Demo i starts off the cycle (even i inside at 45-70 % of the radius, odd i outside at 135-160 %;
    for a non-star loop, where that start falls near another part of it, 9 % of the size off along
    the normal),
    converges onto it (radial offset decaying with time constant ~0.12 of a period), and goes round
    ``U(loops)`` revolutions in total. ``noise`` is the std of white position noise (m).
    """
    _check(name)
    if n_demos < 1:
        raise ValueError(f"make_cycle_demos: need n_demos >= 1, got {n_demos}")
    if not (0 < loops[0] <= loops[1]):
        raise ValueError(f"make_cycle_demos: loops must be 0 < lo <= hi, got {loops}")
    rng = np.random.default_rng(seed)
    curve = _resample(_dense(name), 4000) - _CENTRE        # arclength-uniform, relative to centre
    # starts are offset radially about a point inside the loop: the centre, or for a loop that does
    # not wind round its centre (the horseshoe) the point inside it farthest from it
    from learn.metrics import interior_point, winding_numbers

    hub = np.zeros(2) if abs(winding_numbers(np.zeros((1, 2)), curve[::10])[0]) > 0.5 else interior_point(curve)
    seg = np.linalg.norm(np.roll(curve, -1, axis=0) - curve, axis=1)
    length = seg.sum()
    extent = float((curve.max(axis=0) - curve.min(axis=0)).max())
    # slow down in tight turns as people do: speed ∝ 1 / sqrt(1 + κ·L/8) (κ from the turning angle)
    tang = np.roll(curve, -1, axis=0) - curve
    turn = np.abs(np.angle(np.exp(1j * (np.arctan2(tang[:, 1], tang[:, 0])
                                        - np.arctan2(np.roll(tang, 1, axis=0)[:, 1], np.roll(tang, 1, axis=0)[:, 0])))))
    kappa = np.convolve(np.r_[turn[-15:], turn, turn[:15]], np.ones(31) / 31, mode="valid") / seg
    rel_speed = 1.0 / np.sqrt(1.0 + kappa * length / 8.0)
    # time per unit arclength so that one revolution takes _PERIOD at the nominal speed
    dt_ds = 1.0 / rel_speed
    dt_ds *= _PERIOD / (dt_ds * seg).sum()
    s_nodes = np.concatenate([[0.0], np.cumsum(seg)])
    t_nodes = np.concatenate([[0.0], np.cumsum(dt_ds * seg)])         # time along one revolution

    xs, ts, periods = [], [], []
    for i in range(n_demos):
        revs = rng.uniform(*loops)
        speed = rng.uniform(0.9, 1.1)                  # per-demo tempo
        period = _PERIOD / speed
        periods.append(period)
        phase0 = rng.uniform(0.0, 1.0)                 # start angle, as a fraction of a revolution
        duration = revs * period
        n = int(duration * _RATE)
        t = np.arange(n) / _RATE + rng.normal(0.0, 0.0005, n).clip(-0.002, 0.002)
        t[0] = 0.0
        frac = phase0 + t / period                     # revolutions travelled (time-parametrised)
        tau = np.interp(np.mod(frac, 1.0) * _PERIOD, t_nodes, s_nodes)       # arclength reached
        base = np.stack([np.interp(tau, s_nodes, np.r_[curve[:, j], curve[0, j]]) for j in range(2)], axis=1)
        # a radial offset about the hub can land near another part of a non-star loop (a C's band is
        # narrow, its caps run radially): draw again, and if no radial start is 7 % of the size off
        # the curve, start 9 % of the size off along the curve's normal instead (inside or outside,
        # as drawn). A star-shaped loop's radial starts are always ≥ 10 % off: the same draws as ever.
        offset = None
        for _ in range(20):
            start_factor = rng.uniform(0.45, 0.70) if i % 2 == 0 else rng.uniform(1.35, 1.60)
            if np.linalg.norm(curve - (hub + start_factor * (base[0] - hub)), axis=1).min() >= 0.07 * extent:
                break
        else:
            tangent = base[min(1, n - 1)] - base[0]
            normal = np.array([tangent[1], -tangent[0]]) / max(float(np.linalg.norm(tangent)), 1e-12)  # outward
            offset = (0.09 if i % 2 else -0.09) * extent * normal
        decay = np.exp(-t / (0.12 * period))
        if offset is None:
            on_path = hub + (1.0 + (start_factor - 1.0) * decay)[:, None] * (base - hub)
        else:
            on_path = base + decay[:, None] * offset
        wobble = _smooth_noise(rng, t, 0.0015, 1.5)    # slow lateral wander, metres
        x = on_path + wobble + rng.normal(0.0, noise, (n, 2)) + _CENTRE
        if lifted:
            x = np.column_stack([x, dome_height(x) + rng.normal(0.0, noise, n)])
        xs.append(x)
        ts.append(t)
    durations = [t[-1] - t[0] for t in ts]
    meta = {"task": f"synthetic:{name}", "units": "m", "shape": name, "lifted": lifted,
            "size": cycle_size(name), "nominal_period": _PERIOD, "seed": seed,
            # the demonstrated period, exact: each demo's own, weighted by its duration
            "period": float(np.dot(periods, durations) / np.sum(durations))}
    return validate(Demos(x=xs, t=ts, source=f"synthetic:{name}", kind="periodic", meta=meta))


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, amplitude: float, freq: float) -> np.ndarray:
    """A smooth 2-D wander: a few random sinusoids below ``freq`` Hz, std about ``amplitude``."""
    out = np.zeros((len(t), 2))
    for _ in range(4):
        f = rng.uniform(0.2, freq)
        out += rng.normal(0.0, amplitude / 2, 2) * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 2))
    return out


__all__ = ["CYCLES", "reference_cycle", "make_cycle_demos", "cycle_size", "dome_height"]
