"""``serve bench``: the closed loop at 1 kHz against the floor of this machine, in one run.

Every loop is measured next to its **floor**, taken just before it in the same run: a bare zenoh ping-pong
between two processes at the same rate with messages of the same sizes, whose echo side hands samples
from the callback to a worker thread exactly as the policy does (DESIGN §5) — so the difference between
the two is our own work (decode, model, limits, encode, and the robot's tick).

1. **the tick alone** — ``sim run`` at 1 kHz with no policy: the thread CPU of the tick's stages
   (publish, control, physics; ``tick_cpu_us``) and the process's CPU;
2. **peer** — ``sim run`` (real time, 1 kHz) and ``serve start`` linked directly;
3. **router** — both in client mode through a ``serve router`` process, with scripted pushes
   (``--pushes human``), as the docker-compose deployment runs; answered commands per second;
4. **ROS 2** — ``sim run --ros2`` + ``serve start --ros2`` (PoseStamped in, TwistStamped out on
   rmw_zenoh's keys, peer to peer) with the topics at 1 kHz and at 100 Hz, against a floor of ROS-sized
   messages; latency as the robot measures it (state handed to the face -> its TwistStamped back);
5. **faces** — the peer JSON loop in rounds of three: faces off; on, with the robot's ROS 2 face at 100 Hz
   (a subscriber listening) and the Foxglove live view with a subscribed third-party client
   (:mod:`bench.foxglove_client`) served by the robot's own process; on, with the view served by ``sim
   view``, a process of its own (pinned, on the policy's core). The median over the rounds of the added share
   of late ticks, for each.

**Placement.** Every measured process runs as the README recommends on a small machine. On two CPUs or more
it is pinned (``--cpus``, :func:`sim.process.pin_to_cpus`): the robot and the floor's ping on CPU 0; the
policy, the router and the floor's echo on CPU 1 (a router left to the scheduler had more late ticks over six
alternating pairs: ``bench/results/experiments.md``). Each holds the CPUs awake (``--cpu-latency 0``,
:func:`sim.process.cpu_wake_latency`) where this process may make that request; where it may not, the run says
so and goes on without. The peer floor and loop are measured once more with the commands' defaults (no pin, no
request: ``defaults``), in the same run, to show what the two buy.

For every loop: p50 / p99 / max latency (state published -> command answering it received), late ticks
(the answer came after the next state was sent), lost answers, answered commands per second, the CPU
share of each process, and the per-stage thread CPU of the tick (publish, control, physics) and of the
policy's path (decode, model, encode, put: ``stage_cpu_us`` in its info) with its latency from the
callback to the publish. The first ``warmup`` seconds are excluded. Results: ``<out>/serve.json`` and
``<out>/serve.md``. Nothing here asserts a speed.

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
IN_ROBOT, OWN_PROCESS = "in the robot", "sim view"      # where the Foxglove live view of a loop runs
TOPOLOGIES = ("peer", "router")
# the goals (hot path, issue 15): per part, what the summary checks
GOALS = {
    "tick_cpu_p50_us": 150.0,           # sim tick (publish + control + physics), no policy: median thread CPU
    "policy_path_p50_us": 50.0,         # policy: callback -> publish, median
    "peer_added_p50_ms": 0.1,           # peer loop p50 minus the floor's
    "peer_added_late_points": 1.0,      # peer loop late ticks minus the floor's (percentage points)
    "router_added_late_points": 2.0,
    "router_answered_per_s": 990.0,
    "ros2_p50_ms": 0.6,                 # ROS 2 loop at 1 kHz
    "ros2_added_late_points": 2.0,
    "faces_added_late_points": 0.5,     # Foxglove view + ROS 2 face (100 Hz) on, against off
}


@dataclass(frozen=True)
class BenchSettings:
    duration: float = 30.0      # s measured, per part
    rate: float = 1000.0        # Hz
    warmup: float = 2.0         # s excluded at the start
    model: Path | None = None   # default: a small reach model trained here in a few seconds
    topologies: tuple[str, ...] = TOPOLOGIES
    ros2: bool = True           # the ROS 2 loops and the faces pairs (peer)
    pushes: str = "human"       # through the router: the deployment's scripted pushes
    pinned: bool = True         # the processes on cores of their own (module doc), where there are two
    cpu_latency: int | None = 0  # µs of CPU wake-up latency the processes request (module doc); None: none
    face_rounds: int = 3        # faces off / on rounds, ``duration / face_rounds`` s each


@dataclass(frozen=True)
class Placement:
    """How each measured process runs: ``--cpus`` of ``robot`` (the sim and the ping) and of ``policy`` (the
    policy, the router and the echo; None: the scheduler's choice), and the ``--cpu-latency`` every one of them
    holds (None: no request)."""
    robot: str | None = None
    policy: str | None = None
    cpu_latency: int | None = None

    def args(self, role: str) -> list[str]:
        cpus = {"robot": self.robot, "policy": self.policy}[role]
        return ([] if cpus is None else ["--cpus", cpus]) + (
            [] if self.cpu_latency is None else ["--cpu-latency", str(self.cpu_latency)])


DEFAULTS = Placement()      # the commands as they start without options


def placement(pinned: bool, cpu_latency: int | None = None) -> Placement:
    """The robot on the first CPU this process may use, the policy on the second (unpinned with fewer), each
    holding ``cpu_latency`` if this process may request it (otherwise none, said on stderr)."""
    if cpu_latency is not None:
        from sim.process import cpu_wake_latency

        try:
            with cpu_wake_latency(cpu_latency):
                pass
        except OSError as e:
            print(f"serve bench: {e}; measuring without it", file=sys.stderr)
            cpu_latency = None
    cpus = sorted(os.sched_getaffinity(0))
    if not pinned or len(cpus) < 2:
        return Placement(cpu_latency=cpu_latency)
    return Placement(robot=str(cpus[0]), policy=str(cpus[1]), cpu_latency=cpu_latency)


def _ros2_sizes() -> tuple[int, int]:
    """Byte sizes of a PoseStamped and a TwistStamped in ``world`` (CDR) with rmw_zenoh's attachment."""
    from sim.bus import ros2
    from sim.bus.rmw_zenoh import ATTACHMENT_BYTES

    return (ros2.StampedCdr(7, "world").size + ATTACHMENT_BYTES, ros2.StampedCdr(6, "world").size + ATTACHMENT_BYTES)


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
    from sim.process import pin_to_cpus

    pin_to_cpus(args.cpus)                     # the CPU latency request is held around this role, in main()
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
    from sim.process import pin_to_cpus

    pin_to_cpus(args.cpus)                     # the CPU latency request is held around this role, in main()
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


def sim_view_process(robot: str, foxglove_port: int, robot_endpoint: str, cpus: str | None = None) -> subprocess.Popen:
    """``sim view`` of ``robot``, reached on ``robot_endpoint``, serving Foxglove on 127.0.0.1:``foxglove_port``
    (on ``cpus``: the policy's core, off the robot's)."""
    return python_process("-m", "sim.cli", "view", "--robot", robot, "--foxglove", f"127.0.0.1:{foxglove_port}",
                          "--connect", robot_endpoint, *([] if cpus is None else ["--cpus", cpus]),
                          stderr=subprocess.DEVNULL)


class _Topology:
    """Where the two measured processes meet: directly (peer) or through a router process (router).

    ``args(role)``: the zenoh options of a role's command line (``listener`` is the side that others
    reach in peer mode); ``endpoint``: where the test's own session connects."""

    def __init__(self, name: str, where: Placement = DEFAULTS):
        from sim.bus.transport import free_port

        self.name, self.port, self.where = name, free_port(), where
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.router: subprocess.Popen | None = None

    def __enter__(self) -> "_Topology":
        if self.name == "router":
            self.router = python_process("-m", "serve.cli", "router", "--listen", self.endpoint,
                                         *self.where.args("policy"), stderr=subprocess.DEVNULL)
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


def _floor(settings: BenchSettings, sizes: tuple[int, int], tmp: Path, topology: str,
           where: Placement = DEFAULTS) -> dict:
    with _Topology(topology, where) as topo:
        echo = python_process("-m", "serve.bench", "echo", "--mode", topology,
                   "--listen" if topology == "peer" else "--connect", topo.endpoint,
                   "--reply-size", str(sizes[1]), *where.args("policy"), stdout=subprocess.PIPE)
        try:
            assert echo.stdout.readline().strip() == "ready"
            out = tmp / f"pingpong-{topology}.npz"
            ping = python_process("-m", "serve.bench", "ping", "--mode", topology, "--connect", topo.endpoint,
                       "--size", str(sizes[0]), "--rate", str(settings.rate), "--duration", str(settings.duration),
                       "--warmup", str(settings.warmup), "--out", str(out), *where.args("robot"))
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
    """Thread CPU of the policy's model call (``velocity_point``) in a tight loop: the query without the 1 kHz
    loop's cold start."""
    from learn import load_model

    m = load_model(model_path)
    x = tuple((np.asarray(m.target) + 0.05).tolist())
    m.velocity_point(x)
    t0 = time.thread_time()
    for _ in range(2000):
        m.velocity_point(x)
    return (time.thread_time() - t0) / 2000 * 1e6


def _sim_alone(settings: BenchSettings, tmp: Path, where: Placement = DEFAULTS) -> dict:
    """``sim run`` at the rate with nobody commanding it: the tick's own cost."""
    from sim.bus.transport import free_port

    sim = python_process("-m", "sim.cli", "run", "--robot", "alone", "--duration",
                         str(settings.duration + settings.warmup), "--rate", str(settings.rate),
                         "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", f"tcp/127.0.0.1:{free_port()}",
                         *where.args("robot"), stderr=subprocess.PIPE)
    _, err = sim.communicate(timeout=settings.duration * 5 + 120)
    stats = sim_stats(sim, err)
    return {"tick_cpu_us": stats.get("tick_cpu_us"), "cpu_percent": {"sim": 100 * stats["cpu_s"] / stats["wall_s"]},
            "cpu_us_per_tick": 1e6 * stats["cpu_s"] / max(1, stats["ticks"]), "overruns": stats.get("overruns", 0)}


class _FoxgloveWatcher:
    """A third-party Foxglove client subscribed to every channel of a view, in a thread of its own."""

    def __init__(self, port: int, seconds: float):
        self.port, self.seconds, self.messages = port, seconds, 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        import asyncio

        from bench.foxglove_client import FoxgloveClient

        async def watch() -> None:
            for _ in range(600):
                try:
                    c = await FoxgloveClient.connect(f"ws://127.0.0.1:{self.port}")
                    break
                except OSError:
                    await asyncio.sleep(0.05)
            else:
                return
            await c.receive(0.5)                       # the advertisements
            await c.subscribe()
            t_end = time.monotonic() + self.seconds
            while time.monotonic() < t_end:
                self.messages += len(await c.receive(0.5))
            await c.close()

        try:
            asyncio.run(watch())
        except Exception as e:                          # the bench reports the count; a failure shows as 0
            print(f"serve bench: Foxglove client: {e}", file=sys.stderr)


def _loop(settings: BenchSettings, model: Path, target: np.ndarray, tmp: Path, topology: str,
          ros_rate: float | None = None, ros_policy: bool = False, pushes: str = "none",
          foxglove: str | None = None, where: Placement = DEFAULTS) -> dict:
    """One closed-loop run. ``ros_rate``: the robot is a ROS 2 node too, publishing at that rate (to a
    subscriber in this process when the policy is the JSON one); ``ros_policy``: the policy is ROS 2's;
    ``foxglove``: the live view, to a subscribed third-party client — :data:`IN_ROBOT` served by the robot's
    own process (``sim run --foxglove``), :data:`OWN_PROCESS` by ``sim view`` (peer topology)."""
    from serve.policy import query_info, wait_for_policy
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.ticklog import read_tick_log

    if foxglove == OWN_PROCESS and topology != "peer":
        raise ValueError("sim view reaches the robot on an endpoint of its own: peer topology only")
    robot = "bench"
    log = tmp / f"ticks-{topology}.bin"
    infos = []
    ros_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim_ros = [] if ros_rate is None else ["--ros2", "--ros-rate", str(ros_rate), "--connect", ros_endpoint]
    fox_port = free_port()
    view_endpoint = f"tcp/127.0.0.1:{free_port()}"          # where sim view reaches the robot
    sim_fox = {None: [], IN_ROBOT: ["--foxglove", f"127.0.0.1:{fox_port}"], OWN_PROCESS: ["--listen", view_endpoint]}[foxglove]
    view = None
    listen_ros = ros_rate is not None and not ros_policy      # someone listens: the face's puts really leave
    ros_samples = [0]
    with _Topology(topology, where) as topo:
        policy = python_process("-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                                *topo.args(listener=True), *(["--ros2"] if ros_policy else []), *where.args("policy"),
                                stderr=subprocess.DEVNULL)
        try:
            mode = "client" if topology == "router" else "peer"
            with open_session(ZenohOptions(mode=mode, connect=[topo.endpoint],
                                           listen=[ros_endpoint] if ros_rate is not None else [])) as s:
                if listen_ros:
                    listener = s.declare_subscriber("0/**", lambda _: ros_samples.__setitem__(0, ros_samples[0] + 1))
                wait_for_policy(s, robot, 120)       # serve start checks its model first: a busy machine is slow
                start = ",".join(str(v) for v in target + np.array([0.05, -0.05, 0.03]))
                sim = python_process("-m", "sim.cli", "run", "--robot", robot, "--duration",
                          str(settings.duration + settings.warmup), "--rate", str(settings.rate), "--start", start,
                          "--pushes", pushes, "--tick-log", str(log), *topo.args(listener=False), *sim_ros, *sim_fox,
                          *where.args("robot"), stderr=subprocess.PIPE)
                if foxglove == OWN_PROCESS:
                    view = sim_view_process(robot, fox_port, view_endpoint, where.policy)
                watcher = _FoxgloveWatcher(fox_port, settings.duration) if foxglove else None
                while sim.poll() is None:       # the policy's CPU over the window in which it serves states
                    time.sleep(1.0)
                    try:
                        infos.append((time.perf_counter(), query_info(s, robot, timeout=0.5)))
                    except TimeoutError:
                        pass
                sim_err = sim.stderr.read()
                if listen_ros:
                    listener.undeclare()
                if watcher is not None:
                    watcher.thread.join(10)
        finally:
            for p in (view, policy):
                if p is not None:
                    p.send_signal(signal.SIGINT)
                    p.wait(timeout=20)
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
    span = float(wall[-1] - wall[0])
    extra = {} if ros_rate is None else {"ros2": stats.get("ros2"), "ros2_rate_hz": ros_rate,
                                         "ros2_samples_to_listener": ros_samples[0] if listen_ros else None}
    if foxglove:
        extra["foxglove_messages_to_client"] = watcher.messages
    return {**percentiles_ms(lat), "ticks": int(lat.size), "lost": lost, "answered": int(np.isfinite(lat).sum()),
            "answered_per_s": float(np.isfinite(lat).sum() / span) if span > 0 else 0.0,
            **extra, "late_share": float(np.mean(late)),
            "tick_rate_hz": float((lat.size - 1) / span),
            "cpu_percent": {"sim": 100 * stats["cpu_s"] / stats["wall_s"],
                            "policy": 100 * (ib["cpu_s"] - ia["cpu_s"]) / (tb - ta)},
            "tick_cpu_us": stats.get("tick_cpu_us"), "policy_stage_cpu_us": ib.get("stage_cpu_us"),
            "policy_internal_us": ib["latency_us"], "policy_dropped": ib["dropped"],
            "policy_stale_skipped": ib["stale_skipped"],      # whole run: states passed over for a newer one
            "sim_overruns": stats.get("overruns", 0), "pushes": pushes}


def run(out_dir: str | Path = "bench/results", settings: BenchSettings = BenchSettings()) -> dict:
    """Measure every part (floor next to loop), write ``serve.json`` and ``serve.md`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = _message_sizes()
    parts: dict[str, dict] = {}
    say = lambda text: print(f"serve bench: {text} ...", file=sys.stderr)  # noqa: E731
    d, r = settings.duration, settings.rate
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        if settings.model is None:
            model, target = bench_model(tmp)
        else:
            from learn import load_model
            model, target = settings.model, np.asarray(load_model(settings.model).target)
        where = placement(settings.pinned, settings.cpu_latency)
        pins = "" if where.robot is None else f", robot on CPU {where.robot}, policy on CPU {where.policy}"
        pins += "" if where.cpu_latency is None else f", CPU latency {where.cpu_latency} µs"
        say(f"the tick alone (sim run, no policy, {d:g} s at {r:g} Hz{pins})")
        alone = _sim_alone(settings, tmp, where)
        for topology in settings.topologies:
            say(f"{topology}: floor (zenoh ping-pong, {d:g} s at {r:g} Hz{pins})")
            floor = _floor(settings, sizes, tmp, topology, where)
            pushes = settings.pushes if topology == "router" else "none"
            say(f"{topology}: closed loop (sim run + serve start{', pushes ' + pushes if pushes != 'none' else ''})")
            loop = _loop(settings, model, target, tmp, topology, pushes=pushes, where=where)
            parts[topology] = {"floor": floor, "loop": loop}
        defaults = None
        if where != DEFAULTS and "peer" in settings.topologies:
            say("peer, the commands' defaults: floor and closed loop, for comparison")
            defaults = {"floor": _floor(settings, sizes, tmp, "peer"),
                        "loop": _loop(settings, model, target, tmp, "peer")}
        ros = (_ros2_parts(settings, model, target, tmp, where) if settings.ros2 and "peer" in settings.topologies
               else None)
        velocity_us = _velocity_cost_us(model)
    result = {
        "protocol": {"rate_hz": settings.rate, "duration_s": settings.duration, "warmup_s": settings.warmup,
                     "state_bytes": sizes[0], "command_bytes": sizes[1], "ros2_bytes": list(_ros2_sizes()),
                     "transport": {"peer": "zenoh peer-to-peer, tcp loopback",
                                   "router": "zenoh clients through a serve router process, tcp loopback"},
                     "cpus": os.cpu_count(), "load_avg_at_end": list(os.getloadavg()),
                     "placement": dataclasses.asdict(where)},
        "tick_alone": alone,
        "topologies": parts,
        "model_velocity_us": velocity_us,
    }
    if defaults is not None:
        result["defaults"] = defaults
    if ros is not None:
        result["ros2"] = ros
    result["summary"] = summary(result)
    (out_dir / "serve.json").write_text(json.dumps(result, indent=2))
    (out_dir / "serve.md").write_text(markdown(result))
    return result


def _ros2_parts(settings: BenchSettings, model: Path, target: np.ndarray, tmp: Path,
                where: Placement = DEFAULTS) -> dict:
    """The ROS 2 loop at 1 kHz and 100 Hz next to a ROS-sized floor, then the faces in rounds (off, on two ways)."""
    say = lambda text: print(f"serve bench: {text} ...", file=sys.stderr)  # noqa: E731
    say("ROS 2: floor (zenoh ping-pong of PoseStamped / TwistStamped sizes, peer)")
    floor = _floor(settings, _ros2_sizes(), tmp, "peer", where)
    loops = {}
    for rate in (settings.rate, 100.0):
        say(f"ROS 2 loop (sim run --ros2 --ros-rate {rate:g} + serve start --ros2)")
        loops[f"{rate:g}"] = _loop(settings, model, target, tmp, "peer", ros_rate=rate, ros_policy=True, where=where)
    short = dataclasses.replace(settings, duration=settings.duration / settings.face_rounds)
    rounds = []
    for k in range(settings.face_rounds):
        say(f"faces off / on (the ROS 2 face at 100 Hz, listened to, and the Foxglove view with a subscribed client, "
            f"in the robot's process, then in sim view's), round {k + 1} of {settings.face_rounds}")
        rounds.append({"off": _loop(short, model, target, tmp, "peer", where=where),
                       **{view: _loop(short, model, target, tmp, "peer", ros_rate=100.0, foxglove=view, where=where)
                          for view in (IN_ROBOT, OWN_PROCESS)}})
    faces = {"rounds": settings.face_rounds, "duration_s_each": short.duration}
    for name in ("off", IN_ROBOT, OWN_PROCESS):
        runs = [r[name] for r in rounds]
        faces[name] = {"late_share": [x["late_share"] for x in runs], "p50_ms": [x["p50"] for x in runs],
                       "cpu_sim": [x["cpu_percent"]["sim"] for x in runs],
                       "tick_cpu_p50": [_tick_total(x, "p50") for x in runs]}
        if name != "off":
            faces[name].update(
                ros2_samples_to_listener=[x["ros2_samples_to_listener"] for x in runs],
                foxglove_messages_to_client=[x["foxglove_messages_to_client"] for x in runs],
                median_late_share_added=float(np.median([r[name]["late_share"] - r["off"]["late_share"] for r in rounds])))
    return {"floor": floor, "loops": loops, "faces": faces}


def _tick_total(part: dict, q: str = "p50") -> float | None:
    """The tick's publish + control + physics thread CPU (µs) of a part: the sum of the stages' ``q``."""
    t = part.get("tick_cpu_us") or {}
    if not all(k in t for k in ("publish", "control", "physics")):
        return None
    return float(sum(t[k][q] for k in ("publish", "control", "physics")))


def _policy_total(part: dict, q: str = "p50") -> float | None:
    t = part.get("policy_stage_cpu_us") or {}
    if "total" not in t:
        return None
    return float(t["total"][q])


def _loop_against_floor(part: dict) -> dict:
    """A loop's figures next to its floor's (``part``: {"floor", "loop"})."""
    f, l_ = part["floor"], part["loop"]
    return {"floor_p50_ms": f["p50"], "loop_p50_ms": l_["p50"], "added_p50_ms": l_["p50"] - f["p50"],
            "floor_late_share": f["late_share"], "loop_late_share": l_["late_share"],
            "added_late_points": 100 * (l_["late_share"] - f["late_share"]), "lost": l_["lost"],
            "answered_per_s": l_["answered_per_s"], "policy_path_p50_us": l_["policy_internal_us"]["p50"],
            "tick_cpu_p50_us": _tick_total(l_), "policy_cpu_p50_us": _policy_total(l_),
            "cpu_percent": {**{f"floor {k}": v for k, v in f["cpu_percent"].items()}, **l_["cpu_percent"]}}


def summary(r: dict) -> dict:
    """The figures the goals are about, and whether each is met (None: not measured)."""
    g, out, met = GOALS, {}, {}
    tick = _tick_total(r["tick_alone"])
    out["tick_cpu_p50_us"] = tick
    met[f"sim tick CPU (publish + control + physics), no policy, median <= {g['tick_cpu_p50_us']:g} µs"] = (
        None if tick is None else tick <= g["tick_cpu_p50_us"])
    for name, part in r["topologies"].items():
        l_ = part["loop"]
        s = out[name] = _loop_against_floor(part)
        if name == "peer":
            met[f"peer: p50 within {g['peer_added_p50_ms']:g} ms of the floor"] = s["added_p50_ms"] <= g["peer_added_p50_ms"]
            met[f"peer: late ticks within {g['peer_added_late_points']:g} point of the floor's"] = (
                s["added_late_points"] <= g["peer_added_late_points"])
            met["peer: 0 lost"] = s["lost"] == 0
            met[f"policy path (callback -> publish) median <= {g['policy_path_p50_us']:g} µs"] = (
                s["policy_path_p50_us"] <= g["policy_path_p50_us"])
        else:
            met[f"router: late ticks within {g['router_added_late_points']:g} points of the floor's"] = (
                s["added_late_points"] <= g["router_added_late_points"])
            met[f"router: >= {g['router_answered_per_s']:g} answered commands/s (pushes: {l_['pushes']})"] = (
                s["answered_per_s"] >= g["router_answered_per_s"])
    if "defaults" in r:
        out["peer_defaults"] = _loop_against_floor(r["defaults"])
    if "ros2" in r:
        ros, f = r["ros2"], r["ros2"]["floor"]
        fast = ros["loops"][f"{r['protocol']['rate_hz']:g}"]
        out["ros2"] = {"floor_p50_ms": f["p50"], "floor_late_share": f["late_share"], "loop_p50_ms": fast["p50"],
                       "loop_late_share": fast["late_share"],
                       "added_late_points": 100 * (fast["late_share"] - f["late_share"]),
                       "loop_100hz_p50_ms": ros["loops"]["100"]["p50"],
                       "faces_added_late_points": 100 * ros["faces"][OWN_PROCESS]["median_late_share_added"],
                       "faces_in_robot_added_late_points": 100 * ros["faces"][IN_ROBOT]["median_late_share_added"]}
        met[f"ROS 2 loop at 1 kHz: p50 <= {g['ros2_p50_ms']:g} ms"] = fast["p50"] <= g["ros2_p50_ms"]
        met[f"ROS 2 loop at 1 kHz: late within {g['ros2_added_late_points']:g} points of the floor's"] = (
            out["ros2"]["added_late_points"] <= g["ros2_added_late_points"])
        met[f"faces (the Foxglove view in sim view's process + the robot's ROS 2 face at 100 Hz) add "
            f"<= {g['faces_added_late_points']:g} points of late ticks"] = (
            out["ros2"]["faces_added_late_points"] <= g["faces_added_late_points"])
    out["goals"] = met
    return out


def _stages(d: dict | None, names: tuple[str, ...]) -> str:
    if not d or "n" not in d or not d["n"]:
        return "–"
    return ", ".join(f"{k} {d[k]['p50']:.0f}" for k in names if k in d) + f" (sum of medians " \
        f"{sum(d[k]['p50'] for k in names if k in d):.0f}; total p99 {d['total']['p99']:.0f})"


def _skipped(loop: dict) -> str:
    n = loop.get("policy_stale_skipped")
    return "" if n is None else f" ({n} skipped)"


def _placement_text(where: dict) -> str:
    if not where.get("robot"):
        text = "Every process placed by the scheduler (unpinned)"
    else:
        text = (f"Pinned (`--cpus`): the robot and the ping on CPU {where['robot']}; the policy, the router and the "
                f"echo on CPU {where['policy']}")
    if where.get("cpu_latency") is None:
        text += "; no CPU latency request (the CPUs sleep when idle)"
    else:
        text += f"; every process holds `--cpu-latency {where['cpu_latency']}` (idle CPUs poll instead of sleeping)"
    if where.get("robot") or where.get("cpu_latency") is not None:
        text += "; the `defaults` rows are the same peer floor and loop started without either option"
    return text + "."


def markdown(r: dict) -> str:
    p, sm = r["protocol"], r["summary"]
    row = lambda name, d, cpu: (f"| {name} | {d['p50']:.3f} | {d['p99']:.3f} | {d['max']:.2f} | "  # noqa: E731
                                f"{100 * d['late_share']:.2f} % | {d['lost']}{_skipped(d)} | "
                                f"{d.get('answered_per_s', float('nan')):.0f} | {cpu} |")
    cpu = lambda d: ", ".join(f"{k} {v:.0f} %" for k, v in d["cpu_percent"].items())  # noqa: E731
    floor_row = lambda name, f: row(name, {**f, "answered_per_s": f["ticks"] / p["duration_s"]}, cpu(f))  # noqa: E731
    tick_stages, policy_stages = ("publish", "control", "physics"), ("decode", "model", "encode", "put")
    lines = [
        f"# serve bench: state -> command latency at {p['rate_hz']:g} Hz over zenoh (loopback)",
        "",
        f"{p['duration_s']:g} s per part after {p['warmup_s']:g} s warm-up; state {p['state_bytes']} B, "
        f"command {p['command_bytes']} B (ROS 2: pose {p['ros2_bytes'][0]} B, twist {p['ros2_bytes'][1]} B with the "
        f"attachment); {p['cpus']} CPUs, load average at the end {p['load_avg_at_end'][0]:.1f}. Every floor is "
        "measured just before its loop. " + _placement_text(p.get("placement") or {}),
        "",
        "| | p50 (ms) | p99 (ms) | max (ms) | late ticks | lost | answered/s | CPU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for topology, part in r["topologies"].items():
        f, l_ = part["floor"], part["loop"]
        pushes = f", pushes {l_['pushes']}" if l_["pushes"] != "none" else ""
        lines += [floor_row(f"{topology}: floor, bare zenoh ping-pong", f),
                  row(f"{topology}: closed loop, sim run + serve start{pushes}", l_, cpu(l_))]
    if "defaults" in r:
        f, l_ = r["defaults"]["floor"], r["defaults"]["loop"]
        lines += [floor_row("peer, defaults: floor", f),
                  row("peer, defaults: closed loop", l_, cpu(l_))]
    if "ros2" in r:
        f = r["ros2"]["floor"]
        lines.append(floor_row("ROS 2: floor, bare zenoh ping-pong (ROS sizes)", f))
        for k, v in r["ros2"]["loops"].items():
            lines.append(row(f"ROS 2 loop, topics at {k} Hz", v, cpu(v)))
    lines += ["", "Thread CPU per stage, medians in µs (sampled every 7th tick / state):", "",
              "| | sim tick: publish, control, physics | policy: decode, model, encode, put | policy callback -> publish p50 |",
              "|---|---|---|---|",
              f"| the tick alone (no policy; process {r['tick_alone']['cpu_us_per_tick']:.0f} µs CPU per tick) | "
              f"{_stages(r['tick_alone']['tick_cpu_us'], tick_stages)} | – | – |"]
    loops = [(f"{t}", part["loop"]) for t, part in r["topologies"].items()]
    if "defaults" in r:
        loops.append(("peer, defaults", r["defaults"]["loop"]))
    if "ros2" in r:
        loops += [(f"ROS 2 at {k} Hz", v) for k, v in r["ros2"]["loops"].items()]
    for name, l_ in loops:
        lines.append(f"| {name} | {_stages(l_['tick_cpu_us'], tick_stages)} | "
                     f"{_stages(l_['policy_stage_cpu_us'], policy_stages)} | {l_['policy_internal_us']['p50']:.0f} µs |")
    lines += ["", f"Model query alone (velocity_point): {r['model_velocity_us']:.0f} µs (thread CPU, tight loop).", ""]
    if "ros2" in r:
        fc = r["ros2"]["faces"]
        pct = lambda v: ", ".join(f"{100 * x:.2f}" for x in v)  # noqa: E731
        ints = lambda v: ", ".join("–" if x is None else f"{x:.0f}" for x in v)  # noqa: E731
        lines += [f"Faces on the 1 kHz JSON loop, {fc['rounds']} rounds of {fc['duration_s_each']:g} s, each round off, then "
                  "on with the robot's ROS 2 face at 100 Hz (a subscriber listening) and the Foxglove live view (a "
                  "subscribed third-party client) served by the robot's own process, then by `sim view`, a process of "
                  "its own" + (f" on CPU {p['placement']['policy']}" if (p.get("placement") or {}).get("policy") else "")
                  + ":", "",
                  "| faces | late ticks % | median added | sim CPU % | tick thread CPU p50 µs | Foxglove messages | "
                  "ROS 2 samples |", "|---|---|---|---|---|---|---|",
                  f"| off | {pct(fc['off']['late_share'])} | – | {ints(fc['off']['cpu_sim'])} | "
                  f"{ints(fc['off']['tick_cpu_p50'])} | – | – |"]
        for name in (IN_ROBOT, OWN_PROCESS):
            f_ = fc[name]
            lines.append(f"| ROS 2 face + view {name} | {pct(f_['late_share'])} | "
                         f"**{100 * f_['median_late_share_added']:+.2f} points** | {ints(f_['cpu_sim'])} | "
                         f"{ints(f_['tick_cpu_p50'])} | {ints(f_['foxglove_messages_to_client'])} | "
                         f"{ints(f_['ros2_samples_to_listener'])} |")
        lines += ["",
                  "Late: the answer came after the next state was sent (ROS 2 at 100 Hz: after the next ROS 2 state); "
                  "lost: never answered (ROS 2: published over ROS 2 and never answered); skipped: states the policy "
                  "passed over because a newer one had arrived (whole run, warm-up included).", ""]
    lines += ["Goals (issue 15):", ""]
    lines += [f"- {k}: {'met' if v else 'not met' if v is not None else 'not measured'}" for k, v in sm["goals"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from sim.process import add_cpu_arguments, cpu_wake_latency

    p = argparse.ArgumentParser(prog="python -m serve.bench")
    sub = p.add_subparsers(dest="role", required=True)
    e = sub.add_parser("echo")
    e.add_argument("--mode", choices=TOPOLOGIES, default="peer")
    e.add_argument("--listen")
    e.add_argument("--connect")
    e.add_argument("--reply-size", type=int, required=True)
    add_cpu_arguments(e)
    g = sub.add_parser("ping")
    g.add_argument("--mode", choices=TOPOLOGIES, default="peer")
    g.add_argument("--connect", required=True)
    g.add_argument("--size", type=int, required=True)
    g.add_argument("--rate", type=float, default=1000.0)
    g.add_argument("--duration", type=float, default=30.0)
    g.add_argument("--warmup", type=float, default=2.0)
    g.add_argument("--out", type=Path, required=True)
    add_cpu_arguments(g)
    r = sub.add_parser("run")
    r.add_argument("--out", type=Path, default=Path("bench/results"))
    r.add_argument("--duration", type=float, default=30.0)
    r.add_argument("--topology", nargs="+", choices=TOPOLOGIES, default=list(TOPOLOGIES))
    r.add_argument("--no-ros2", action="store_true", help="skip the ROS 2 loops and the faces pairs")
    add_placement_arguments(r)
    r.add_argument("--face-rounds", type=int, default=BenchSettings.face_rounds)
    args = p.parse_args(argv)
    if args.role in ("echo", "ping"):
        with cpu_wake_latency(args.cpu_latency):
            (_echo if args.role == "echo" else _ping)(args)
    else:
        settings = BenchSettings(duration=args.duration, topologies=tuple(args.topology), ros2=not args.no_ros2,
                                 face_rounds=args.face_rounds, **placement_settings(args))
        print(json.dumps(run(args.out, settings)["summary"], indent=2))
    return 0


def add_placement_arguments(parser: argparse.ArgumentParser) -> None:
    """``--unpinned`` and ``--cpus-asleep``: the bench's processes without the README's small-machine options."""
    parser.add_argument("--unpinned", action="store_true",
                        help="let the scheduler place every process (default: the robot on one CPU, the rest on another)")
    parser.add_argument("--cpus-asleep", action="store_true",
                        help="let idle CPUs sleep (default: every measured process holds --cpu-latency 0 where "
                             "this user may request it)")


def placement_settings(args: argparse.Namespace) -> dict:
    return {"pinned": not args.unpinned, "cpu_latency": None if args.cpus_asleep else BenchSettings.cpu_latency}


if __name__ == "__main__":
    sys.exit(main())
