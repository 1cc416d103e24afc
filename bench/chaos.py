"""``make chaos`` (``python -m bench.chaos``): the fault-injection suite of the reliability issue.

Every scenario runs a live loop of separate processes as a user deploys them — ``serve router``,
``sim run`` (real time, 1 kHz, streaming its tick log), ``serve start`` and, where it matters,
``collect record --from-zenoh`` — all in client mode through the router, on loopback. A fault is
injected at a known wall-clock time (``time.perf_counter`` is CLOCK_MONOTONIC: the same clock as the
tick log's ``wall`` column in every process) and measured from the robot's own tick log, the policy's
``info`` and each process's RSS (``/proc/PID/status``):

- **hostile payloads** (the corpus of :mod:`bench.hostile`) flooded on ``panda/state``,
  ``panda/cmd/ee_velocity``, ``panda/episode`` and ``panda/policy/model``: processes alive, commands
  per second in the second after the flood, RSS 30 s after against before;
- **model puts** naming devices, a FIFO, a sparse 1 GB file, a directory, a symlink loop, a model
  failing ``learn check``: time to refusal, ``info`` latency throughout, policy RSS, the old model serving;
- **authority**: a foreign publisher at 10 m/s (arm speed against the robot's limit), the same with
  ``--accept-source`` (displacement), and under the access-control example an anonymous session and a
  viewer (commands reaching the robot);
- **large payloads** (1–10 MB at ~80/s): the share of ticks held during the flood, RSS after;
- **process faults**: the policy, the router, the sim and the recorder killed (SIGKILL) and
  restarted: hold time, recovery time, data lost;
- **soak**: minutes of real time with and without ``--tick-log``: RSS growth of sim and policy.

Results: ``bench/results/chaos.json`` and ``chaos.md``. Nothing here asserts; the figures are read.
"""

from __future__ import annotations

import argparse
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
from typing import Any

import numpy as np

ROBOT = "panda"
TARGET = np.array([0.5, 0.0, 0.3])
START = TARGET + np.array([0.06, -0.06, 0.03])
POLICY_SOURCE = "chaos-policy"
LIMIT = 0.25                   # m/s: the robot's default speed limit (sim.bus.limits)
CONFIG = Path(__file__).resolve().parent.parent / "config" / "access-control"


# ---------------------------------------------------------------- processes
def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


@dataclass
class Proc:
    name: str
    argv: list[str]
    log: Path
    p: subprocess.Popen | None = None
    starts: int = 0

    def start(self) -> "Proc":
        self.starts += 1
        from serve.bench import python_process

        with open(self.log.with_suffix(f".{self.starts}.log"), "w") as out:
            self.p = python_process(*self.argv, stdout=out, stderr=subprocess.STDOUT)
        return self

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p is not None and self.p.poll() is None

    def kill(self) -> None:
        if self.alive():
            self.p.kill()
            self.p.wait(timeout=30)

    def stop(self, timeout: float = 30.0) -> int | None:
        if self.alive():
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=30)
        return None if self.p is None else self.p.returncode

    def output(self) -> str:
        return self.log.with_suffix(f".{self.starts}.log").read_text() if self.starts else ""


