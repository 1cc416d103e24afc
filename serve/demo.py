"""``python -m serve.demo --out out``: the whole pipeline, for a point-to-point task and the massage task.

For each task: record kinesthetic demonstrations (``collect``), fit a stable motion (``learn``), run it
in closed loop over zenoh — ``sim run --lockstep --pushes human`` and ``serve start`` as separate
processes, the served run recorded live to MCAP — and draw what happened. ``out/report.md`` shows
the demos against the served path with the pushes marked, V(t) along the served path, and the
distance to the target (point-to-point) or to the learned cycle (periodic) over time; the MCAP files
of the demos and of the served runs lie next to it (open them in Foxglove).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TASKS = (("reach", 18.0), ("massage", 18.0))    # task, seconds served (a `human` push every 3-5 s)


@dataclass
class ServedRun:
    task: str
    kind: str
    t: np.ndarray
    x: np.ndarray               # (T, 3) served end-effector path
    push: np.ndarray            # (T, 3) push force
    V: np.ndarray               # (T,) Lyapunov function along the path
    distance: np.ndarray        # (T,) to the target or to the learned cycle
    stats: dict


def distance_to_polyline(x: np.ndarray, cycle: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 3) to the closed polyline ``cycle`` (M, 3)."""
    a, b = cycle, np.roll(cycle, -1, axis=0)
    ab = b - a
    out = np.empty(len(x))
    for i0 in range(0, len(x), 2000):          # chunks: bounded memory
        xc = x[i0:i0 + 2000]
        s = np.clip(np.einsum("nmk,mk->nm", xc[:, None] - a[None], ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
        out[i0:i0 + 2000] = np.linalg.norm(xc[:, None] - (a[None] + s[..., None] * ab[None]), axis=2).min(axis=1)
    return out


def world_cycle(motion) -> np.ndarray:
    from learn.fitting import learned_cycle

    c, _ = learned_cycle(motion, n=600)
    return motion.frame.to_world(c) if motion.frame is not None else c


def serve_closed_loop(model: Path, task: str, seconds: float, out_mcap: Path, tick_log: Path,
                      pushes: str = "human", seed: int = 1) -> dict:
    """``serve start`` + ``sim run --lockstep`` as processes on loopback; the run recorded to MCAP."""
    from collect.live import record_from_zenoh
    from serve.policy import wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session

    port, robot = free_port(), "panda"
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    ep = f"tcp/127.0.0.1:{port}"
    policy = subprocess.Popen([sys.executable, "-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                               "--listen", ep], env=env, stderr=subprocess.DEVNULL)
    done = threading.Event()
    recorder = threading.Thread(target=lambda: record_from_zenoh(f"{robot}/**", out_mcap, None,
                                                                 ZenohOptions(connect=[ep]), stop=done))
    try:
        with open_session(ZenohOptions(connect=[ep])) as s:
            wait_for_policy(s, robot)
        recorder.start()
        time.sleep(0.5)                 # the recorder's subscription reaches the policy's session
        sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--lockstep", "--robot", robot,
                                "--task", task, "--pushes", pushes, "--seed", str(seed),
                                "--duration", str(seconds), "--tick-log", str(tick_log), "--connect", ep],
                               env=env, stderr=subprocess.PIPE, text=True)
        _, err = sim.communicate()
        if sim.returncode != 0:
            raise RuntimeError(f"sim run failed: {err.strip().splitlines()[-1]}")
        stats = json.loads(err.strip().splitlines()[-1])
    finally:
        policy.send_signal(signal.SIGINT)
        policy.wait(timeout=20)
        done.set()                      # the recorder finalises its file
        if recorder.is_alive():
            recorder.join(30)
    return stats


def analyse(task: str, motion, tick_log: Path, stats: dict) -> ServedRun:
    from sim.ticklog import read_tick_log
    d = read_tick_log(tick_log)
    t, x, push = d["t"], d["position"], d["push"]
    if motion.kind == "periodic":
        dist = distance_to_polyline(x, world_cycle(motion))
    else:
        dist = np.linalg.norm(x - np.asarray(motion.target), axis=1)
    return ServedRun(task, motion.kind, t, x, push, np.asarray(motion.lyapunov(x)), dist, stats)


def push_windows(run: ServedRun) -> list[tuple[float, float]]:
    on = np.linalg.norm(run.push, axis=1) > 0
    edges = np.flatnonzero(np.diff(on.astype(int)))
    starts = [run.t[i + 1] for i in edges if not on[i]]
    ends = [run.t[i] for i in edges if on[i]]
    if on[-1]:
        ends.append(run.t[-1])
    return list(zip(starts, ends))


def recovery(run: ServedRun, tol: float = 5e-3) -> list[dict]:
    """Per push: distance when it began, the largest within 0.5 s after it ended, and the time after
    its end until the arm is back within ``tol`` (None: not before the run ended)."""
    out = []
    for t0, t1 in push_windows(run):
        i0 = int(np.searchsorted(run.t, t0))
        back = np.flatnonzero((run.t >= t1) & (run.distance < tol))
        out.append({"t0": float(t0), "before_mm": float(1e3 * run.distance[i0]),
                    "peak_mm": float(1e3 * run.distance[(run.t >= t0) & (run.t <= t1 + 0.5)].max()),
                    "back_after_s": float(run.t[back[0]] - t1) if back.size else None})
    return out


def plot(run: ServedRun, demos, motion, png: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for k, xd in enumerate(demos.x):
        xw = motion.frame.to_world(xd) if motion.frame is not None else xd      # demos are in the task frame
        ax[0].plot(xw[:, 0], xw[:, 1], ":", color="0.5", lw=1, label="demos" if k == 0 else None)
    ax[0].plot(run.x[:, 0], run.x[:, 1], "-", color="tab:red", lw=1.2, label="served")
    on = np.linalg.norm(run.push, axis=1) > 0
    ax[0].plot(run.x[on, 0], run.x[on, 1], ".", color="tab:orange", ms=2, label="during pushes")
    if run.kind == "periodic":
        c = world_cycle(motion)
        ax[0].plot(c[:, 0], c[:, 1], "-", color="gold", lw=2, alpha=0.7, label="learned cycle")
    else:
        tw = np.asarray(motion.target)
        ax[0].plot(tw[0], tw[1], "k*", ms=12, label="target")
    ax[0].set(xlabel="x (m)", ylabel="y (m)", title=f"{run.task}: demos vs served path", aspect="equal")
    ax[0].legend(fontsize=7)
    for a, y, label in ((ax[1], run.V, "V(x(t))"), (ax[2], np.maximum(1e3 * run.distance, 1e-2),
                        "distance to " + ("the cycle" if run.kind == "periodic" else "the target") + " (mm)")):
        a.plot(run.t, y, color="tab:blue", lw=1)
        for t0, t1 in push_windows(run):
            a.axvspan(t0, t1, color="tab:orange", alpha=0.3)
        a.set(xlabel="t (s)", title=label)
    ax[2].axhline(5.0, color="k", ls="--", lw=0.8)
    ax[2].set_yscale("log")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def run_demo(out: Path, demos: int = 5, iterations: int | None = None) -> Path:
    import torch

    from collect.record import record
    from learn import fit, load_demos, save_model
    from learn.train import preset

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    settings = preset("fast") if iterations is None else preset("fast", iterations=iterations)
    sections = []
    for task, seconds in TASKS:
        t_start = time.monotonic()
        rec = out / f"{task}_demos.mcap"
        print(record(task, demos, rec, seed=0, rate=100.0, progress=True).describe(), file=sys.stderr)
        d = load_demos(str(rec))
        motion = fit(d, settings=settings)
        model = out / f"{task}.lfd"
        save_model(model, motion)
        served_mcap, ticks = out / f"{task}_served.mcap", out / f"{task}_served_ticks.npz"
        stats = serve_closed_loop(model, task, seconds, served_mcap, ticks)
        run = analyse(task, motion, ticks, stats)
        png = plot(run, d, motion, out / f"{task}_served.png")
        rec_table = "\n".join(
            f"| {r['t0']:.2f} | {r['before_mm']:.1f} | {r['peak_mm']:.1f} | " + ("—" if r["back_after_s"] is None else f"{r['back_after_s']:.2f}")
            + " |" for r in recovery(run))
        sections.append(
            f"## {task} ({motion.kind})\n\n![{task}]({png.name})\n\n"
            f"{len(d)} demos recorded in `{rec.name}`, model `{model.name}`, served run `{served_mcap.name}` "
            f"({stats['ticks']} ticks in lockstep, {stats['timeouts']} timeouts, {stats['lost']} lost; "
            f"final distance {1e3 * run.distance[-1]:.1f} mm; {time.monotonic() - t_start:.0f} s for this task).\n\n"
            "| push at (s) | distance before (mm) | largest (mm) | back within 5 mm after its end (s) |\n"
            "|---|---|---|---|\n" + rec_table + "\n")
    report = out / "report.md"
    report.write_text("# demo: record -> learn -> serve over zenoh, with pushes\n\n"
                      "Orange: while a scripted `human` push acts. Demos dotted grey, served path red.\n\n"
                      + "\n".join(sections))
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m serve.demo", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out"))
    p.add_argument("--demos", type=int, default=5)
    p.add_argument("--iterations", type=int, default=None, help="training iterations (default: the fast preset)")
    args = p.parse_args(argv)
    print(run_demo(args.out, args.demos, args.iterations))
    return 0


if __name__ == "__main__":
    sys.exit(main())
