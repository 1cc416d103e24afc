"""``serve bench``: the closed loop at 1 kHz against the floor of this machine, in one run.

1. **floor** — a bare zenoh ping-pong between two processes at the same rate with messages of the
   same sizes (ping = a ``RobotState``, pong = a ``VelocityCommand``). The echo side hands samples
   from the callback to a worker thread exactly as the policy does (DESIGN §5), so the difference
   between the two measurements is the policy's own work (decode, model, limits, encode).
2. **loop** — ``sim run`` (real time, 1 kHz) and ``serve start`` as separate processes; the robot
   measures, per tick, state published -> command answering it received.

Each in two topologies: **peer** (the two processes linked directly) and **router** (both in client
mode, a ``serve router`` process in between — how nodes on several hosts meet). Then, peer to peer:

3. **the robot's ROS 2 face on the JSON loop** — the 1 kHz JSON loop in alternating runs with
   ``sim run --ros2`` off and on (topics at 100 Hz, to a subscriber in this process): what the face
   costs the loop, as the median over the pairs of the added share of late ticks;
4. **ROS 2 loop** — ``sim run --ros2`` + ``serve start --ros2`` (PoseStamped in, TwistStamped out on
   rmw_zenoh's keys) with the ROS 2 topics at 100 Hz and at 1 kHz: latency of the answered states, as the
   robot measures it (state handed to the face -> its TwistStamped back in the robot as a command).

All: p50 / p99 / max of that latency, the share of ticks whose answer came too late (after the next
tick began), lost answers, and the CPU share of each process. The first ``warmup`` seconds are
excluded. Results: ``<out>/serve.json`` and ``<out>/serve.md``. Nothing here asserts a speed.

    python -m serve.bench echo --listen EP          (role used by run())
    python -m serve.bench ping --connect EP ...     (role used by run())
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PING_KEY, PONG_KEY = "bench/ping", "bench/pong"
TOPOLOGIES = ("peer", "router")
FACE_ROUNDS = 3          # alternating ROS 2 face off / on runs
GOALS = {   # per topology: median loop latency, median the policy adds to the floor, share of late ticks
    "peer": {"median_ms": 0.5, "added_median_ms": 0.2, "late_share": None},
    "router": {"median_ms": None, "added_median_ms": 0.1, "late_share": 0.05},
}


@dataclass(frozen=True)
class BenchSettings:
    duration: float = 30.0      # s measured, per part
    rate: float = 1000.0        # Hz
    warmup: float = 2.0         # s excluded at the start
    model: Path | None = None   # default: a small reach model trained here in a few seconds
    topologies: tuple[str, ...] = TOPOLOGIES


def _message_sizes() -> tuple[int, int]:
    """Byte sizes of a real state (7 joints) and of a command."""
    from sim.bus.messages import RobotState, VelocityCommand

    rng = np.random.default_rng(0)
    r = lambda n: rng.normal(size=n).tolist()  # noqa: E731
    s = RobotState(t=12.345, seq=12345, joint_names=[f"panda_joint{i}" for i in range(1, 8)], q=r(7), dq=r(7),
                   tau=r(7), ee_position=r(3), ee_orientation=r(4), ee_linear_velocity=r(3),
                   ee_angular_velocity=r(3))
    c = VelocityCommand(t=12.345, seq=12345, linear=r(3), source="serve.policy/0123456789abcdef0123456789abcdef")
    return len(s.encode()), len(c.encode())


def percentiles_ms(lat_s: np.ndarray) -> dict:
    ok = lat_s[np.isfinite(lat_s)] * 1e3
    if ok.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(ok, 50)), "p99": float(np.percentile(ok, 99)),
            "max": float(ok.max()), "over_2ms_share": float(np.mean(ok > 2.0)), "n": int(ok.size)}


# ---------------------------------------------------------------- roles (separate processes)
def _echo(args: argparse.Namespace) -> None:
    from sim.bus.transport import ZenohOptions, open_session

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    pad = b"x" * args.reply_size
    opts = (ZenohOptions(listen=[args.listen]) if args.mode == "peer" else
            ZenohOptions(mode="client", connect=[args.connect]))
    with open_session(opts) as s:
        pub = s.declare_publisher(PONG_KEY, express=True)
        sub = s.declare_subscriber(PING_KEY, lambda smp: inbox.put(smp.payload.to_bytes()))

        def work() -> None:
            while (p := inbox.get()) is not None:
                pub.put(p[:10] + pad[10:])

        worker = threading.Thread(target=work, daemon=True)
        worker.start()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        print("ready", flush=True)
        stop.wait()
        inbox.put(None)
        worker.join(2)
        sub.undeclare()
        pub.undeclare()
    print(json.dumps({"cpu_s": time.process_time() - cpu0, "wall_s": time.perf_counter() - wall0}), flush=True)


def _ping(args: argparse.Namespace) -> None:
    from sim.bus.transport import ZenohOptions, open_session
    from sim.pacer import Pacer

    n = int(round((args.duration + args.warmup) * args.rate))
    sent = np.full(n, np.nan)
    got = np.full(n, np.nan)
    pad = b"x" * args.size

    def on_pong(smp) -> None:
        got[int(smp.payload.to_bytes()[:10])] = time.perf_counter()

    with open_session(ZenohOptions(mode="client" if args.mode == "router" else "peer", connect=[args.connect])) as s:
        sub = s.declare_subscriber(PONG_KEY, on_pong)
        pub = s.declare_publisher(PING_KEY, express=True)
        while not pub.matching_status.matching:
            time.sleep(0.01)
        time.sleep(0.5)
        pacer = Pacer(1.0 / args.rate)
        k0 = int(args.warmup * args.rate)
        cpu0 = wall0 = None
        for i in range(n):
            if i == k0:
                cpu0, wall0 = time.process_time(), time.perf_counter()
            sent[i] = time.perf_counter()
            pub.put(b"%010d" % i + pad[10:])
            pacer.wait()
        time.sleep(0.1)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        sub.undeclare()
        pub.undeclare()
    np.savez(args.out, sent=sent, got=got, warmup=k0, cpu_s=cpu, wall_s=wall)


# ---------------------------------------------------------------- orchestration
def python_process(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, *args], env=env, text=True, **kw)


class _Topology:
    """Where the two measured processes meet: directly (peer) or through a router process (router).

    ``args(role)``: the zenoh options of a role's command line (``listener`` is the side that others
    reach in peer mode); ``endpoint``: where the test's own session connects."""

    def __init__(self, name: str):
        from sim.bus.transport import free_port

        self.name, self.port = name, free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.router: subprocess.Popen | None = None

    def __enter__(self) -> "_Topology":
        if self.name == "router":
            self.router = python_process("-m", "serve.cli", "router", "--listen", self.endpoint, stderr=subprocess.DEVNULL)
            time.sleep(1.0)
        return self

    def __exit__(self, *exc) -> None:
        if self.router is not None:
            self.router.send_signal(signal.SIGINT)
            try:
                self.router.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.router.kill()

    def args(self, listener: bool) -> list[str]:
        if self.name == "router":
            return ["--mode", "client", "--connect", self.endpoint]
        return ["--listen", self.endpoint] if listener else ["--connect", self.endpoint]