@dataclass
class Loop:
    """Router, policy, sim (and optionally a recorder) on one loopback port; the bench's own session."""

    tmp: Path
    model: Path
    duration: float
    port: int = 0
    sim_args: tuple[str, ...] = ()
    policy_args: tuple[str, ...] = ()
    recorder: bool = False
    tick_log: bool = True
    procs: dict[str, Proc] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from sim.bus.transport import free_port

        self.port = self.port or free_port()
        ep = ["--mode", "client", "--connect", self.endpoint]
        self.log_path = self.tmp / f"ticks-{self.port}.bin"
        log = ["--tick-log", str(self.log_path)] if self.tick_log else []
        self.procs["router"] = Proc("router", ["-m", "serve.cli", "router", "--listen", self.endpoint],
                                    self.tmp / f"router-{self.port}")
        self.procs["policy"] = Proc("policy", ["-m", "serve.cli", "start", "--model", str(self.model), "--source",
                                               POLICY_SOURCE, *self.policy_args, *ep], self.tmp / f"policy-{self.port}")
        self.procs["sim"] = Proc("sim", ["-m", "sim.cli", "run", "--duration", str(self.duration), "--start",
                                         ",".join(map(str, START)), *log, *self.sim_args, *ep],
                                 self.tmp / f"sim-{self.port}")
        if self.recorder:
            self.mcap = self.tmp / f"live-{self.port}.mcap"
            self.procs["recorder"] = Proc("recorder", ["-m", "collect.cli", "record", "--from-zenoh", f"{ROBOT}/**",
                                                       "-o", str(self.mcap), *ep], self.tmp / f"recorder-{self.port}")

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def session(self, **kw):
        from sim.bus.transport import ZenohOptions, open_session

        return open_session(ZenohOptions(mode="client", connect=[self.endpoint], **kw))

    def __enter__(self) -> "Loop":
        self.procs["router"].start()
        time.sleep(0.8)
        self.procs["policy"].start()
        if self.recorder:
            self.procs["recorder"].start()
        from serve.policy import wait_for_policy

        with self.session() as s:
            wait_for_policy(s, ROBOT, 120)
        self.procs["sim"].start()
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        for name in ("sim", "recorder", "policy", "router"):
            if name in self.procs:
                self.procs[name].stop()

    def wait_sim(self, timeout: float | None = None) -> dict:
        sim = self.procs["sim"].p
        sim.wait(timeout=timeout if timeout is not None else self.duration + 120)
        lines = [ln for ln in self.procs["sim"].output().splitlines() if ln.startswith("{")]
        return json.loads(lines[-1]) if lines else {}

    def rss(self) -> dict[str, float]:
        return {n: rss_mb(p.pid) for n, p in self.procs.items() if p.alive()}

    def alive(self) -> dict[str, bool]:
        return {n: p.alive() for n, p in self.procs.items() if p.starts}


class CommandRate:
    """Counts the policy's commands arriving at the bench's session, per wall-clock second."""

    def __init__(self, session):
        self.times: list[float] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(f"{ROBOT}/cmd/ee_velocity", self._on)

    def _on(self, sample) -> None:
        now = time.perf_counter()
        if POLICY_SOURCE.encode() in sample.payload.to_bytes()[:4096]:
            with self._lock:
                self.times.append(now)

    def between(self, a: float, b: float) -> float:
        with self._lock:
            t = np.asarray(self.times)
        return float(np.count_nonzero((t >= a) & (t < b)) / (b - a))


def ticks(log: Path):
    from sim.ticklog import read_tick_log

    return read_tick_log(log)


def held_between(d, a: float, b: float) -> float:
    w = d["wall"]
    sel = (w >= a) & (w < b)
    return float(np.mean(d["hold"][sel])) if sel.any() else float("nan")


def hold_and_recovery(d, fault: float, restart: float | None) -> dict:
    """From the tick log: time from the fault to the first held tick, from the restart to the first
    tick driven by a fresh command again, and the ticks without a fresh command in between."""
    w, hold = d["wall"], d["hold"]
    after = np.flatnonzero((w >= fault) & hold)
    out: dict[str, Any] = {"hold_after_s": float(w[after[0]] - fault) if after.size else None}
    if restart is not None:
        back = np.flatnonzero((w >= restart) & ~hold)
        out["recovery_s"] = float(w[back[0]] - restart) if back.size else None
        end = w[back[0]] if back.size else w[-1]
        out["ticks_held"] = int(np.count_nonzero(hold[(w >= fault) & (w < end)]))
        out["outage_s"] = float(end - fault)
    return out


