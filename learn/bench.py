"""Benchmarks of the learner: protocol ``lasa-v1`` over the LASA shapes, and the periodic protocol
over the synthetic cycles of ``learn.cycles`` (definitions in ``learn.metrics``).

Each writes ``<suite>.json`` (every figure, settings, machine) and ``<suite>.md`` (the table) to
``out_dir``. Query time is the median wall time of one ``LearnedMotion.velocity`` call on a single
point (the serving path: numpy, no autograd), after a warm-up, measured one call at a time.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import platform
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from learn.metrics import PROTOCOL, discrete_metrics, periodic_metrics
from learn.progress import Progress
from learn.rollout import task_velocity

QUERY_CALLS = 2000
# mean SEA mm², Vrmse mm/s, DTWD mm of other methods on protocol lasa-v1 (figures quoted in issue 2)
PEERS = {"DMP": (143, 6.5, 2.0), "CLF-DM": (149, 4.65, 1.87), "SEDS": (366, 10.3, 5.9), "linear DS": (436, 15.6, 7.4)}


def machine_info() -> dict[str, Any]:
    import torch

    return {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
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


SIX = ("Angle", "CShape", "GShape", "Leaf_1", "Sine", "Multi_Models_2")   # the held-out / seeds subset


def split_name(train: Sequence[int] | None) -> str:
    return "all" if train is None else "train " + ",".join(str(i) for i in train)


def run_lasa(shapes: Sequence[str] | None = None, out_dir: str | Path = "bench/results", scale: float = 1.0,
             preset_name: str = "fast", iterations: int | None = None, seed: int = 0,
             progress: bool = True, train_demos: Sequence[int] | None = None, name: str | None = None,
             checks: bool = True) -> dict:
    """Protocol lasa-v1 over ``shapes`` (default all 30): per-shape and mean figures, raw mm; with
    ``checks`` also each model's full and fast ``learn check`` verdicts (~5 s a shape).

    ``train_demos``: fit on these demos only and score the others (held out); default all 7 train
    and all 7 are scored. Written to ``<name>.json/.md`` (default ``lasa`` or ``lasa_heldout``).
    """
    from learn.data import lasa_shapes, load_lasa
    from learn.demos import Demos
    from learn.fitting import fit

    shapes = list(shapes) if shapes else lasa_shapes()
    settings = _settings(preset_name, iterations)
    name = name or ("lasa" if train_demos is None else "lasa_heldout")
    rows: dict[str, dict[str, float]] = {}
    with Progress(len(shapes), f"bench {name}", enabled=progress) as bar:
        for shape in shapes:
            demos = load_lasa(shape)
            train = list(range(len(demos))) if train_demos is None else list(train_demos)
            test = list(range(len(demos))) if train_demos is None else [i for i in range(len(demos)) if i not in train]
            fit_on = Demos([demos.x[i] for i in train], [demos.t[i] for i in train], demos.source, demos.kind, demos.meta)
            t0 = time.process_time()
            motion = fit(fit_on, kind="discrete", settings=settings, seed=seed, progress=False, evaluate=False)
            cpu = time.process_time() - t0
            m = discrete_metrics(task_velocity(motion), [demos.x[i] for i in test], [demos.t[i] for i in test],
                                 motion.target_task, scale=scale, tol=1.0)
            verdicts = _check_verdicts(motion) if checks else {}
            rows[shape] = {"sea": m.sea, "vrmse": m.vrmse, "dtwd": m.dtwd, "final_error": m.final_error,
                           "convergence": m.convergence, **verdicts,
                           "train_s": float(motion.metadata["fit"]["train_seconds"]), "train_cpu_s": cpu,
                           "iterations": int(motion.metadata["fit"].get("iterations", 0)),
                           "query_us": query_us(motion, np.concatenate(demos.x)[::7])}
            bar.update(1, postfix=f"{shape}: SEA {m.sea:.0f} conv {m.convergence:.2f}")
            partial = _lasa_result(rows, scale, preset_name, settings, seed, False, train_demos, out_dir)
            _write(out_dir, name, partial, lasa_markdown(partial))   # survives an interrupted run
    result = _lasa_result(rows, scale, preset_name, settings, seed, True, train_demos, out_dir)
    _write(out_dir, name, result, lasa_markdown(result))
    return result


def _check_verdicts(motion) -> dict:
    """The full and the fast ``learn check`` on one model: the fast one must never refuse a model the
    full one passes (what a policy runs before it swaps a model in)."""
    from learn.check import check

    full, fast = check(motion).ok, check(motion, fast=True).ok
    return {"check_full": full, "check_fast": fast, "checks_agree": bool(fast or not full)}


def _lasa_result(rows: dict, scale: float, preset_name: str, settings, seed: int, complete: bool,
                 train_demos: Sequence[int] | None = None, out_dir: str | Path | None = None) -> dict:
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in LASA_COLUMNS + ("train_cpu_s",)}
    peers = load_peers(out_dir, train_demos) if out_dir is not None and scale == 1 else None
    return {"protocol": PROTOCOL, "complete": complete, "scale": scale, "split": split_name(train_demos),
            "train_demos": None if train_demos is None else list(train_demos),
            "peers": compare_with_peers(rows, peers) if peers else None,
            "six": _subset_means(rows, peers, SIX) if peers and all(n in rows for n in SIX) else None,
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
    if result.get("train_demos") is not None:
        head = head.replace("all 7 demos", f"trained on demos {','.join(map(str, result['train_demos']))}, "
                                           "scored on the others")
    peers = result.get("peers")
    cols = "| shape | SEA mm² | Vrmse mm/s | DTWD mm | final err mm | convergence | train s (CPU) | query µs |"
    lines = [cols + (" best peer SEA / Vrmse / DTWD |" if peers else ""),
             "|---|---:|---:|---:|---:|---:|---:|---:|" + ("---|" if peers else "")]

    def row(name: str, r: dict) -> str:
        text = (f"| {name} | {r['sea']:.1f} | {r['vrmse']:.2f} | {r['dtwd']:.2f} | {r['final_error']:.2f} | "
                f"{r['convergence']:.2f} | {r['train_s']:.2f} ({r.get('train_cpu_s', math.nan):.2f}) | {r['query_us']:.1f} |")
        if peers and name in peers["best"]:
            b = peers["best"][name]
            mark = lambda k: "**" if r[k] < b[k] else ""   # noqa: E731  bold: ours is better
            text += (f" {mark('sea')}{b['sea']:.1f}{mark('sea')} / {mark('vrmse')}{b['vrmse']:.2f}{mark('vrmse')}"
                     f" / {mark('dtwd')}{b['dtwd']:.2f}{mark('dtwd')} |")
        elif peers:
            text += " |"
        return text

    lines += [row(n, r) for n, r in result["shapes"].items()]
    lines.append(row("**mean**", result["mean"]))
    m = result["machine"]
    checked = [r for r in result["shapes"].values() if "check_full" in r]
    if checked:
        lines.append(f"\n`learn check`: the full check passes {sum(r['check_full'] for r in checked)} of "
                     f"{len(checked)} models, the fast one {sum(r['check_fast'] for r in checked)}; the fast one "
                     f"refused a model the full one passed: "
                     f"{'never' if all(r['checks_agree'] for r in checked) else 'YES — a contradiction'}.")
    foot = (f"\nmedian train {result['median_train_s']:.2f} s wall, median query {result['median_query_us']:.1f} µs, "
            f"min convergence {result['min_convergence']:.2f}; {m['cores']} cores, load average {m.get('load', '?')}.")
    if peers:
        foot += ("\n\nPeers measured on the same protocol and split (`learn bench peers`, "
                 + "; ".join(f"{n} mean {v['sea']:.1f} / {v['vrmse']:.2f} / {v['dtwd']:.2f}, convergence "
                             f"{v['convergence']:.2f}" for n, v in peers["means"].items())
                 + f"). Ours better than the best of the three on SEA on {peers['wins']['sea']} of "
                 f"{peers['shapes']} shapes, on Vrmse on {peers['wins']['vrmse']}, on DTWD on {peers['wins']['dtwd']}; "
                 + "better than DMP on the means: "
                 + ", ".join(f"{k} {'yes' if peers['vs_dmp'][k] else 'no'}" for k in ("sea", "vrmse", "dtwd")) + ".")
    six = result.get("six")
    if six:
        foot += (f"\n\nThe six shapes {', '.join(SIX)} (mean SEA / Vrmse / DTWD): "
                 + "; ".join(f"{n} {v['sea']:.1f} / {v['vrmse']:.2f} / {v['dtwd']:.2f}" for n, v in six.items())
                 + ". Better than DMP on all three: "
                 + ("yes" if all(six["ours"][k] < six["DMP"][k] for k in ("sea", "vrmse", "dtwd")) else "no") + ".")
    if s == 1 and len(result["shapes"]) == 30 and result.get("train_demos") is None:
        foot += ("\n\nPeer means quoted in issue 2 (all 30 shapes, SEA / Vrmse / DTWD): "
                 + "; ".join(f"{n} {a:g} / {b:g} / {c:g}" for n, (a, b, c) in PEERS.items()) + ".")
    return head + "\n".join(lines) + "\n" + foot


# ---------------------------------------------------------------- peers, seeds, end-to-end fit time
def _peers_file(train_demos: Sequence[int] | None) -> str:
    return "peers" if train_demos is None else "peers_heldout"


def run_peers(shapes: Sequence[str] | None = None, out_dir: str | Path = "bench/results",
              train_demos: Sequence[int] | None = None, progress: bool = True) -> dict:
    """DMP, CLF-DM and SEDS (``learn.peers``) on protocol lasa-v1, per shape, same split as ``run_lasa``."""
    from learn.data import lasa_shapes, load_lasa
    from learn.peers import PEER_NAMES, score_peer

    shapes = list(shapes) if shapes else lasa_shapes()
    rows: dict[str, dict[str, dict[str, float]]] = {}
    name = _peers_file(train_demos)
    with Progress(len(shapes), f"bench {name}", enabled=progress) as bar:
        for shape in shapes:
            demos = load_lasa(shape)
            train = list(range(len(demos))) if train_demos is None else list(train_demos)
            test = list(range(len(demos))) if train_demos is None else [i for i in range(len(demos)) if i not in train]
            rows[shape] = {}
            for peer in PEER_NAMES:
                t0 = time.process_time()
                r = score_peer(peer, demos, train, test)
                rows[shape][peer] = {**r, "train_cpu_s": time.process_time() - t0}
            bar.update(1, postfix=shape)
    means = {p: {k: float(np.mean([rows[s][p][k] for s in rows])) for k in ("sea", "vrmse", "dtwd", "convergence")}
             for p in PEER_NAMES}
    result = {"protocol": PROTOCOL, "split": split_name(train_demos),
              "train_demos": None if train_demos is None else list(train_demos), "shapes": rows, "means": means,
              "machine": machine_info(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    lines = ["| shape | " + " | ".join(f"{p} SEA / Vrmse / DTWD / conv" for p in PEER_NAMES) + " |",
             "|---|" + "---:|" * len(PEER_NAMES)]
    for shape, r in list(rows.items()) + [("**mean**", means)]:
        lines.append(f"| {shape} | " + " | ".join(
            f"{r[p]['sea']:.1f} / {r[p]['vrmse']:.2f} / {r[p]['dtwd']:.2f} / {r[p]['convergence']:.2f}"
            for p in PEER_NAMES) + " |")
    md = (f"### Peers on LASA, protocol {PROTOCOL} ({len(rows)} shapes, {split_name(train_demos)}, raw mm)\n\n"
          + "\n".join(lines) + "\n\nDMP: `movement_primitives` (dfki-ric); SEDS and CLF-DM: `learn/peers.py` "
          "(equations in its docstring). Means quoted in issue 2: " +
          "; ".join(f"{n} {a:g} / {b:g} / {c:g}" for n, (a, b, c) in PEERS.items()) + ".")
    _write(out_dir, name, result, md)
    return result


def load_peers(out_dir: str | Path, train_demos: Sequence[int] | None) -> dict | None:
    path = Path(out_dir) / f"{_peers_file(train_demos)}.json"
    try:
        peers = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return peers if peers.get("train_demos") == (None if train_demos is None else list(train_demos)) else None


def _subset_means(rows: dict, peers: dict, shapes: Sequence[str]) -> dict:
    """Mean SEA / Vrmse / DTWD over ``shapes``: ours and each peer's."""
    keys = ("sea", "vrmse", "dtwd")
    out = {"ours": {k: float(np.mean([rows[s][k] for s in shapes])) for k in keys}}
    for p in next(iter(peers["shapes"].values())):
        out[p] = {k: float(np.mean([peers["shapes"][s][p][k] for s in shapes])) for k in keys}
    return out