def _floor(settings: BenchSettings, sizes: tuple[int, int], tmp: Path, topology: str) -> dict:
    with _Topology(topology) as topo:
        echo = python_process("-m", "serve.bench", "echo", "--mode", topology,
                   "--listen" if topology == "peer" else "--connect", topo.endpoint,
                   "--reply-size", str(sizes[1]), stdout=subprocess.PIPE)
        try:
            assert echo.stdout.readline().strip() == "ready"
            out = tmp / f"pingpong-{topology}.npz"
            ping = python_process("-m", "serve.bench", "ping", "--mode", topology, "--connect", topo.endpoint,
                       "--size", str(sizes[0]), "--rate", str(settings.rate), "--duration", str(settings.duration),
                       "--warmup", str(settings.warmup), "--out", str(out))
            ping.wait(timeout=settings.duration + settings.warmup + 120)
        finally:
            echo.send_signal(signal.SIGINT)
            echo_out, _ = echo.communicate(timeout=20)
    d = np.load(out)
    k0 = int(d["warmup"])
    sent, got = d["sent"][k0:], d["got"][k0:]
    lat = got - sent
    next_send = np.append(sent[1:], np.inf)
    echo_cpu = json.loads(echo_out.strip().splitlines()[-1])
    return {**percentiles_ms(lat), "ticks": int(lat.size), "lost": int(np.isnan(got).sum()),
            "late_share": float(np.mean(~(got <= next_send))),
            "cpu_percent": {"ping": 100 * float(d["cpu_s"]) / float(d["wall_s"]),
                            "echo": 100 * echo_cpu["cpu_s"] / echo_cpu["wall_s"]}}


