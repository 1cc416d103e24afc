"""``foxglove`` benchmark: the live view's channels, and what the view costs the robot's 1 kHz loop.

One run, in alternating pairs (``pairs`` times): the closed loop ``sim run`` + ``serve start`` at
1 kHz over zenoh (loopback), once without the view and once with ``sim run --foxglove`` and a
third-party client (:mod:`bench.foxglove_client`) subscribed to every channel. Per part:

- **late ticks** (the node's own count): ticks that went on without the answer to their own state;
- **behind schedule**: ticks published more than 1 ms after their slot on the 1 kHz grid;
- **tick rate** and pacer overruns;
- with the view: per channel the message rate at the client and the latency — client receive time
  minus the instant the robot handed the state over (the message's log time): the age of what a
  person sees.

Medians over the pairs; the late-tick difference (view − none) is taken within each pair.
Results: ``foxglove.json`` and ``foxglove.md``.
"""

from __future__ import annotations

import asyncio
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


@dataclass(frozen=True)
class Settings:
    duration: float = 20.0      # s of robot time per part
    warmup: float = 2.0         # s excluded at the start (client subscribing, caches)
    pairs: int = 2


def _part(model: Path, view: bool, s: Settings, tmp: Path, k: int) -> dict:
    from serve.bench import python_process, sim_stats
    from serve.policy import wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.ticklog import read_tick_log

    port, robot, log = free_port(), "fxbench", tmp / f"ticks{k}.bin"
    policy = python_process("-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                            "--listen", f"tcp/127.0.0.1:{port}", stderr=subprocess.DEVNULL)
    channels: dict = {}
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            wait_for_policy(session, robot, 30)
        fport = free_port()
        args = ["-m", "sim.cli", "run", "--robot", robot, "--duration", str(s.duration + s.warmup),
                "--start", "0.55,0.05,0.33", "--tick-log", str(log), "--connect", f"tcp/127.0.0.1:{port}"]
        if view:
            args += ["--foxglove", f"127.0.0.1:{fport}"]
        sim = python_process(*args, stderr=subprocess.PIPE)
        if view:
            channels = asyncio.run(_watch(fport, sim, s))
        _, err = sim.communicate(timeout=s.duration * 5 + 120)
    finally:
        policy.send_signal(signal.SIGINT)
        policy.wait(timeout=30)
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
            raise RuntimeError("sim run exited before its view came up")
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
    from serve.bench import bench_model

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        model, _ = bench_model(tmp)
        for i in range(settings.pairs):
            for view in (False, True):
                print(f"foxglove bench: pair {i + 1}/{settings.pairs}, {'with' if view else 'without'} the view "
                      f"({settings.duration:g} s at 1 kHz) ...", file=sys.stderr)
                parts.append(_part(model, view, settings, tmp, len(parts)))
    without = [p for p in parts if not p["view"]]
    with_view = [p for p in parts if p["view"]]
    med = lambda ps, k: float(np.median([p[k] for p in ps]))   # noqa: E731
    topics = sorted(set().union(*(p["channels"] for p in with_view)))
    channels = {t: {k: float(np.median([p["channels"][t][k] for p in with_view if t in p["channels"]
                                        and p["channels"][t][k] is not None]))
                    for k in ("rate_hz", "latency_ms_p50", "latency_ms_p99", "bytes_mean")} for t in topics}
    summary = {
        "late_share_without": med(without, "late_share"), "late_share_with": med(with_view, "late_share"),
        "late_share_increase": float(np.median([b["late_share"] - a["late_share"] for a, b in zip(without, with_view)])),
        "behind_1ms_without": med(without, "behind_1ms_share"), "behind_1ms_with": med(with_view, "behind_1ms_share"),
        "tick_rate_without": med(without, "tick_rate_hz"), "tick_rate_with": med(with_view, "tick_rate_hz"),
        "sim_cpu_without": med(without, "cpu_percent"), "sim_cpu_with": med(with_view, "cpu_percent"),
        "hand_over_us": hand_over_us(),
    }
    result = {"settings": vars(settings), "summary": summary, "channels": channels, "parts": parts,
              "load_avg": list(_loadavg()), "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (out_dir / "foxglove.json").write_text(json.dumps(result, indent=1))
    (out_dir / "foxglove.md").write_text(markdown(result))
    return result


def _loadavg() -> tuple[float, float, float]:
    import os
    return os.getloadavg()


def markdown(r: dict) -> str:
    s, st = r["summary"], r["settings"]
    lines = [
        "# foxglove bench: the live view while the robot runs at 1 kHz (closed loop with `serve start`)",
        "",
        f"{st['pairs']} pairs of {st['duration']:g} s (without / with `sim run --foxglove` and a subscribed "
        f"third-party client), medians; load average at the end {r['load_avg'][0]:.1f} on 2 cores.",
        "",
        "| | without view | with view |",
        "| --- | ---: | ---: |",
        f"| late ticks (answer missed its tick) | {100 * s['late_share_without']:.2f} % | {100 * s['late_share_with']:.2f} % |",
        f"| ticks > 1 ms behind schedule | {100 * s['behind_1ms_without']:.2f} % | {100 * s['behind_1ms_with']:.2f} % |",
        f"| tick rate | {s['tick_rate_without']:.1f} Hz | {s['tick_rate_with']:.1f} Hz |",
        f"| sim process CPU | {s['sim_cpu_without']:.0f} % | {s['sim_cpu_with']:.0f} % |",
        f"| tick thread's cost of the view (one `on_tick` hand-over) | | {s['hand_over_us']:.2f} µs |",
        "",
        f"Late ticks with the view minus without, per pair (median): "
        f"**{100 * s['late_share_increase']:+.2f} percentage points**.",
        "",
        "| channel | rate (Hz) | latency p50 (ms) | p99 (ms) | bytes |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for t, c in r["channels"].items():
        lines.append(f"| `{t}` | {c['rate_hz']:.1f} | {c['latency_ms_p50']:.2f} | {c['latency_ms_p99']:.2f} | "
                     f"{c['bytes_mean']:.0f} |")
    lines += ["", "Latency: the client's receive time minus the instant the robot handed the state over "
                  "(the message's log time), i.e. the age of what Foxglove shows."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(json.dumps(run()["summary"], indent=1))
