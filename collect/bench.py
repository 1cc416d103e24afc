"""Recording benchmark (part of ``make bench``): speed as a multiple of real time in DIRECT mode.

For a LASA shape and the massage task it records a few demonstrations (physics 1 kHz, samples
100 Hz, teaching controller 250 Hz) and reports recorded seconds per wall-clock second (and per CPU
second: the machine may be shared), file size per recorded minute, and how fast the file reads back.
It also checks the one approximation of the recorder — the controller at 250 Hz instead of 1 kHz —
by recording the same demo both ways and reporting the largest end-effector deviation.

    python -m collect.bench [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from collect.export import read_recording_demos
from collect.info import info
from collect.reader import read_recording
from collect.record import record

CASES = (("lasa:Angle", 3), ("massage", 2))


def _case(task: str, demos: int, out: Path) -> dict:
    cpu0 = time.process_time()
    s = record(task, demos, out, seed=0, progress=False)
    cpu = time.process_time() - cpu0
    t0 = time.perf_counter()
    read_recording(out)
    read_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    info(out)
    read_recording_demos(out)
    return {
        "task": task, "demos": demos, "recorded_s": s.sim_time_s, "wall_s": s.wall_time_s, "cpu_s": cpu,
        "realtime_factor": s.realtime_factor, "realtime_factor_cpu": s.sim_time_s / cpu if cpu > 0 else None,
        "setup_s": s.setup_s, "realtime_factor_after_setup": s.recording_factor,
        "messages": s.messages, "size_bytes": s.size_bytes,
        "mb_per_recorded_minute": s.size_bytes / 1e6 / s.sim_time_s * 60.0,
        "read_s": read_s, "read_x_realtime": s.sim_time_s / read_s if read_s > 0 else None,
        "info_and_export_s": time.perf_counter() - t0,
    }


def _control_rate_fidelity(tmp: Path) -> dict:
    """Largest EE deviation of one demo recorded with the 250 Hz controller vs the 1 kHz one."""
    paths, speed = {}, {}
    for rate in (1000.0, 250.0):
        paths[rate] = tmp / f"fidelity{int(rate)}.mcap"
        cpu0 = time.process_time()
        s = record("lasa:Angle", 1, paths[rate], seed=1, control_rate=rate, progress=False)
        speed[rate] = {"realtime_factor_after_setup": s.recording_factor,
                       "realtime_factor_cpu": s.sim_time_s / (time.process_time() - cpu0)}
    a, b = (read_recording(paths[r]).episodes[0].ee_position for r in (1000.0, 250.0))
    n = min(len(a), len(b))
    return {"task": "lasa:Angle", "max_deviation_mm": float(1000 * np.abs(a[:n] - b[:n]).max()),
            "samples": n, "control_1000_hz": speed[1000.0], "control_250_hz": speed[250.0]}


def run(out_dir: str | Path = "bench/results") -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cases = [_case(task, n, tmp / f"{task.replace(':', '_')}.mcap") for task, n in CASES]
        fidelity = _control_rate_fidelity(tmp)
    result = {
        "suite": "collect", "settings": {"physics_hz": 1000, "sample_hz": 100, "control_hz": 250, "tf_hz": 25,
                                         "mode": "DIRECT"},
        "cases": cases, "control_rate_fidelity": fidelity,
        "machine": {"cpus": os.cpu_count(), "load_avg_1min_before": load0, "python": platform.python_version()},
        "target": {"realtime_factor_min": 10.0},
    }
    (out_dir / "collect.json").write_text(json.dumps(result, indent=2))
    (out_dir / "collect.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    rows = ["| task | demos | recorded s | wall s (set-up) | × real time (wall) | × after set-up | × real time (CPU) "
            "| MB | MB / recorded min | read × real time |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c in r["cases"]:
        rows.append(f"| {c['task']} | {c['demos']} | {c['recorded_s']:.1f} | {c['wall_s']:.1f} ({c['setup_s']:.1f}) | "
                    f"{c['realtime_factor']:.1f} | {c['realtime_factor_after_setup']:.1f} | "
                    f"{c['realtime_factor_cpu']:.1f} | {c['size_bytes'] / 1e6:.2f} | "
                    f"{c['mb_per_recorded_minute']:.2f} | {c['read_x_realtime']:.0f} |")
    f = r["control_rate_fidelity"]
    load = r["machine"]["load_avg_1min_before"]
    return ("### Kinesthetic recording speed (DIRECT mode)\n\n" + "\n".join(rows) +
            f"\n\nPhysics 1 kHz, samples 100 Hz (/tf 25 Hz), teaching controller 250 Hz: its largest "
            f"end-effector deviation from a 1 kHz controller on one {f['task']} demo is "
            f"{f['max_deviation_mm']:.2f} mm, for {f['control_250_hz']['realtime_factor_cpu']:.1f}× instead of "
            f"{f['control_1000_hz']['realtime_factor_cpu']:.1f}× real time (CPU). "
            f"Target ≥ 10× real time. Wall-clock figures depend on the "
            f"machine's load (1-min load average {load:.1f} on {r['machine']['cpus']} CPUs at the start); "
            f"the CPU-time figure is what one free core gives.\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m collect.bench", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/results")
    a = p.parse_args(argv)
    r = run(a.out)
    print(markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
