"""Benchmarks of the learner: protocol ``lasa-v1`` over the LASA shapes, and the periodic protocol
over the synthetic cycles of ``learn.cycles`` (definitions in ``learn.metrics``).

Each writes ``<suite>.json`` (every figure, settings, machine) and ``<suite>.md`` (the table) to
``out_dir``. Query time is the median wall time of one ``LearnedMotion.velocity`` call on a single
point (the serving path: numpy, no autograd), after a warm-up, measured one call at a time.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from learn.metrics import PROTOCOL, demo_period, discrete_metrics, periodic_metrics
from learn.rollout import task_velocity
from sim.progress import Progress

QUERY_CALLS = 2000
# mean SEA mm², Vrmse mm/s, DTWD mm of other methods on protocol lasa-v1 (figures quoted in issue 2)
PEERS = {"DMP": (143, 6.5, 2.0), "CLF-DM": (149, 4.65, 1.87), "SEDS": (366, 10.3, 5.9), "linear DS": (436, 15.6, 7.4)}


def machine_info() -> dict[str, Any]:
    import torch

    return {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "platform": platform.platform()}


def query_us(motion, points: np.ndarray, calls: int = QUERY_CALLS) -> float:
    """Median µs of one single-point ``motion.velocity`` call."""
    pts = np.asarray(points, dtype=np.float64)
    for p in pts[:50]:
        motion.velocity(p)
    times = np.empty(calls)
    for i in range(calls):
        p = pts[i % len(pts)]
        t0 = time.perf_counter_ns()
        motion.velocity(p)
        times[i] = time.perf_counter_ns() - t0
    return float(np.median(times) / 1000.0)


def _settings(preset_name: str, iterations: int | None):
    from learn.train import preset

    return preset(preset_name) if iterations is None else preset(preset_name, iterations=iterations)


def _write(out_dir: str | Path, name: str, result: dict, markdown: str) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")
    (out / f"{name}.md").write_text(markdown + "\n")


# ---------------------------------------------------------------- LASA
LASA_COLUMNS = ("sea", "vrmse", "dtwd", "final_error", "convergence", "train_s", "query_us")


def run_lasa(shapes: Sequence[str] | None = None, out_dir: str | Path = "bench/results", scale: float = 1.0,
             preset_name: str = "fast", iterations: int | None = None, seed: int = 0,
             progress: bool = True) -> dict:
    """Protocol lasa-v1 over ``shapes`` (default all 30): per-shape and mean figures, raw mm."""
    from learn.data import lasa_shapes, load_lasa
    from learn.fit import fit

    shapes = list(shapes) if shapes else lasa_shapes()
    settings = _settings(preset_name, iterations)
    rows: dict[str, dict[str, float]] = {}
    with Progress(len(shapes), "bench lasa", enabled=progress) as bar:
        for name in shapes:
            demos = load_lasa(name)
            motion = fit(demos, kind="discrete", settings=settings, seed=seed, progress=False, evaluate=False)
            m = discrete_metrics(task_velocity(motion), demos.x, demos.t, motion.target_task, scale=scale, tol=1.0)
            rows[name] = {"sea": m.sea, "vrmse": m.vrmse, "dtwd": m.dtwd, "final_error": m.final_error,
                          "convergence": m.convergence,
                          "train_s": float(motion.metadata["fit"]["train_seconds"]),
                          "iterations": int(motion.metadata["fit"].get("iterations", 0)),
                          "query_us": query_us(motion, np.concatenate(demos.x)[::7])}
            bar.update(1, postfix=f"{name}: SEA {m.sea:.0f} conv {m.convergence:.2f}")
            partial = _lasa_result(rows, scale, preset_name, settings, seed, complete=False)
            _write(out_dir, "lasa", partial, lasa_markdown(partial))   # survives an interrupted run
    result = _lasa_result(rows, scale, preset_name, settings, seed, complete=True)
    _write(out_dir, "lasa", result, lasa_markdown(result))
    return result


def _lasa_result(rows: dict, scale: float, preset_name: str, settings, seed: int, complete: bool) -> dict:
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in LASA_COLUMNS}
    return {"protocol": PROTOCOL, "complete": complete, "scale": scale,
            "units": {"sea": f"mm² × {scale:g}²" if scale != 1 else "mm²", "vrmse": "mm/s", "dtwd": "mm",
                      "final_error": "mm"},
            "preset": preset_name, "settings": settings.to_dict(), "seed": seed, "shapes": rows, "mean": mean,
            "median_train_s": float(np.median([r["train_s"] for r in rows.values()])),
            "median_query_us": float(np.median([r["query_us"] for r in rows.values()])),
            "min_convergence": float(min(r["convergence"] for r in rows.values())),
            "machine": machine_info(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def lasa_markdown(result: dict) -> str:
    s = result["scale"]
    head = (f"### LASA, protocol {result['protocol']} ({len(result['shapes'])} shapes"
            + ("" if result.get("complete", True) else ", PARTIAL run") + ", all 7 demos, raw mm"
            + (f", positions × {s:g} for SEA/Vrmse" if s != 1 else "") + f", preset `{result['preset']}`)\n\n")
    lines = ["| shape | SEA mm² | Vrmse mm/s | DTWD mm | final err mm | convergence | train s | query µs |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]

    def row(name: str, r: dict) -> str:
        return (f"| {name} | {r['sea']:.1f} | {r['vrmse']:.2f} | {r['dtwd']:.2f} | {r['final_error']:.2f} | "
                f"{r['convergence']:.2f} | {r['train_s']:.1f} | {r['query_us']:.1f} |")

    lines += [row(n, r) for n, r in result["shapes"].items()]
    lines.append(row("**mean**", result["mean"]))
    m = result["machine"]
    foot = (f"\nmedian train {result['median_train_s']:.1f} s, median query {result['median_query_us']:.1f} µs, "
            f"min convergence {result['min_convergence']:.2f}; {m['cores']} cores, torch threads {m['torch_threads']}.")
    if s == 1 and len(result["shapes"]) == 30:
        foot += ("\n\nPeers on the same protocol (all 30 shapes, mean SEA / Vrmse / DTWD, as measured for issue 2): "
                 + "; ".join(f"{n} {a:g} / {b:g} / {c:g}" for n, (a, b, c) in PEERS.items()) + ".")
    return head + "\n".join(lines) + "\n" + foot


# ---------------------------------------------------------------- periodic
def run_periodic(out_dir: str | Path = "bench/results", preset_name: str = "fast", iterations: int | None = None,
                 seed: int = 0, progress: bool = True, cases: Sequence[tuple[str, bool]] | None = None) -> dict:
    """The periodic protocol over the synthetic cycles: ``cases`` of (name, lifted onto a dome);
    default every planar cycle plus the bean lifted (3-D)."""
    from learn.cycles import CYCLES, make_cycle_demos, reference_cycle
    from learn.fit import fit, learned_cycle

    cases = list(cases) if cases else [(name, False) for name in CYCLES] + [("bean", True)]
    settings = _settings(preset_name, iterations)
    rows: dict[str, dict[str, float]] = {}
    with Progress(len(cases), "bench periodic", enabled=progress) as bar:
        for name, lifted in cases:
            label = name + (" (3-D, on a dome)" if lifted else "")
            demos = make_cycle_demos(name, seed=seed, lifted=lifted)
            motion = fit(demos, kind="periodic", settings=settings, seed=seed, progress=False, evaluate=False)
            cycle, period = learned_cycle(motion)
            ref = reference_cycle(name, 2000, lifted=lifted)
            ref_period = demo_period(demos.x, demos.t, ref.mean(axis=0))
            m = periodic_metrics(task_velocity(motion), cycle, period, ref, ref_period)
            rows[label] = {**m.to_dict(), "train_s": float(motion.metadata["fit"]["train_seconds"]),
                           "query_us": query_us(motion, np.concatenate(demos.x)[::7])}
            bar.update(1, postfix=f"{label}: {m.cycle_mean_pct:.2f}% reach {m.reach_fraction:.2f}")
    keys = ("cycle_mean", "cycle_mean_pct", "cycle_max_pct", "period_error_pct", "reach_fraction",
            "reach_time_median", "train_s", "query_us")
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in keys}
    result = {"protocol": "periodic-v1", "units": "m", "preset": preset_name, "settings": settings.to_dict(),
              "seed": seed, "cycles": rows, "mean": mean, "machine": machine_info(),
              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    _write(out_dir, "periodic", result, periodic_markdown(result))
    return result


def periodic_markdown(result: dict) -> str:
    head = (f"### Periodic, synthetic cycles (size = larger bounding-box side; {next(iter(result['cycles'].values()))['starts']} "
            f"random starts; preset `{result['preset']}`)\n\n")
    lines = ["| cycle | size mm | mean dist mm (% size) | max dist mm (% size) | period err % | reached | "
             "median reach s | train s | query µs |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in result["cycles"].items():
        lines.append(f"| {name} | {1000 * r['size']:.0f} | {1000 * r['cycle_mean']:.2f} ({r['cycle_mean_pct']:.2f}%) | "
                     f"{1000 * r['cycle_max']:.2f} ({r['cycle_max_pct']:.2f}%) | {r['period_error_pct']:.1f} | "
                     f"{r['reach_fraction']:.2f} | {r['reach_time_median']:.2f} | {r['train_s']:.1f} | {r['query_us']:.1f} |")
    m = result["mean"]
    lines.append(f"| **mean** | | {1000 * m['cycle_mean']:.2f} ({m['cycle_mean_pct']:.2f}%) | ({m['cycle_max_pct']:.2f}%) | "
                 f"{m['period_error_pct']:.1f} | {m['reach_fraction']:.2f} | {m['reach_time_median']:.2f} | "
                 f"{m['train_s']:.1f} | {m['query_us']:.1f} |")
    return head + "\n".join(lines)



__all__ = ["run_lasa", "run_periodic", "lasa_markdown", "periodic_markdown", "machine_info", "query_us"]