def sim_stats(sim: subprocess.Popen, err: str) -> dict:
    """The statistics a finished ``sim run`` printed last on stderr; RuntimeError if it failed."""
    if sim.returncode != 0:
        raise RuntimeError(f"sim run failed: {err.strip().splitlines()[-1] if err.strip() else sim.returncode}")
    return json.loads(err.strip().splitlines()[-1])


def bench_model(tmp: Path) -> tuple[Path, np.ndarray]:
    """A small point-to-point model trained here (same architecture as ``learn fit``'s default)."""
    from learn import fit, load_model, save_model
    from learn.data import synthetic_reach
    from learn.train import PRESETS

    target = np.array([0.5, 0.0, 0.3])
    motion = fit(synthetic_reach(target), settings=dataclasses.replace(PRESETS["fast"], iterations=100, rollout_weight=0.0),
                 progress=False, evaluate=False)
    path = tmp / "bench_reach.lfd"
    save_model(path, motion)
    return path, np.asarray(load_model(path).target)


def _velocity_cost_us(model_path: Path) -> float:
    from learn import load_model

    m = load_model(model_path)
    x = np.asarray(m.target) + 0.05
    m.velocity(x)
    t0 = time.perf_counter()
    for _ in range(2000):
        m.velocity(x)
    return (time.perf_counter() - t0) / 2000 * 1e6