def compare_with_peers(rows: dict, peers: dict) -> dict | None:
    """Per shape the best peer on each metric; how many shapes ours beats it on; ours vs DMP on the means."""
    common = [s for s in rows if s in peers["shapes"]]
    if not common:
        return None
    keys = ("sea", "vrmse", "dtwd")
    best = {s: {k: min(p[k] for p in peers["shapes"][s].values()) for k in keys} for s in common}
    wins = {k: sum(rows[s][k] < best[s][k] for s in common) for k in keys}
    ours = {k: float(np.mean([rows[s][k] for s in common])) for k in keys}
    dmp = {k: float(np.mean([peers["shapes"][s]["DMP"][k] for s in common])) for k in keys}
    means = {p: {k: float(np.mean([peers["shapes"][s][p][k] for s in common])) for k in keys + ("convergence",)}
             for p in next(iter(peers["shapes"].values()))}
    return {"shapes": len(common), "best": best, "wins": wins, "means": means,
            "vs_dmp": {k: ours[k] < dmp[k] for k in keys}}


def run_seeds(shapes: Sequence[str] = SIX, seeds: Sequence[int] = (0, 1, 2, 3, 4),
              out_dir: str | Path = "bench/results", progress: bool = True) -> dict:
    """Robustness to the seed: each shape fitted with each seed (all 7 demos); worst / best SEA."""
    from learn.data import load_lasa
    from learn.fitting import fit

    rows: dict[str, dict[str, Any]] = {}
    with Progress(len(shapes) * len(seeds), "bench seeds", enabled=progress) as bar:
        for shape in shapes:
            demos = load_lasa(shape)
            per = []
            for seed in seeds:
                motion = fit(demos, kind="discrete", seed=seed, progress=False, evaluate=False)
                m = discrete_metrics(task_velocity(motion), demos.x, demos.t, motion.target_task)
                per.append({"seed": seed, "sea": m.sea, "vrmse": m.vrmse, "dtwd": m.dtwd, "convergence": m.convergence})
                bar.update(1, postfix=f"{shape} seed {seed}")
            sea = [p["sea"] for p in per]
            rows[shape] = {"runs": per, "sea_best": min(sea), "sea_worst": max(sea), "ratio": max(sea) / min(sea),
                           "min_convergence": min(p["convergence"] for p in per)}
    result = {"protocol": PROTOCOL, "seeds": list(seeds), "shapes": rows, "max_ratio": max(r["ratio"] for r in rows.values()),
              "machine": machine_info(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    lines = ["| shape | SEA per seed mm² | best | worst | worst / best | Vrmse per seed | min convergence |",
             "|---|---|---:|---:|---:|---|---:|"]
    for shape, r in rows.items():
        seas = " ".join(f"{p['sea']:.0f}" for p in r["runs"])
        vrs = " ".join(f"{p['vrmse']:.2f}" for p in r["runs"])
        lines.append(f"| {shape} | {seas} | {r['sea_best']:.1f} | {r['sea_worst']:.1f} | {r['ratio']:.2f} | {vrs} | "
                     f"{r['min_convergence']:.2f} |")
    md = (f"### Seeds: {len(seeds)} seeds per shape (all 7 demos, protocol {PROTOCOL})\n\n" + "\n".join(lines)
          + f"\n\nLargest worst/best SEA ratio {result['max_ratio']:.2f} (goal ≤ 1.5).")
    _write(out_dir, "lasa_seeds", result, md)
    return result


def run_fit_time(shapes: Sequence[str] | None = None, out_dir: str | Path = "bench/results",
                 progress: bool = True) -> dict:
    """``learn fit lasa:<Shape> -o MODEL`` as a user runs it (new process, figure included): wall time
    from process start to the model file on disk, and the training time the fit reports."""
    from learn.data import lasa_shapes
    from learn.store import load_model

    shapes = list(shapes) if shapes else lasa_shapes()
    rows: dict[str, dict[str, float]] = {}
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    learn = str(Path(sys.executable).with_name("learn"))     # the console command of this environment
    if not os.access(learn, os.X_OK):
        raise RuntimeError(f"{learn}: no learn command beside this Python (pip install -e . makes it)")
    with tempfile.TemporaryDirectory() as tmp, Progress(len(shapes), "bench fit time", enabled=progress) as bar:
        for shape in shapes:
            model = Path(tmp) / f"{shape}.lfd"
            ru = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            proc = subprocess.Popen([learn, "fit", f"lasa:{shape}", "-o", str(model), "-q"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
            to_file = math.nan
            while proc.poll() is None:        # the model file appears before the figure and the table
                if math.isnan(to_file) and model.exists():
                    to_file = time.perf_counter() - t0
                time.sleep(0.005)
            total = time.perf_counter() - t0
            ru2 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (ru2.ru_utime - ru.ru_utime) + (ru2.ru_stime - ru.ru_stime)   # immune to the machine's load
            if proc.returncode != 0:
                raise RuntimeError(f"learn fit lasa:{shape} failed: {proc.stderr.read().decode()[-300:]}")
            if math.isnan(to_file):
                to_file = total
            fitinfo = load_model(model).metadata["fit"]
            rows[shape] = {"to_model_s": to_file, "command_s": total, "command_cpu_s": cpu,
                           "train_s": fitinfo["train_seconds"],
                           "train_cpu_s": fitinfo.get("cpu_seconds", math.nan)}
            bar.update(1, postfix=f"{shape}: {total:.1f} s")
    med = {k: float(np.median([r[k] for r in rows.values()]))
           for k in ("to_model_s", "command_s", "command_cpu_s", "train_s", "train_cpu_s")}
    result = {"shapes": rows, "median": med, "machine": machine_info(),
              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    md = (f"### `learn fit lasa:<Shape>` end to end ({len(rows)} shapes, default command with its figure)\n\n"
          f"| | median s | max s |\n|---|---:|---:|\n"
          + "\n".join(f"| {label} | {med[k]:.2f} | {max(r[k] for r in rows.values()):.2f} |" for label, k in
                      (("process start → model file", "to_model_s"), ("whole command (figure, table)", "command_s"),
                       ("whole command, CPU (user + system)", "command_cpu_s"),
                       ("training (wall)", "train_s"), ("training (CPU)", "train_cpu_s")))
          + f"\n\nGoals (medians): the whole command ≤ 2.5 s, the model file ≤ 5 s, training ≤ 3 s. Load average at the end {result['machine']['load']}.")
    _write(out_dir, "fit_time", result, md)
    return result


# ---------------------------------------------------------------- periodic
PERIODIC_SEEDS = (0, 1, 2, 3, 4)
# the bar for every run of every family: mean distance ≤ 1 % of the size, max ≤ 3 %, period
# error ≤ 2 %, every random start reaches the cycle
PERIODIC_TARGETS = {"cycle_mean_pct": 1.0, "cycle_max_pct": 3.0, "period_error_pct": 2.0, "reach_fraction": 1.0}


def periodic_cases() -> list[tuple[str, bool]]:
    """Every planar cycle of ``learn.cycles`` (the ones beyond unbending are expected to be refused by
    the fit) plus the bean and the horseshoe lifted onto a dome (3-D)."""
    from learn.cycles import CYCLES

    return [(name, False) for name in CYCLES] + [("bean", True), ("horseshoe", True)]


def _periodic_run(name: str, lifted: bool, seed: int, settings) -> dict:
    """One fit of one family at one seed: the periodic protocol's figures, fit time, query time, and
    the verdicts of the full and the fast ``learn check`` (which must never contradict each other)."""
    from learn.check import check
    from learn.cycles import make_cycle_demos, reference_cycle
    from learn.demos import DemoError
    from learn.fitting import fit, learned_cycle

    demos = make_cycle_demos(name, seed=seed, lifted=lifted)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        motion = fit(demos, kind="periodic", settings=settings, seed=seed, progress=False, evaluate=False)
    except DemoError as e:
        return {"seed": seed, "refused": str(e)}
    fit_s, fit_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    cycle, period = learned_cycle(motion)
    m = periodic_metrics(task_velocity(motion), cycle, period, reference_cycle(name, 2000, lifted=lifted),
                         float(demos.meta["period"]))      # exact: the period the demos were made with
    full, fast = check(motion), check(motion, fast=True)
    return {"seed": seed, **m.to_dict(), "fit_s": fit_s, "fit_cpu_s": fit_cpu_s,
            "train_s": float(motion.metadata["fit"]["train_seconds"]),
            "query_us": query_us(motion, np.concatenate(demos.x)[::7]),
            "maps": int(motion.field.settings.maps), "check_full": full.ok, "check_fast": fast.ok,
            "checks_agree": bool(fast.ok or not full.ok),
            "meets_targets": bool(all(m.to_dict()[k] <= v for k, v in PERIODIC_TARGETS.items() if k != "reach_fraction")
                                  and m.reach_fraction >= PERIODIC_TARGETS["reach_fraction"])}


def _periodic_family(runs: list[dict]) -> dict:
    """A family over its seeds: the worst run on each figure, the median times."""
    fitted = [r for r in runs if "refused" not in r]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in runs], "refused": len(runs) - len(fitted)}
    if not fitted:
        return out
    for k in ("cycle_mean", "cycle_mean_pct", "cycle_max", "cycle_max_pct", "period_error_pct", "reach_time_median"):
        out[k] = float(max(r[k] for r in fitted))                          # the worst seed
    out["reach_fraction"] = float(min(r["reach_fraction"] for r in fitted))
    for k in ("fit_s", "fit_cpu_s", "train_s", "query_us"):
        out[k] = float(np.median([r[k] for r in fitted]))
    out["size"], out["starts"] = fitted[0]["size"], fitted[0]["starts"]
    out["meets_targets"] = sum(r["meets_targets"] for r in fitted)
    out["check_full"] = sum(r["check_full"] for r in fitted)
    out["checks_agree"] = bool(all(r["checks_agree"] for r in fitted))
    return out


def run_periodic(out_dir: str | Path = "bench/results", preset_name: str = "fast", iterations: int | None = None,
                 seed: int = 0, progress: bool = True, cases: Sequence[tuple[str, bool]] | None = None,
                 seeds: Sequence[int] = PERIODIC_SEEDS) -> dict:
    """The periodic protocol over the synthetic cycles: ``cases`` of (name, lifted onto a dome), default
    :func:`periodic_cases`, each at every seed of ``seeds`` (the demos' and the fit's). ``cycles``
    holds each family's worst seed, ``runs`` every run. (``seed`` is kept for the runner's signature:
    the seeds are ``seeds``.)"""
    cases = list(cases) if cases else periodic_cases()
    settings = _settings(preset_name, iterations)
    runs: dict[str, list[dict]] = {}
    with Progress(len(cases) * len(seeds), "bench periodic", enabled=progress) as bar:
        for name, lifted in cases:
            label = name + (" (3-D, on a dome)" if lifted else "")
            runs[label] = []
            for s in seeds:
                r = _periodic_run(name, lifted, int(s), settings)
                runs[label].append(r)
                bar.update(1, postfix=f"{label} s{s}: " + ("refused" if "refused" in r else
                                                             f"{r['cycle_mean_pct']:.2f}% reach {r['reach_fraction']:.2f}"))
                partial = _periodic_result(runs, preset_name, settings, seeds, False)
                _write(out_dir, "periodic", partial, periodic_markdown(partial))     # survives an interrupt
    result = _periodic_result(runs, preset_name, settings, seeds, True)
    _write(out_dir, "periodic", result, periodic_markdown(result))
    return result


def _periodic_result(runs: dict, preset_name: str, settings, seeds: Sequence[int], complete: bool) -> dict:
    cycles = {label: _periodic_family(rs) for label, rs in runs.items()}
    fitted = [r for rs in runs.values() for r in rs if "refused" not in r]
    keys = ("cycle_mean", "cycle_mean_pct", "cycle_max_pct", "period_error_pct", "reach_fraction",
            "reach_time_median", "fit_s", "fit_cpu_s", "train_s", "query_us")
    mean = {k: float(np.mean([r[k] for r in fitted])) for k in keys} if fitted else {}
    return {"protocol": "periodic-v1", "complete": complete, "units": "m", "preset": preset_name,
            "settings": settings.to_dict(), "seeds": [int(s) for s in seeds], "targets": PERIODIC_TARGETS,
            "cycles": cycles, "runs": runs, "mean": mean,
            "checks_agree": bool(all(r["checks_agree"] for r in fitted)),
            "machine": machine_info(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def periodic_markdown(result: dict) -> str:
    seeds = ",".join(str(s) for s in result["seeds"])
    starts = next((c["starts"] for c in result["cycles"].values() if "starts" in c), 100)
    t = result["targets"]
    head = (f"### Periodic, synthetic cycles (size = larger bounding-box side; {starts} random starts; seeds {seeds}; "
            f"preset `{result['preset']}`{'' if result.get('complete', True) else '; INCOMPLETE'})\n\n"
            f"Per family, the worst seed on each figure (median of the times). Targets for every run: mean ≤ "
            f"{t['cycle_mean_pct']:g} %, max ≤ {t['cycle_max_pct']:g} %, period error ≤ {t['period_error_pct']:g} %, "
            f"all starts reach (worst over the fitted seeds; a refused fit counts as not meeting them). `checks`: "
            f"fitted models the full `learn check` passes, and whether the fast one never refused a model the full "
            f"one passed.\n\n")
    lines = ["| cycle | size mm | worst mean dist mm (% size) | worst max dist mm (% size) | worst period err % | "
             "min reached | runs meeting targets | checks (full pass, agree) | fit s (CPU) | query µs |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, c in result["cycles"].items():
        n = len(c["seeds"])
        if "cycle_mean" not in c:
            lines.append(f"| {name} | | refused by the fit ({c['refused']}/{n}) | | | | 0/{n} | | | |")
            continue
        refused, fitted = (f", {c['refused']} refused" if c["refused"] else ""), n - c["refused"]
        lines.append(f"| {name} | {1000 * c['size']:.0f} | {1000 * c['cycle_mean']:.2f} ({c['cycle_mean_pct']:.2f}%) | "
                     f"{1000 * c['cycle_max']:.2f} ({c['cycle_max_pct']:.2f}%) | {c['period_error_pct']:.2f} | "
                     f"{c['reach_fraction']:.2f} | {c['meets_targets']}/{n}{refused} | {c['check_full']}/{fitted}, "
                     f"{'yes' if c['checks_agree'] else 'NO'} | {c['fit_s']:.1f} ({c['fit_cpu_s']:.1f}) | {c['query_us']:.1f} |")
    per = ["", "#### Every run", "",
           "| cycle | seed | mean % | max % | period err % | reached | maps | full check | fast check | fit s (CPU) | query µs |",
           "|---|---:|---:|---:|---:|---:|---:|---|---|---:|---:|"]
    for name, rs in result["runs"].items():
        for r in rs:
            if "refused" in r:
                per.append(f"| {name} | {r['seed']} | refused: {r['refused'][:120]} | | | | | | | | |")
                continue
            per.append(f"| {name} | {r['seed']} | {r['cycle_mean_pct']:.2f} | {r['cycle_max_pct']:.2f} | "
                       f"{r['period_error_pct']:.2f} | {r['reach_fraction']:.2f} | {r['maps']} | "
                       f"{'pass' if r['check_full'] else 'FAIL'} | {'pass' if r['check_fast'] else 'FAIL'} | "
                       f"{r['fit_s']:.1f} ({r['fit_cpu_s']:.1f}) | {r['query_us']:.1f} |")
    return head + "\n".join(lines + per)


__all__ = ["run_lasa", "run_peers", "run_seeds", "run_fit_time", "compare_with_peers", "load_peers", "run_periodic", "periodic_cases", "lasa_markdown", "periodic_markdown", "machine_info", "query_us"]