# ---------------------------------------------------------------- scenarios
def hostile_payloads(tmp: Path, model: Path) -> dict:
    from bench.hostile import payloads
    from sim.bus.messages import EpisodeEvent, RobotState, VelocityCommand

    z = [0.0] * 9
    templates = {
        f"{ROBOT}/state": RobotState(t=1.0, seq=1, joint_names=[f"j{i}" for i in range(9)], q=z, dq=z, tau=z,
                                     ee_position=list(START), ee_orientation=[1.0, 0, 0, 0],
                                     ee_linear_velocity=[0.0] * 3, ee_angular_velocity=[0.0] * 3).to_json(),
        f"{ROBOT}/cmd/ee_velocity": VelocityCommand(t=1.0, seq=1, linear=[0.0] * 3, source="x").to_json(),
        f"{ROBOT}/episode": EpisodeEvent(t=1.0, episode=0, event="start").to_json(),
        f"{ROBOT}/policy/model": None,
    }
    import zenoh

    with Loop(tmp, model, duration=70.0, recorder=True) as loop, loop.session() as s:
        rate = CommandRate(s)
        time.sleep(15.0)                  # the bounded tables fill first: RSS is then the working set
        rss_before = loop.rss()
        t_flood = time.perf_counter()
        sent = 0
        for key, template in templates.items():
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for _, payload in payloads(template):
                pub.put(payload)
                sent += 1
            pub.undeclare()
        t_end = time.perf_counter()
        time.sleep(1.0)
        rate_after = rate.between(t_end, t_end + 1.0)
        rate_before = rate.between(t_flood - 3.0, t_flood)
        time.sleep(30.0)
        rss_after = loop.rss()
        alive = loop.alive()
        from serve.policy import query_info
        info = query_info(s, ROBOT)
        stats = loop.wait_sim()
    return {"payloads": sent, "flood_s": t_end - t_flood, "alive_after": alive,
            "commands_per_s_before": rate_before, "commands_per_s_in_1s_after": rate_after,
            "rss_mb_before": rss_before, "rss_mb_30s_after": rss_after,
            "rss_delta_mb": {k: rss_after.get(k, np.nan) - v for k, v in rss_before.items()},
            "dropped": {"policy": info["dropped"], "sim": stats.get("dropped")},
            "policy_control": info["control"], "policy_model_errors": info["model_errors"]}


def model_puts(tmp: Path, model: Path) -> dict:
    from bench.hostile import model_paths, zero_weights_model
    from serve.policy import query_info

    failing = zero_weights_model(model, tmp / "zero.lfd")
    cases = model_paths(tmp / "hostile-models", failing)
    with Loop(tmp, model, duration=70.0) as loop, loop.session() as s:
        rate = CommandRate(s)
        time.sleep(15.0)
        info_lat: list[float] = []
        stop = threading.Event()

        def poll_info() -> None:
            with loop.session() as q:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    try:
                        query_info(q, ROBOT, timeout=2.0)
                        info_lat.append(time.perf_counter() - t0)
                    except TimeoutError:
                        info_lat.append(float("inf"))
                    stop.wait(0.02)

        poller = threading.Thread(target=poll_info, daemon=True)
        poller.start()
        time.sleep(1.0)
        pid = loop.procs["policy"].pid
        rss0 = rss_mb(pid)
        rows = []
        for name, path in cases:
            before = query_info(s, ROBOT)["model_errors"]
            t0 = time.perf_counter()
            s.put(f"{ROBOT}/policy/model", path.encode())
            while time.perf_counter() - t0 < 10.0:
                info = query_info(s, ROBOT)
                if info["model_errors"] > before:
                    break
                time.sleep(0.005)
            rows.append({"case": name, "refused_s": time.perf_counter() - t0,
                         "reason": info["last_model_error"], "rss_mb": rss_mb(pid)})
        t_end = time.perf_counter()
        stop.set()
        poller.join(5)
        info = query_info(s, ROBOT)
        serving = rate.between(t_end - 2.0, t_end)
        rss1 = rss_mb(pid)
        loop.procs["sim"].kill()
    lat = np.asarray(info_lat)
    return {"cases": rows, "max_refusal_s": max(r["refused_s"] for r in rows), "policy_rss_mb_before": rss0,
            "policy_rss_mb_after": rss1, "policy_rss_delta_mb": rss1 - rss0,
            "info_latency_s": {"p50": float(np.median(lat)), "max": float(lat.max()), "n": int(lat.size)},
            "model_path_after": info["model"]["path"], "model_swaps": info["model_swaps"],
            "commands_per_s_at_end": serving}