def _loop(settings: BenchSettings, model: Path, target: np.ndarray, tmp: Path, topology: str,
          ros_rate: float | None = None, ros_policy: bool = False) -> dict:
    """One closed-loop run. ``ros_rate``: the robot is a ROS 2 node too, publishing at that rate (to a
    subscriber in this process when the policy is the JSON one); ``ros_policy``: the policy is ROS 2's."""
    from serve.policy import query_info, wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.ticklog import read_tick_log

    robot = "bench"
    log = tmp / f"ticks-{topology}.bin"
    infos = []
    ros_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim_ros = [] if ros_rate is None else ["--ros2", "--ros-rate", str(ros_rate), "--connect", ros_endpoint]
    listen_ros = ros_rate is not None and not ros_policy      # someone listens: the face's puts really leave
    ros_samples = [0]
    with _Topology(topology) as topo:
        policy = python_process("-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                                *topo.args(listener=True), *(["--ros2"] if ros_policy else []),
                                stderr=subprocess.DEVNULL)
        try:
            mode = "client" if topology == "router" else "peer"
            with open_session(ZenohOptions(mode=mode, connect=[topo.endpoint],
                                           listen=[ros_endpoint] if ros_rate is not None else [])) as s:
                if listen_ros:
                    listener = s.declare_subscriber("0/**", lambda _: ros_samples.__setitem__(0, ros_samples[0] + 1))
                wait_for_policy(s, robot, 30)
                start = ",".join(str(v) for v in target + np.array([0.05, -0.05, 0.03]))
                sim = python_process("-m", "sim.cli", "run", "--robot", robot, "--duration",
                          str(settings.duration + settings.warmup), "--rate", str(settings.rate), "--start", start,
                          "--tick-log", str(log), *topo.args(listener=False), *sim_ros, stderr=subprocess.PIPE)
                while sim.poll() is None:       # the policy's CPU over the window in which it serves states
                    time.sleep(1.0)
                    try:
                        infos.append((time.perf_counter(), query_info(s, robot, timeout=0.5)))
                    except TimeoutError:
                        pass
                sim_err = sim.stderr.read()
                if listen_ros:
                    listener.undeclare()
        finally:
            policy.send_signal(signal.SIGINT)
            policy.wait(timeout=20)
    stats = sim_stats(sim, sim_err)
    d = read_tick_log(log)
    k0 = int(settings.warmup * settings.rate)
    lat = d["latency"][k0:]
    wall = d["wall"][k0:]
    sparse = ros_policy and ros_rate < settings.rate     # the policy sees (and answers) only the states sent over ROS 2
    asked = np.isfinite(lat) if sparse else np.ones(lat.size, dtype=bool)
    # late: the answer to a state arrived after the next state it could have answered was sent (then the
    # previous command was applied): the next tick, or the next ROS 2 publication when those are sparser
    arrive, t_asked = wall + lat, wall[asked]
    late = ~(arrive[asked] <= np.append(t_asked[1:], np.inf))
    lost = int(np.isnan(lat).sum())
    if sparse:                                          # published over ROS 2 (whole run), never answered
        lost = max(0, int(stats["ros2"]["published"]) - int(np.isfinite(d["latency"]).sum()))
    serving = [(t, i) for t, i in infos if i["states"] > 0]
    (ta, ia), (tb, ib) = serving[1], serving[-1]
    extra = {} if ros_rate is None else {"ros2": stats.get("ros2"), "ros2_rate_hz": ros_rate,
                                         "ros2_samples_to_listener": ros_samples[0] if listen_ros else None}
    return {**percentiles_ms(lat), "ticks": int(lat.size), "lost": lost, "answered": int(np.isfinite(lat).sum()),
            **extra, "late_share": float(np.mean(late)),
            "tick_rate_hz": float((lat.size - 1) / (wall[-1] - wall[0])),
            "cpu_percent": {"sim": 100 * stats["cpu_s"] / stats["wall_s"],
                            "policy": 100 * (ib["cpu_s"] - ia["cpu_s"]) / (tb - ta)},
            "policy_internal_us": ib["latency_us"], "policy_dropped": ib["dropped"],
            "sim_overruns": stats.get("overruns", 0)}


