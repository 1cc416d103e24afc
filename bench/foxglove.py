"""``foxglove`` benchmark: the live view's channels, and what the view costs the robot's 1 kHz loop.

One run, in alternating rounds (``pairs`` times): the closed loop ``sim run`` + ``serve start`` at
1 kHz over zenoh (loopback), once without a view, once with the view in the robot's process
(``sim run --foxglove``) and once with it in a process of its own (``sim view``, idle class), each
view with a third-party client (:mod:`bench.foxglove_client`) subscribed to every channel. Per part:

- **late ticks** (the node's own count): ticks that went on without the answer to their own state;
- **behind schedule**: ticks published more than 1 ms after their slot on the 1 kHz grid;
- **tick rate** and pacer overruns;
- with a view: per channel the message rate at the client and the latency — client receive time
  minus the message's log time (the instant the robot handed the state over, or for ``sim view`` the
  instant the state arrived in the view's process): the age of what a person sees.

Every process runs as the README recommends on a small machine (:func:`serve.bench.placement`): the robot on
one core, the policy and ``sim view`` on the other, each holding ``--cpu-latency 0`` where this user may.
Medians over the rounds; each view's late-tick difference (view − none) is taken within its round.
Results: ``foxglove.json`` and ``foxglove.md``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.foxglove_client import FoxgloveClient
from serve.bench import Placement


@dataclass(frozen=True)
class Settings:
    duration: float = 20.0      # s of robot time per part
    warmup: float = 2.0         # s excluded at the start (client subscribing, caches)
    pairs: int = 5               # rounds: the no-view baseline moves by several points from run to run here


NONE, IN_ROBOT, OWN_PROCESS = "none", "in the robot", "sim view"
VIEWS = (NONE, IN_ROBOT, OWN_PROCESS)


def _part(model: Path, view: str, s: Settings, tmp: Path, k: int, where: Placement) -> dict:
    from serve.bench import python_process, sim_stats, sim_view_process
    from serve.policy import wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.ticklog import read_tick_log

    port, robot, log = free_port(), "fxbench", tmp / f"ticks{k}.bin"
    policy = python_process("-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                            "--listen", f"tcp/127.0.0.1:{port}", *where.args("policy"), stderr=subprocess.DEVNULL)
    channels: dict = {}
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            wait_for_policy(session, robot, 30)
        fport = free_port()
        args = ["-m", "sim.cli", "run", "--robot", robot, "--duration", str(s.duration + s.warmup),
                "--start", "0.55,0.05,0.33", "--tick-log", str(log), "--connect", f"tcp/127.0.0.1:{port}",
                *where.args("robot")]
        viewer = None
        if view == IN_ROBOT:
            args += ["--foxglove", f"127.0.0.1:{fport}"]
        elif view == OWN_PROCESS:
            vport = free_port()
            args += ["--listen", f"tcp/127.0.0.1:{vport}"]
        sim = python_process(*args, stderr=subprocess.PIPE)
        if view == OWN_PROCESS:
            viewer = sim_view_process(robot, fport, f"tcp/127.0.0.1:{vport}", where.policy)
        if view != NONE:
            channels = asyncio.run(_watch(fport, viewer or sim, s))
        _, err = sim.communicate(timeout=s.duration * 5 + 120)
    finally:
        for p in (viewer, policy):
            if p is not None:
                p.send_signal(signal.SIGINT)
                p.wait(timeout=30)
    stats = sim_stats(sim, err)
    return {"view": view, **loop_figures(read_tick_log(log), int(s.warmup * 1000)),
            "overruns": stats.get("overruns", 0),
            "cpu_percent": 100 * stats["cpu_s"] / stats["wall_s"], "channels": channels}


def loop_figures(d: dict, k0: int) -> dict:
    """Late ticks, ticks behind schedule and the tick rate of a tick log (``sim.ticklog``) from tick ``k0`` on."""
    wall, lat = d["wall"][k0:], d["latency"][k0:]
    late = ~(wall + lat <= np.append(wall[1:], np.inf))      # answer after the next tick began (or never)
    offset = wall - (wall[0] + 1e-3 * np.arange(wall.size))
    n = offset.size // 1000 * 1000                       # against the best slot of each second (the pacer
    behind = (offset[:n].reshape(-1, 1000) - offset[:n].reshape(-1, 1000).min(axis=1, keepdims=True)).ravel()
    #                                                      resynchronises after a stall; no drift across it)
    return {"ticks": int(wall.size), "late_share": float(np.mean(late)), "behind_1ms_share": float(np.mean(behind > 1e-3)),
            "tick_rate_hz": float((wall.size - 1) / (wall[-1] - wall[0])), "wall_start": float(wall[0]),
            "wall_end": float(wall[-1])}


async def _watch(port: int, sim: subprocess.Popen, s: Settings) -> dict:
    for _ in range(600):
        if sim.poll() is not None:
            raise RuntimeError(f"{' '.join(sim.args[2:4])} exited before its view came up")
        try:
            c = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            break
        except OSError:
            await asyncio.sleep(0.05)
    await asyncio.sleep(0.5)
    await c.receive(0.2)                                 # take the advertisements
    await c.subscribe()
    await c.receive(s.warmup)
    got = await c.receive(s.duration - 1.0)
    await c.close()
    out = {}
    for topic in sorted({r.topic for r in got}):
        rs = [r for r in got if r.topic == topic]
        lat_ms = np.array([(r.recv_time_ns - r.log_time_ns) * 1e-6 for r in rs])
        span = (rs[-1].recv_time_ns - rs[0].recv_time_ns) * 1e-9 if len(rs) > 1 else 0.0
        out[topic] = {"messages": len(rs), "rate_hz": (len(rs) - 1) / span if span > 0 else None,
                      "latency_ms_p50": float(np.percentile(lat_ms, 50)),
                      "latency_ms_p99": float(np.percentile(lat_ms, 99)),
                      "bytes_mean": float(np.mean([len(r.data) for r in rs]))}
    return out


def hand_over_us(n: int = 200_000) -> float:
    """What the view costs the tick thread: one ``LiveView.on_tick`` call (µs), on a running view."""
    from sim.bus.messages import Keys
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.faces.foxglove import FoxgloveSettings, LiveView
    from sim.world.panda import KinematicTwin

    twin = KinematicTwin()
    state = twin.panda.state(0)
    push = np.zeros(3)
    twin.close()
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[])) as session, \
            LiveView(session, Keys("handover"), FoxgloveSettings(port=0)) as view:
        t0 = time.perf_counter()
        for _ in range(n):
            view.on_tick(state, push)
        return (time.perf_counter() - t0) / n * 1e6


def run(out_dir: str | Path = "bench/results", settings: Settings = Settings()) -> dict:
    from serve.bench import BenchSettings, bench_model, placement

    where = placement(True, BenchSettings.cpu_latency)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        model, _ = bench_model(tmp)
        for i in range(settings.pairs):
            for view in VIEWS:
                print(f"foxglove bench: round {i + 1}/{settings.pairs}, view: {view} "
                      f"({settings.duration:g} s at 1 kHz) ...", file=sys.stderr)
                parts.append(_part(model, view, settings, tmp, len(parts), where))
    by_view = {v: [p for p in parts if p["view"] == v] for v in VIEWS}
    med = lambda ps, k: float(np.median([p[k] for p in ps]))   # noqa: E731
    summary = {v: {"late_share": med(ps, "late_share"), "behind_1ms_share": med(ps, "behind_1ms_share"),
                   "tick_rate_hz": med(ps, "tick_rate_hz"), "sim_cpu_percent": med(ps, "cpu_percent")}
               for v, ps in by_view.items()}
    for v in (IN_ROBOT, OWN_PROCESS):            # within each round: the same minute's machine
        summary[v]["late_share_increase"] = float(np.median(
            [b["late_share"] - a["late_share"] for a, b in zip(by_view[NONE], by_view[v])]))
    summary["hand_over_us"] = hand_over_us()
    channels = {v: _channel_medians(by_view[v]) for v in (IN_ROBOT, OWN_PROCESS)}
    result = {"settings": vars(settings), "placement": dataclasses.asdict(where), "summary": summary,
              "channels": channels, "parts": parts,
              "load_avg": list(_loadavg()), "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (out_dir / "foxglove.json").write_text(json.dumps(result, indent=1))
    (out_dir / "foxglove.md").write_text(markdown(result))
    return result


def _placement_text(where: dict | None) -> str:
    if not where:
        return "Every process placed by the scheduler, no CPU latency request."
    pins = (f"The robot on CPU {where['robot']}, the policy and `sim view` on CPU {where['policy']}"
            if where.get("robot") else "Every process placed by the scheduler")
    awake = ("; every process holds `--cpu-latency {}`.".format(where["cpu_latency"])
             if where.get("cpu_latency") is not None else "; no CPU latency request.")
    return pins + awake


def _channel_medians(parts: list[dict]) -> dict:
    topics = sorted(set().union(*(p["channels"] for p in parts)))
    return {t: {k: float(np.median([p["channels"][t][k] for p in parts if t in p["channels"]
                                    and p["channels"][t][k] is not None]))
                for k in ("rate_hz", "latency_ms_p50", "latency_ms_p99", "bytes_mean")} for t in topics}


def _loadavg() -> tuple[float, float, float]:
    import os
    return os.getloadavg()


def markdown(r: dict) -> str:
    s, st = r["summary"], r["settings"]
    none, robot, own = s[NONE], s[IN_ROBOT], s[OWN_PROCESS]
    lines = [
        "# foxglove bench: the live view while the robot runs at 1 kHz (closed loop with `serve start`)",
        "",
        f"{st['pairs']} rounds of {st['duration']:g} s (no view / `sim run --foxglove` / `sim view` in a process "
        f"of its own, each view with a subscribed third-party client), medians; load average at the end "
        f"{r['load_avg'][0]:.1f} on 2 cores. " + _placement_text(r.get("placement")),
        "",
        "| | no view | view in the robot | `sim view` |",
        "| --- | ---: | ---: | ---: |",
        f"| late ticks (answer missed its tick) | {100 * none['late_share']:.2f} % | {100 * robot['late_share']:.2f} % "
        f"| {100 * own['late_share']:.2f} % |",
        f"| late ticks − no view's, per round (median) | | **{100 * robot['late_share_increase']:+.2f} points** "
        f"| **{100 * own['late_share_increase']:+.2f} points** |",
        f"| ticks > 1 ms behind schedule | {100 * none['behind_1ms_share']:.2f} % | "
        f"{100 * robot['behind_1ms_share']:.2f} % | {100 * own['behind_1ms_share']:.2f} % |",
        f"| tick rate | {none['tick_rate_hz']:.1f} Hz | {robot['tick_rate_hz']:.1f} Hz | {own['tick_rate_hz']:.1f} Hz |",
        f"| sim process CPU | {none['sim_cpu_percent']:.0f} % | {robot['sim_cpu_percent']:.0f} % | "
        f"{own['sim_cpu_percent']:.0f} % |",
        f"| tick thread's cost of the view (one `on_tick` hand-over) | | {s['hand_over_us']:.2f} µs | |",
        "",
        "| channel | rate (Hz) in the robot / `sim view` | latency p50 (ms) | p99 (ms) | bytes |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    a, b = r["channels"][IN_ROBOT], r["channels"][OWN_PROCESS]
    for t in sorted(set(a) | set(b)):
        pair = lambda k, f: " / ".join(f.format(c[t][k]) if t in c else "–" for c in (a, b))  # noqa: E731
        lines.append(f"| `{t}` | {pair('rate_hz', '{:.1f}')} | {pair('latency_ms_p50', '{:.2f}')} | "
                     f"{pair('latency_ms_p99', '{:.2f}')} | {pair('bytes_mean', '{:.0f}')} |")
    lines += ["", "Latency: the client's receive time minus the message's log time — in the robot's process the "
                  "instant the robot handed the state over, in `sim view` the instant the state arrived there."]
    return "\n".join(lines) + "\n"
