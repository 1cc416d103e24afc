"""``cameras`` benchmark: what two cameras cost the robot's 1 kHz tick, and what they deliver.

One run, in alternating pairs (``pairs`` times): the closed loop ``sim run`` + ``serve start`` at 1 kHz over
zenoh (loopback), once without cameras and once with ``--camera scene:320x240@15 --camera wrist:320x240@15``
(the camera process renders and encodes; the robot's process only hands joint angles over and publishes
the payloads). Per part, over the same window (after ``warmup``):

- **late ticks**: ticks whose state's answer came after the next tick began (or never), from the tick log;
- **ticks > 1 ms behind schedule** and the tick rate;
- **tick thread CPU**: the ``sim run`` main thread's own CPU time (``/proc/PID/task/PID/stat``, utime +
  stime) per second of wall time — the tick loop and what runs in its thread (faces' ``on_tick``);
- **sim process CPU** (every thread: zenoh, faces) and **camera process CPU** (the spawned renderer);
- with cameras: images per second achieved per camera, JPEG bytes per second, render ms per frame (the
  camera face's own count, ``sim run``'s summary).

Medians over the pairs; the late-tick difference (cameras − none) is taken within each pair.
Results: ``cameras.json`` and ``cameras.md``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Settings:
    duration: float = 20.0       # s of robot time per part
    warmup: float = 2.0          # s excluded at the start
    pairs: int = 3
    cameras: tuple[str, ...] = field(default=("scene:320x240@15", "wrist:320x240@15"))


def _cpu_s(stat_path: str) -> float | None:
    """utime + stime (s) from a /proc stat file; None once the process is gone."""
    try:
        with open(stat_path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK     # fields 14 and 15 of stat(5), after "pid (comm)"


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


class _CpuSampler:
    """Samples (monotonic time, tick-thread CPU, process CPU, children CPU) of a process every 0.25 s."""

    def __init__(self, pid: int):
        self.pid, self.rows = pid, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        kids: list[int] = []
        while not self._stop.wait(0.25):
            tick = _cpu_s(f"/proc/{self.pid}/task/{self.pid}/stat")
            proc = _cpu_s(f"/proc/{self.pid}/stat")
            if tick is None or proc is None:
                return
            kids = kids or _children(self.pid)
            child = sum(c for c in (_cpu_s(f"/proc/{k}/stat") for k in kids) if c is not None)
            self.rows.append((time.monotonic(), tick, proc, child))

    def stop(self) -> np.ndarray:
        self._stop.set()
        self._thread.join(2)
        return np.array(self.rows)

    @staticmethod
    def rate(rows: np.ndarray, t0: float, t1: float, column: int) -> float:
        """CPU seconds per wall second of ``column`` between t0 and t1 (interpolated)."""
        a, b = (np.interp(t, rows[:, 0], rows[:, column]) for t in (t0, t1))
        return float((b - a) / (t1 - t0))


def _part(model: Path, cameras: tuple[str, ...], s: Settings, tmp: Path, k: int) -> dict:
    from bench.foxglove import loop_figures
    from serve.bench import python_process, sim_stats
    from serve.policy import wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.ticklog import read_tick_log

    port, robot, log = free_port(), "cambench", tmp / f"ticks{k}.bin"
    policy = python_process("-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                            "--listen", f"tcp/127.0.0.1:{port}", stderr=subprocess.DEVNULL)
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            wait_for_policy(session, robot, 30)
        args = ["-m", "sim.cli", "run", "--robot", robot, "--duration", str(s.duration + s.warmup),
                "--start", "0.55,0.05,0.33", "--tick-log", str(log), "--connect", f"tcp/127.0.0.1:{port}"]
        for c in cameras:
            args += ["--camera", c]
        sim = python_process(*args, stderr=subprocess.PIPE)
        sampler = _CpuSampler(sim.pid)
        _, err = sim.communicate(timeout=s.duration * 5 + 180)
        rows = sampler.stop()
    finally:
        policy.send_signal(signal.SIGINT)
        policy.wait(timeout=30)
    stats = sim_stats(sim, err)
    d = read_tick_log(log)
    loop = loop_figures(d, int(s.warmup * 1000))
    wall = d["wall"]
    t0, t1 = loop["wall_start"], min(loop["wall_end"], float(rows[-1, 0]))   # perf_counter: CLOCK_MONOTONIC, ours
    return {"cameras": list(cameras), **loop, "node_late": stats.get("late"),
            "tick_thread_cpu_percent": 100 * _CpuSampler.rate(rows, t0, t1, 1),
            "tick_thread_cpu_us_per_tick": 1e6 * _CpuSampler.rate(rows, t0, t1, 1) * (t1 - t0)
                                           / max(1, int(np.sum((wall >= t0) & (wall <= t1)))),
            "sim_cpu_percent": 100 * _CpuSampler.rate(rows, t0, t1, 2),
            "camera_process_cpu_percent": 100 * _CpuSampler.rate(rows, t0, t1, 3),
            "camera_stats": stats.get("cameras", {})}


def run(out_dir: str | Path = "bench/results", settings: Settings = Settings()) -> dict:
    from serve.bench import bench_model

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        model, _ = bench_model(tmp)
        for i in range(settings.pairs):
            for cams in ((), settings.cameras):
                print(f"cameras bench: pair {i + 1}/{settings.pairs}, {'with ' + ' '.join(cams) if cams else 'no cameras'}"
                      f" ({settings.duration:g} s at 1 kHz) ...", file=sys.stderr)
                parts.append(_part(model, cams, settings, tmp, len(parts)))
    off = [p for p in parts if not p["cameras"]]
    on = [p for p in parts if p["cameras"]]
    med = lambda ps, k: float(np.median([p[k] for p in ps]))   # noqa: E731
    names = [c.split(":")[0] for c in settings.cameras]
    per_camera = {n: {k: float(np.median([p["camera_stats"][n][k] for p in on if p["camera_stats"][n][k] is not None]))
                      for k in ("asked_hz", "rate_hz", "jpeg_bytes_per_s", "render_ms_p50", "skipped")}
                  for n in names}
    summary = {k + suffix: med(ps, k) for k in ("late_share", "behind_1ms_share", "tick_rate_hz",
                                               "tick_thread_cpu_percent", "tick_thread_cpu_us_per_tick",
                                               "sim_cpu_percent",
                                               "camera_process_cpu_percent")
               for suffix, ps in (("_off", off), ("_on", on))}
    summary["late_share_increase"] = float(np.median([b["late_share"] - a["late_share"] for a, b in zip(off, on)]))
    summary["tick_cpu_increase"] = float(np.median([b["tick_thread_cpu_percent"] - a["tick_thread_cpu_percent"]
                                                    for a, b in zip(off, on)]))
    summary["tick_us_ratio"] = float(np.median([b["tick_thread_cpu_us_per_tick"] / a["tick_thread_cpu_us_per_tick"]
                                                for a, b in zip(off, on)]))
    result = {"settings": {**vars(settings), "cameras": list(settings.cameras)}, "summary": summary,
              "per_camera": per_camera, "parts": parts, "load_avg": list(os.getloadavg()),
              "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (out_dir / "cameras.json").write_text(json.dumps(result, indent=1))
    (out_dir / "cameras.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    s, st = r["summary"], r["settings"]
    row = lambda label, k, fmt: f"| {label} | {fmt(s[k + '_off'])} | {fmt(s[k + '_on'])} |"   # noqa: E731
    pct = lambda v: f"{100 * v:.2f} %"   # noqa: E731
    lines = [
        "# cameras bench: two cameras while the robot runs at 1 kHz (closed loop with `serve start`)",
        "",
        f"{st['pairs']} alternating pairs of {st['duration']:g} s (no cameras / `--camera "
        f"{' --camera '.join(st['cameras'])}`), medians; load average at the end {r['load_avg'][0]:.1f} on 2 cores "
        f"({r['time']}).",
        "",
        "| | no cameras | two cameras |",
        "| --- | ---: | ---: |",
        row("late ticks (answer missed its tick)", "late_share", pct),
        row("ticks > 1 ms behind schedule", "behind_1ms_share", pct),
        row("tick rate", "tick_rate_hz", lambda v: f"{v:.1f} Hz"),
        row("tick thread CPU (the sim's main thread)", "tick_thread_cpu_percent", lambda v: f"{v:.1f} %"),
        row("tick thread CPU per tick", "tick_thread_cpu_us_per_tick", lambda v: f"{v:.0f} µs"),
        row("sim process CPU (all its threads)", "sim_cpu_percent", lambda v: f"{v:.1f} %"),
        row("camera process CPU (renderer, JPEG)", "camera_process_cpu_percent", lambda v: f"{v:.1f} %"),
        "",
        f"Within each pair, cameras minus none (median): late ticks **{100 * s['late_share_increase']:+.2f} "
        f"percentage points**, tick thread CPU {s['tick_cpu_increase']:+.1f} points, CPU per tick x{s['tick_us_ratio']:.2f}.",
        "",
        "| camera | asked | achieved | JPEG bytes/s | render ms/frame (camera process CPU) | frames skipped |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for n, c in r["per_camera"].items():
        lines.append(f"| `{n}` | {c['asked_hz']:g} Hz | {c['rate_hz']:.1f} Hz | {c['jpeg_bytes_per_s'] / 1e3:.1f} kB/s | "
                     f"{c['render_ms_p50']:.1f} | {c['skipped']:.0f} |")
    lines += ["", "The camera process renders both cameras in turn (PyBullet's TinyRenderer, one core, in the idle scheduling class; the table and floor painted): "
                  "what it cannot keep up with is skipped, never queued; the tick thread only hands joint angles "
                  "over (one tuple assignment per tick)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(json.dumps(run()["summary"], indent=1))