def _speed(d) -> np.ndarray:
    x = d["position"]
    return np.linalg.norm(x[20:] - x[:-20], axis=1) / 0.02


def _intrude(session, seconds: float = 2.0, source: str = "intruder", stall: tuple[float, float] | None = None,
            linear: tuple[float, float, float] = (10.0, 0.0, 0.0)) -> tuple[float, float]:
    """Publish a well-formed 10 m/s command at ~1 kHz for ``seconds``; returns (start, end) wall times.
    ``stall`` = (every, silent): go silent for ``silent`` s every ``every`` s (the robot holds after its
    deadline, then ramps from rest again)."""
    from sim.bus.messages import VelocityCommand

    pub = session.declare_publisher(f"{ROBOT}/cmd/ee_velocity")
    t0 = time.perf_counter()
    k = 0
    while (now := time.perf_counter()) - t0 < seconds:
        if stall is None or (now - t0) % stall[0] < stall[0] - stall[1]:
            pub.put(VelocityCommand(t=0.0, seq=k, linear=list(linear), source=source).encode())
            k += 1
        time.sleep(1e-3)
    pub.undeclare()
    return t0, time.perf_counter()


def authority(tmp: Path, model: Path) -> dict:
    from sim.bus.messages import VelocityCommand
    from sim.bus.transport import TransportError, ZenohOptions, open_session

    out: dict[str, Any] = {}
    # 1) a foreign publisher at 10 m/s: alone (the policy killed), fighting the serving policy, and alone with
    #    stalls (silent 0.12 s every 0.4 s: the robot holds, then ramps from rest) along -y (within reach)
    cases = (("foreign_10m_s_alone", True, None, (10.0, 0.0, 0.0)),
             ("foreign_10m_s_with_policy", False, None, (10.0, 0.0, 0.0)),
             ("foreign_10m_s_ramps_after_stalls", True, (0.4, 0.12), (0.0, -10.0, 0.0)))
    for name, kill_policy, stall, linear in cases:
        with Loop(tmp, model, duration=12.0) as loop, loop.session() as s:
            time.sleep(5.0)
            if kill_policy:
                loop.procs["policy"].kill()
            t0, t1 = _intrude(s, 2.5 if stall else 2.0, stall=stall, linear=linear)
            stats = loop.wait_sim()
        d = ticks(loop.log_path)
        sel = (d["wall"][20:] >= t0) & (d["wall"][20:] < t1 + 0.3)
        moved = d["position"][(d["wall"] >= t0) & (d["wall"] < t1)]
        top = float(_speed(d)[sel].max())
        out[name] = {"max_speed_m_s": top, "limit_m_s": LIMIT, "ratio_to_limit": top / LIMIT,
                     "displacement_mm": float(1e3 * np.linalg.norm(moved[-1] - moved[0])), "seconds": t1 - t0,
                     "max_commanded_m_s": float(np.linalg.norm(d["velocity_cmd"], axis=1).max()),
                     "holds": stats.get("holds"), "intruder_commands_at_sim": stats["sources"].get("intruder", 0)}
    # 2) the same with --accept-source: the robot obeys the policy only
    with Loop(tmp, model, duration=12.0, sim_args=("--accept-source", POLICY_SOURCE)) as loop, loop.session() as s:
        time.sleep(5.0)
        ref = ticks_until(loop)                   # where the policy holds the arm (at its target)
        t0, t1 = _intrude(s)
        stats = loop.wait_sim()
    d = ticks(loop.log_path)
    sel = (d["wall"] >= t0) & (d["wall"] < t1 + 0.5)
    out["accept_source"] = {"displacement_mm": float(1e3 * np.abs(d["position"][sel] - ref).max()),
                            "refused_commands": stats["dropped"].get("source", 0)}
    # 3) the access-control example: anonymous sessions cannot connect; a viewer's puts are denied
    port = _free()
    router_conf = tmp / "acl-router.json5"
    router_conf.write_text((CONFIG / "router.json5").read_text()
                           .replace('"config/access-control/credentials.txt"', json.dumps(str(CONFIG / "credentials.txt")))
                           .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    ep = f"tcp/127.0.0.1:{port}"
    with open_session(ZenohOptions(mode="router", config_file=router_conf)):
        log = tmp / "acl-ticks.bin"
        sim = Proc("sim", ["-m", "sim.cli", "run", "--config", str(CONFIG / "robot.json5"), "--connect", ep,
                           "--duration", "6", "--tick-log", str(log)], tmp / "acl-sim").start()
        time.sleep(3.0)
        try:
            open_session(ZenohOptions(mode="client", connect=[ep], wait_for_router=1.0)).close()
            anonymous = "connected"
        except TransportError:
            anonymous = "refused"
        with open_session(ZenohOptions(mode=None, config_file=CONFIG / "viewer.json5", connect=[ep])) as v:
            for k in range(1000):
                v.put(f"{ROBOT}/cmd/ee_velocity",
                      VelocityCommand(t=0.0, seq=k, linear=[0.2, 0.0, 0.0], source="viewer").encode())
                time.sleep(1e-3)
        sim.p.wait(timeout=60)
        lines = [ln for ln in sim.output().splitlines() if ln.startswith("{")]
        stats = json.loads(lines[-1]) if lines else {}
    out["access_control"] = {"anonymous_session": anonymous,
                             "viewer_commands_at_sim": stats.get("sources", {}).get("viewer", 0)}
    return out


def ticks_until(loop: Loop) -> np.ndarray:
    """The arm's latest logged position (the streamed log lags by about a second)."""
    time.sleep(2.5)
    return ticks(loop.log_path)["position"][-1]


def _free() -> int:
    from sim.bus.transport import free_port

    return free_port()


def large_payloads(tmp: Path, model: Path) -> dict:
    import zenoh

    with Loop(tmp, model, duration=60.0) as loop, loop.session() as s:
        time.sleep(15.0)
        rss0 = loop.rss()
        rng = np.random.default_rng(0)
        pubs = [s.declare_publisher(k, congestion_control=zenoh.CongestionControl.DROP)
                for k in (f"{ROBOT}/state", f"{ROBOT}/cmd/ee_velocity")]
        t0 = time.perf_counter()
        sent, mb = 0, 0.0
        while time.perf_counter() - t0 < 10.0:
            n = int(rng.integers(1, 11)) * 1024 * 1024
            pubs[sent % 2].put(b'{"source": "' + b"A" * n + b'"}')
            sent += 1
            mb += n / 1e6
            time.sleep(1 / 80)
        t1 = time.perf_counter()
        rss_peak = loop.rss()
        time.sleep(30.0)
        rss1 = loop.rss()
        stats = loop.wait_sim()
    d = ticks(loop.log_path)
    return {"payloads": sent, "rate_per_s": sent / (t1 - t0), "megabytes": mb,
            "held_share_during": held_between(d, t0, t1), "held_share_before": held_between(d, t0 - 3, t0),
            "rss_mb_before": rss0, "rss_mb_end_of_flood": rss_peak, "rss_mb_30s_after": rss1,
            "sim_dropped": stats.get("dropped")}


def process_faults(tmp: Path, model: Path) -> dict:
    from serve.policy import query_info, wait_for_policy

    out: dict[str, Any] = {}
    # the policy killed and restarted
    with Loop(tmp, model, duration=25.0) as loop, loop.session() as s:
        time.sleep(6.0)
        t_kill = time.perf_counter()
        loop.procs["policy"].kill()
        time.sleep(2.0)
        t_restart = time.perf_counter()
        loop.procs["policy"].start()
        wait_for_policy(s, ROBOT, 60)
        t_ready = time.perf_counter()            # the new process answers info: start-up is over
        loop.wait_sim()
    out["policy_killed"] = {**hold_and_recovery(ticks(loop.log_path), t_kill, t_restart), "down_s": t_restart - t_kill,
                            "start_up_s": t_ready - t_restart}
    # the router killed and restarted (every link goes through it)
    with Loop(tmp, model, duration=25.0) as loop:
        time.sleep(6.0)
        t_kill = time.perf_counter()
        loop.procs["router"].kill()
        time.sleep(2.0)
        t_restart = time.perf_counter()
        loop.procs["router"].start()
        loop.wait_sim()
    out["router_killed"] = {**hold_and_recovery(ticks(loop.log_path), t_kill, t_restart), "down_s": t_restart - t_kill}
    # the sim killed and restarted: the policy's watchdog commands zero, then answers the new robot
    with Loop(tmp, model, duration=60.0) as loop, loop.session() as s:
        time.sleep(6.0)
        trips0 = query_info(s, ROBOT)["watchdog_trips"]
        t_kill = time.perf_counter()
        loop.procs["sim"].kill()
        time.sleep(2.0)
        info = query_info(s, ROBOT)
        t_restart = time.perf_counter()
        loop.procs["sim"].start()
        t_back = None
        while time.perf_counter() - t_restart < 60.0:
            if query_info(s, ROBOT)["states"] > info["states"]:
                t_back = time.perf_counter()       # the policy answers states again
                break
            time.sleep(0.01)
        loop.procs["sim"].kill()
    out["sim_killed"] = {"watchdog_trips": info["watchdog_trips"] - trips0,
                         "zero_commands_while_down": info["zero_commands"],
                         "policy_alive": loop.procs["policy"].alive(),
                         "answers_again_after_restart_s": None if t_back is None else t_back - t_restart,
                         "note": "includes the new sim process's start-up (Python, PyBullet)"}
    # the recorder killed: what `collect repair` salvages, and what it loses
    with Loop(tmp, model, duration=30.0, recorder=True) as loop:
        time.sleep(10.0)
        t_kill = time.perf_counter()
        loop.procs["recorder"].kill()
        loop.wait_sim()
    from collect.repair import repair

    report = repair(loop.mcap, tmp / "salvaged.mcap")
    d = ticks(loop.log_path)
    lost = None
    if report.last_good_time is not None:      # the wall time of the last salvaged state, from the tick log
        i = min(int(np.searchsorted(d["t"], report.last_good_time)), len(d["t"]) - 1)
        lost = float(t_kill - d["wall"][i])
    out["recorder_killed"] = {"salvaged_states": report.topics.get(f"/{ROBOT}/state", 0),
                              "last_good_time_s": report.last_good_time, "closed_episode": report.closed,
                              "lost_s": lost}
    return out


def soak(tmp: Path, model: Path, minutes: float, tick_log: bool) -> dict:
    warm = 60.0           # the bounded tables (latency windows, rings) fill in the first minute
    with Loop(tmp, model, duration=warm + 60.0 * minutes + 5, tick_log=tick_log) as loop:
        time.sleep(warm)
        rss0 = loop.rss()
        samples = []
        t_end = time.perf_counter() + 60.0 * minutes
        while time.perf_counter() < t_end:
            time.sleep(30.0)
            samples.append(loop.rss())
        rss1 = loop.rss()
        loop.procs["sim"].stop()
    return {"minutes": minutes, "tick_log": tick_log, "rss_mb_start": rss0, "rss_mb_end": rss1,
            "growth_mb": {k: rss1.get(k, np.nan) - v for k, v in rss0.items()},
            "growth_mb_per_10_min": {k: (rss1.get(k, np.nan) - v) * 10.0 / minutes for k, v in rss0.items()},
            "samples": samples}


# ---------------------------------------------------------------- the suite
def run(out_dir: str | Path = "bench/results", soak_minutes: float = 10.0, only: list[str] | None = None) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              "cpus": os.cpu_count(), "topology": "clients through a serve router, loopback"}
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        from serve.bench import bench_model
        model, _ = bench_model(tmp)
        scenarios = [("hostile_payloads", hostile_payloads), ("model_puts", model_puts), ("authority", authority),
                     ("large_payloads", large_payloads), ("process_faults", process_faults)]
        for name, fn in scenarios:
            if only and name not in only:
                continue
            print(f"chaos: {name} ...", file=sys.stderr, flush=True)
            t0 = time.monotonic()
            (tmp / name).mkdir()
            result[name] = fn(tmp / name, model)
            result[name]["seconds"] = time.monotonic() - t0
        if soak_minutes > 0 and (not only or "soak" in only):
            for with_log in (False, True):
                print(f"chaos: soak {soak_minutes:g} min, tick log {'on' if with_log else 'off'} ...",
                      file=sys.stderr, flush=True)
                d = tmp / f"soak-{with_log}"
                d.mkdir()
                result[f"soak_tick_log_{'on' if with_log else 'off'}"] = soak(d, model, soak_minutes, with_log)
    result["load_avg_at_end"] = list(os.getloadavg())
    (out_dir / "chaos.json").write_text(json.dumps(result, indent=2, default=_json))
    (out_dir / "chaos.md").write_text(markdown(result))
    return result