def run(out_dir: str | Path = "bench/results", settings: BenchSettings = BenchSettings()) -> dict:
    """Measure floor and loop in each topology, write ``serve.json`` and ``serve.md`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = _message_sizes()
    parts: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        if settings.model is None:
            model, target = bench_model(tmp)
        else:
            from learn import load_model
            model, target = settings.model, np.asarray(load_model(settings.model).target)
        for topology in settings.topologies:
            print(f"serve bench: {topology}: floor (zenoh ping-pong, {settings.duration:g} s at {settings.rate:g} Hz)"
                  " ...", file=sys.stderr)
            floor = _floor(settings, sizes, tmp, topology)
            print(f"serve bench: {topology}: closed loop (sim run + serve start) ...", file=sys.stderr)
            loop = _loop(settings, model, target, tmp, topology)
            parts[topology] = {"floor": floor, "loop": loop, "summary": _summary(topology, floor, loop)}
        ros = _ros2_parts(settings, model, target, tmp) if "peer" in settings.topologies else None
        velocity_us = _velocity_cost_us(model)
    result = {
        "protocol": {"rate_hz": settings.rate, "duration_s": settings.duration, "warmup_s": settings.warmup,
                     "state_bytes": sizes[0], "command_bytes": sizes[1],
                     "transport": {"peer": "zenoh peer-to-peer, tcp loopback",
                                   "router": "zenoh clients through a serve router process, tcp loopback"},
                     "cpus": os.cpu_count(), "load_avg_at_end": list(os.getloadavg())},
        "topologies": parts,
        "model_velocity_us": velocity_us,
        "summary": {t: p["summary"] for t, p in parts.items()},
    }
    if ros is not None:
        result["ros2"] = ros
        result["summary"]["ros2"] = ros["summary"]
    (out_dir / "serve.json").write_text(json.dumps(result, indent=2))
    (out_dir / "serve.md").write_text(markdown(result))
    return result


def _ros2_parts(settings: BenchSettings, model: Path, target: np.ndarray, tmp: Path) -> dict:
    """The robot's ROS 2 face on the JSON loop (alternating off/on runs) and the ROS 2 loop at 100 Hz and 1 kHz."""
    short = dataclasses.replace(settings, duration=settings.duration / FACE_ROUNDS)
    pairs = []
    for k in range(FACE_ROUNDS):
        print(f"serve bench: peer: JSON loop with the robot's ROS 2 face off / on (100 Hz, listened to), round "
              f"{k + 1} of {FACE_ROUNDS} ...", file=sys.stderr)
        pairs.append((_loop(short, model, target, tmp, "peer"),
                      _loop(short, model, target, tmp, "peer", ros_rate=100.0)))
    added = float(np.median([on["late_share"] - off["late_share"] for off, on in pairs]))
    face = {"rounds": FACE_ROUNDS, "duration_s_each": short.duration,
            "late_share_off": [off["late_share"] for off, _ in pairs],
            "late_share_on": [on["late_share"] for _, on in pairs],
            "p50_ms_off": [off["p50"] for off, _ in pairs], "p50_ms_on": [on["p50"] for _, on in pairs],
            "cpu_sim_off": [off["cpu_percent"]["sim"] for off, _ in pairs],
            "cpu_sim_on": [on["cpu_percent"]["sim"] for _, on in pairs],
            "ros2_samples_to_listener": [on["ros2_samples_to_listener"] for _, on in pairs],
            "median_late_share_added": added}
    loops = {}
    for rate in (100.0, settings.rate):
        print(f"serve bench: peer: ROS 2 loop (sim run --ros2 --ros-rate {rate:g} + serve start --ros2) ...",
              file=sys.stderr)
        loops[f"{rate:g}"] = _loop(settings, model, target, tmp, "peer", ros_rate=rate, ros_policy=True)
    summary = {"face_late_share_added": added, "goals": {"ROS 2 face adds <= 1 % late ticks": bool(added <= 0.01)},
               **{f"loop_{k}hz_{q}_ms": v[q] for k, v in loops.items() for q in ("p50", "p99")}}
    return {"face": face, "loops": loops, "summary": summary}


def _summary(topology: str, floor: dict, loop: dict) -> dict:
    goals = GOALS[topology]
    added = loop["p50"] - floor["p50"]
    out = {"floor_p50_ms": floor["p50"], "loop_p50_ms": loop["p50"], "added_p50_ms": added,
           "floor_p99_ms": floor["p99"], "loop_p99_ms": loop["p99"], "loop_late_share": loop["late_share"],
           "floor_late_share": floor["late_share"], "loop_lost": loop["lost"], "goals": {}}
    if goals["median_ms"] is not None:
        out["goals"][f"median <= {goals['median_ms']} ms"] = bool(loop["p50"] <= goals["median_ms"])
    out["goals"][f"policy adds <= {1e3 * goals['added_median_ms']:.0f} µs to the median"] = \
        bool(added <= goals["added_median_ms"])
    if goals["late_share"] is not None:
        out["goals"][f"late ticks <= {100 * goals['late_share']:.0f} %"] = bool(loop["late_share"] <= goals["late_share"])
    return out


def markdown(r: dict) -> str:
    p = r["protocol"]
    row = lambda name, d, cpu: (f"| {name} | {d['p50']:.3f} | {d['p99']:.3f} | {d['max']:.2f} | "  # noqa: E731
                                f"{100 * d['late_share']:.2f} % | {100 * d['over_2ms_share']:.2f} % | {d['lost']} | {cpu} |")
    lines = [
        f"# serve bench: state -> command latency at {p['rate_hz']:g} Hz over zenoh (loopback)",
        "",
        f"{p['duration_s']:g} s per part after {p['warmup_s']:g} s warm-up; state {p['state_bytes']} B, "
        f"command {p['command_bytes']} B; {p['cpus']} CPUs, load average at the end {p['load_avg_at_end'][0]:.1f}.",
        "",
        "| | p50 (ms) | p99 (ms) | max (ms) | late ticks | > 2 ms | lost | CPU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for topology, part in r["topologies"].items():
        f, l_ = part["floor"], part["loop"]
        cpu = lambda d: ", ".join(f"{k} {v:.0f} %" for k, v in d["cpu_percent"].items())  # noqa: E731
        lines += [row(f"{topology}: floor, bare zenoh ping-pong", f, cpu(f)),
                  row(f"{topology}: closed loop, sim run + serve start", l_, cpu(l_))]
    lines.append("")
    for topology, part in r["topologies"].items():
        s, l_ = part["summary"], part["loop"]
        goals = "; ".join(f"{k}: {'met' if v else 'not met'}" for k, v in s["goals"].items())
        lines.append(f"- {topology}: the policy adds {1e3 * s['added_p50_ms']:.0f} µs to the floor's median; {goals}. "
                     f"Policy work per state (callback to publish, in the policy process): p50 "
                     f"{l_['policy_internal_us']['p50']:.0f} µs, p99 {l_['policy_internal_us']['p99']:.0f} µs.")
    lines += [f"- Model velocity alone: {r['model_velocity_us']:.0f} µs.", ""]
    if "ros2" in r:
        f, s = r["ros2"]["face"], r["ros2"]["summary"]
        pct = lambda v: ", ".join(f"{100 * x:.2f}" for x in v)  # noqa: E731
        lines += ["## ROS 2 (peer to peer)", "",
                  "| | p50 (ms) | p99 (ms) | max (ms) | late | > 2 ms | lost | CPU |", "|---|---|---|---|---|---|---|---|"]
        for k, v in r["ros2"]["loops"].items():
            cpu = ", ".join(f"{a} {b:.0f} %" for a, b in v["cpu_percent"].items())
            lines.append(row(f"ROS 2 loop, topics at {k} Hz ({v['answered']} answered)", v, cpu))
        lines += ["", f"- The robot's ROS 2 face (100 Hz, listened to) on the 1 kHz JSON loop, {f['rounds']} alternating "
                  f"pairs of {f['duration_s_each']:g} s: late ticks off {pct(f['late_share_off'])} %, on "
                  f"{pct(f['late_share_on'])} %; median added {100 * s['face_late_share_added']:+.2f} points "
                  f"(goal <= 1: {'met' if s['goals']['ROS 2 face adds <= 1 % late ticks'] else 'not met'}); sim CPU off "
                  + ", ".join(f"{x:.0f}" for x in f["cpu_sim_off"]) + " %, on " + ", ".join(f"{x:.0f}" for x in f["cpu_sim_on"])
                  + " %.",
                  "- ROS 2 loop: late = the answer came after the next ROS 2 state was sent; lost = published over "
                  "ROS 2 and never answered.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m serve.bench")
    sub = p.add_subparsers(dest="role", required=True)
    e = sub.add_parser("echo")
    e.add_argument("--mode", choices=TOPOLOGIES, default="peer")
    e.add_argument("--listen")
    e.add_argument("--connect")
    e.add_argument("--reply-size", type=int, required=True)
    g = sub.add_parser("ping")
    g.add_argument("--mode", choices=TOPOLOGIES, default="peer")
    g.add_argument("--connect", required=True)
    g.add_argument("--size", type=int, required=True)
    g.add_argument("--rate", type=float, default=1000.0)
    g.add_argument("--duration", type=float, default=30.0)
    g.add_argument("--warmup", type=float, default=2.0)
    g.add_argument("--out", type=Path, required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", type=Path, default=Path("bench/results"))
    r.add_argument("--duration", type=float, default=30.0)
    r.add_argument("--topology", nargs="+", choices=TOPOLOGIES, default=list(TOPOLOGIES))
    args = p.parse_args(argv)
    if args.role == "echo":
        _echo(args)
    elif args.role == "ping":
        _ping(args)
    else:
        settings = BenchSettings(duration=args.duration, topologies=tuple(args.topology))
        print(json.dumps(run(args.out, settings)["summary"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