def _json(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _f(x: Any, spec: str = ".2f") -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def markdown(r: dict) -> str:
    """The tables of ``chaos.md`` (every figure is also in ``chaos.json``)."""
    out = [f"# chaos: fault injection ({r['topology']}; {r['cpus']} CPUs, load average at the end "
           f"{r['load_avg_at_end'][0]:.1f})", ""]
    if "hostile_payloads" in r:
        h = r["hostile_payloads"]
        out += ["## Hostile payloads on state, command, episode and model keys", "",
                f"{h['payloads']} payloads in {h['flood_s']:.1f} s. Processes alive after: "
                f"{', '.join(k for k, v in h['alive_after'].items() if v)}"
                f"{'' if all(h['alive_after'].values()) else ' (NOT all)'}. Commands/s before "
                f"{h['commands_per_s_before']:.0f}, in the second after the flood {h['commands_per_s_in_1s_after']:.0f}.",
                "", "| process | RSS before (MB) | 30 s after (MB) | delta (MB) |", "|---|---:|---:|---:|"]
        out += [f"| {k} | {v:.0f} | {h['rss_mb_30s_after'].get(k, float('nan')):.0f} | {h['rss_delta_mb'][k]:+.1f} |"
                for k, v in h["rss_mb_before"].items()]
        out += ["", f"Dropped and counted: policy {h['dropped']['policy']}, sim {h['dropped']['sim']}; "
                f"policy control loop {h['policy_control']}.", ""]
    if "model_puts" in r:
        m = r["model_puts"]
        out += ["## Hostile model puts", "", "| put naming | refused after (ms) | reason |", "|---|---:|---|"]
        out += [f"| {c['case']} | {1e3 * c['refused_s']:.0f} | {c['reason'][:90]} |" for c in m["cases"]]
        out += ["", f"Policy RSS {m['policy_rss_mb_before']:.0f} -> {m['policy_rss_mb_after']:.0f} MB "
                f"({m['policy_rss_delta_mb']:+.1f}); info answered {m['info_latency_s']['n']} times, median "
                f"{1e3 * m['info_latency_s']['p50']:.1f} ms, max {1e3 * m['info_latency_s']['max']:.1f} ms; "
                f"model swaps {m['model_swaps']} (still serving {Path(m['model_path_after']).name}, "
                f"{m['commands_per_s_at_end']:.0f} commands/s at the end).", ""]
    if "authority" in r:
        a = r["authority"]
        out += ["## Command authority", "", "| case | figure |", "|---|---|"]
        for k in ("foreign_10m_s_alone", "foreign_10m_s_with_policy", "foreign_10m_s_ramps_after_stalls"):
            if k in a:
                f = a[k]
                ratio = f.get("ratio_to_limit", f["max_speed_m_s"] / f["limit_m_s"])
                holds = f", {f['holds']} holds" if f.get("holds") is not None and "stalls" in k else ""
                out.append(f"| {k.replace('_', ' ')} | arm speed max {f['max_speed_m_s']:.3f} m/s = {ratio:.3f} x the "
                           f"limit {f['limit_m_s']} (goal <= 1.02), moved {f['displacement_mm']:.0f} mm in "
                           f"{f['seconds']:.1f} s{holds} |")
        out.append(f"| foreign 10 m/s, `--accept-source` | moved {a['accept_source']['displacement_mm']:.2f} mm; "
                   f"{a['accept_source']['refused_commands']} commands refused |")
        ac = a["access_control"]
        out += [f"| access-control example | anonymous session {ac['anonymous_session']}; viewer commands reaching "
                f"the robot: {ac['viewer_commands_at_sim']} |", ""]
    if "large_payloads" in r:
        g = r["large_payloads"]
        out += ["## Large payloads (1-10 MB)", "",
                f"{g['payloads']} payloads ({g['megabytes']:.0f} MB, {g['rate_per_s']:.0f}/s) for 10 s: ticks held "
                f"{100 * g['held_share_during']:.2f} % during (before: {100 * g['held_share_before']:.2f} %).", "",
                "| process | RSS before (MB) | end of flood | 30 s after |", "|---|---:|---:|---:|"]
        out += [f"| {k} | {v:.0f} | {g['rss_mb_end_of_flood'].get(k, float('nan')):.0f} | "
                f"{g['rss_mb_30s_after'].get(k, float('nan')):.0f} |" for k, v in g["rss_mb_before"].items()]
        out.append("")
    if "process_faults" in r:
        p = r["process_faults"]
        out += ["## Process faults (SIGKILL, restart after 2 s)", "",
                "| killed | robot holds after (ms) | recovery after restart (s) | ticks without a fresh command | notes |",
                "|---|---:|---:|---:|---|"]
        for k in ("policy_killed", "router_killed"):
            f = p[k]
            note = f"new process start-up {f['start_up_s']:.1f} s" if "start_up_s" in f else ""
            out.append(f"| {k.split('_')[0]} | {_f(1e3 * f['hold_after_s'] if f['hold_after_s'] is not None else None, '.0f')} "
                       f"| {_f(f.get('recovery_s'))} | {f.get('ticks_held')} | {note} |")
        sk = p["sim_killed"]
        out.append(f"| sim | – | {_f(sk['answers_again_after_restart_s'])} | – | watchdog trips "
                   f"{sk['watchdog_trips']}, zero commands {sk['zero_commands_while_down']}, policy alive "
                   f"{sk['policy_alive']} ({sk['note']}) |")
        rk = p["recorder_killed"]
        out += [f"| recorder | – | – | – | `collect repair` salvaged {rk['salvaged_states']} states up to "
                f"t={_f(rk['last_good_time_s'])} s; lost the last {_f(rk['lost_s'])} s; open episode closed as "
                f"aborted: {rk['closed_episode']} |", ""]
    soaks = [k for k in r if k.startswith("soak_")]
    if soaks:
        out += ["## Soak (real time)", "", "| run | minutes | sim RSS growth (MB / 10 min) | policy | router |",
                "|---|---:|---:|---:|---:|"]
        for k in soaks:
            g = r[k]["growth_mb_per_10_min"]
            out.append(f"| {k.replace('_', ' ')} | {r[k]['minutes']:g} | {g.get('sim', float('nan')):+.2f} | "
                       f"{g.get('policy', float('nan')):+.2f} | {g.get('router', float('nan')):+.2f} |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.chaos", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/results")
    p.add_argument("--soak-minutes", type=float, default=10.0)
    p.add_argument("--only", nargs="+", help="run only these scenarios")
    a = p.parse_args(argv)
    run(a.out, a.soak_minutes, a.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
