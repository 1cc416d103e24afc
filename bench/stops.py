"""Stop times: every long-running process exits within 2 s of SIGINT or SIGTERM, its files finalised.

``python -m bench.stops [--stops N]`` (and ``make bench``) starts each process of :data:`CASES` ``N``
times per signal, waits for the line that says it is up, lets a random 0-0.5 s pass (so the signal
lands anywhere in its loops: in the 1 kHz tick's short timed waits, in zenoh's callbacks, in the live
view sending to a subscribed client), sends the signal and measures until the process has exited.
Each stop is then checked: exit status, and the file the process writes read back (a tick log with
its closing statistics; an MCAP file with its summary section).

Every process meets the others through a ``serve router`` of its own on a free loopback port (never a
router someone else runs on 7447). The processes that need a peer get one, started once and left
running: a robot (``sim run``) for ``serve start`` and ``collect record --from-zenoh``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pty
import random
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

BOUND_S = 2.0                    # DESIGN §6
SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class Case:
    name: str
    args: Callable[["Env", Path], list[str]]           # (env, file) -> python -m arguments
    ready: str                                          # a stderr (or terminal) line saying it is up
    check: Callable[[Path, str], str | None] | None = None  # (file, stderr) -> None or what is wrong
    terminal: bool = False                              # stdin/stdout on a pseudo-terminal (teleop)
    needs: tuple[str, ...] = ()                         # peers: "robot", "model"
    foxglove_client: bool = False                       # subscribe a WebSocket client to every channel


@dataclass
class Env:
    tmp: Path
    router_port: int
    model: Path | None = None
    peers: list[subprocess.Popen] = field(default_factory=list)

    def zenoh(self) -> list[str]:
        return ["--connect", f"tcp/127.0.0.1:{self.router_port}"]


@dataclass
class Stop:
    case: str
    signal: str
    seconds: float
    returncode: int | None
    problem: str | None


# ------------------------------------------------------------------ what each process leaves behind
def tick_log_closed(path: Path, err: str) -> str | None:
    from sim.ticklog import read_tick_log

    try:
        log = read_tick_log(path)
    except Exception as e:
        return f"tick log {path.name} unreadable: {type(e).__name__}: {e}"
    if not log.stats:
        return f"tick log {path.name} has no closing statistics"
    return None


def mcap_finalised(path: Path, err: str) -> str | None:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as e:
        return f"{path.name} unreadable: {type(e).__name__}: {e}"
    if summary is None or summary.statistics is None:
        return f"{path.name} has no summary section (not finalised)"
    return None


def _sim(env: Env, tick_log: Path, *extra: str) -> list[str]:
    return ["sim.cli", "run", "--task", "reach", "--tick-log", str(tick_log), *extra, *env.zenoh()]


CASES: list[Case] = [
    Case("sim run", lambda env, f: _sim(env, f), "robot panda up", tick_log_closed),
    Case("sim run --foxglove --ros2", lambda env, f: _sim(env, f, "--foxglove", "127.0.0.1:0", "--ros2"),
         "robot panda up", tick_log_closed, foxglove_client=True),
    Case("sim run --camera scene --camera wrist", lambda env, f: _sim(env, f, "--camera", "scene:160x120@5",
                                                                     "--camera", "wrist:160x120@5"),
         "robot panda up", tick_log_closed),
    Case("serve start --foxglove", lambda env, f: ["serve.cli", "start", "--model", str(env.model), "--foxglove",
                                                   "127.0.0.1:0", *env.zenoh()],
         "policy up", needs=("robot", "model"), foxglove_client=True),
    Case("collect teleop", lambda env, f: ["collect.cli", "teleop", "-o", str(f), "--task", "reach", *env.zenoh()],
         "keys:", mcap_finalised, terminal=True),
    Case("collect record --from-zenoh", lambda env, f: ["collect.cli", "record", "--from-zenoh", "panda/**", "-o",
                                                        str(f), *env.zenoh()],
         "recording panda/**", mcap_finalised, needs=("robot",)),
    Case("serve router", lambda env, f: ["serve.cli", "router", "--listen", f"tcp/127.0.0.1:{_free_port()}"],
         "zenoh router"),
]


def _free_port() -> int:
    from sim.bus.transport import free_port
    return free_port()


def _python(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", *args], env=env, text=True, **kw)


class _Lines:
    """Collects a stream's text in a thread (a pipe that is not read would block the process)."""

    def __init__(self, read: Callable[[], str]):
        self.text = ""
        self._read = read
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while True:
            try:
                chunk = self._read()
            except (OSError, ValueError):
                return
            if not chunk:
                return
            self.text += chunk

    def wait_for(self, needle: str, timeout: float, proc: subprocess.Popen) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if needle in self.text:
                return True
            if proc.poll() is not None:
                time.sleep(0.2)
                return needle in self.text
            time.sleep(0.02)
        return False

    def join(self, timeout: float) -> None:
        self._t.join(timeout)


def _subscribe_everything(port: int, stop: threading.Event) -> threading.Thread:
    """A Foxglove client subscribed to every channel, receiving until the server goes away."""
    from bench.foxglove_client import FoxgloveClient

    async def run() -> None:
        try:
            c = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            await c.receive(0.5)
            await c.subscribe()
            while not stop.is_set():
                await c.receive(0.1)
        except Exception:
            return           # the server stopped: what the bench is about

    t = threading.Thread(target=lambda: asyncio.run(run()), daemon=True)
    t.start()
    return t


def _view_port(text: str) -> int | None:
    import re
    m = re.search(r"Foxglove live view on ws://[\d.]+:(\d+)", text)
    return int(m.group(1)) if m else None


def stop_once(case: Case, env: Env, sig: int, k: int, rng: random.Random, start_timeout: float = 90.0) -> Stop:
    """Start ``case``'s process, stop it with ``sig`` once it is up, measure and check."""
    f = env.tmp / f"{case.name.split()[0]}-{k}-{sig}.{'mcap' if case.check is mcap_finalised else 'ticks'}"
    f.unlink(missing_ok=True)
    master = None
    if case.terminal:
        master, slave = pty.openpty()
        p = _python(case.args(env, f), stdin=slave, stdout=slave, stderr=subprocess.PIPE)
        os.close(slave)
        screen = _Lines(lambda: os.read(master, 4096).decode("utf-8", "replace"))
    else:
        p = _python(case.args(env, f), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        screen = None
    err = _Lines(p.stderr.readline)
    watcher = (screen or err)
    client_stop = threading.Event()
    try:
        if not watcher.wait_for(case.ready, start_timeout, p):
            p.kill()
            p.wait()
            return Stop(case.name, signal.Signals(sig).name, float("nan"), p.returncode,
                        f"never said {case.ready!r}: {err.text[-400:]!r}")
        if case.foxglove_client:
            port = _view_port(err.text)
            if port is not None:
                _subscribe_everything(port, client_stop)
                time.sleep(0.5)
        time.sleep(rng.uniform(0.0, 0.5))
        t0 = time.perf_counter()
        p.send_signal(sig)
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            return Stop(case.name, signal.Signals(sig).name, float("inf"), None, "did not exit within 30 s")
        seconds = time.perf_counter() - t0
    finally:
        client_stop.set()
        if master is not None:
            os.close(master)
    err.join(2)
    problem = None
    if p.returncode not in (0, 130):            # 130: collect record's "interrupted, file valid"
        problem = f"exit status {p.returncode}: {err.text[-4000:]!r}"
    elif "Traceback" in err.text:
        problem = f"a traceback: {err.text[-600:]!r}"
    elif case.check is not None:
        problem = case.check(f, err.text)
    return Stop(case.name, signal.Signals(sig).name, seconds, p.returncode, problem)


def _start_peers(case: Case, env: Env) -> None:
    if "model" in case.needs and env.model is None:
        env.model = _small_model(env.tmp)
    if "robot" in case.needs and not any(getattr(p, "_is_robot", False) and p.poll() is None for p in env.peers):
        robot = _python(["sim.cli", "run", "--task", "reach", *env.zenoh()], stdout=subprocess.DEVNULL,
                        stderr=subprocess.PIPE)
        robot._is_robot = True                                       # type: ignore[attr-defined]
        lines = _Lines(robot.stderr.readline)
        if not lines.wait_for("robot panda up", 90, robot):
            raise RuntimeError(f"the peer robot did not start: {lines.text[-400:]}")
        env.peers.append(robot)


def _small_model(tmp: Path) -> Path:
    """A point-to-point model to (0.5, 0, 0.3) m, trained in a few seconds (as the tests' reach_model)."""
    import dataclasses

    import numpy as np

    from learn import fit, save_model
    from learn.data import synthetic_reach
    from learn.train import PRESETS

    settings = dataclasses.replace(PRESETS["fast"], iterations=60, rollout_weight=0.0)
    motion = fit(synthetic_reach(np.array([0.5, 0.0, 0.3])), settings=settings, progress=False, evaluate=False)
    path = tmp / "reach.lfd"
    save_model(path, motion)
    return path


def measure(stops: int, tmp: Path, cases: list[Case] | None = None, seed: int = 0,
            progress: Callable[[Stop], None] | None = None) -> list[Stop]:
    """``stops`` stops per signal of every case; the router and peers are stopped at the end."""
    tmp.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    port = _free_port()
    router = _python(["serve.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL,
                     stderr=subprocess.PIPE)
    lines = _Lines(router.stderr.readline)
    if not lines.wait_for("zenoh router", 60, router):
        raise RuntimeError(f"the bench's router did not start: {lines.text[-400:]}")
    env = Env(tmp, port)
    out: list[Stop] = []
    try:
        for case in cases or CASES:
            _start_peers(case, env)
            for k in range(stops):
                for sig in SIGNALS:
                    s = stop_once(case, env, sig, k, rng)
                    out.append(s)
                    if progress is not None:
                        progress(s)
            for p in env.peers:
                p.send_signal(signal.SIGINT)
                p.wait(30)
            env.peers.clear()
    finally:
        for p in env.peers + [router]:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
    return out


def summarise(stops: list[Stop]) -> dict:
    rows = {}
    for name in dict.fromkeys(s.case for s in stops):
        for sig in SIGNALS:
            mine = [s for s in stops if s.case == name and s.signal == signal.Signals(sig).name]
            if not mine:
                continue
            secs = [s.seconds for s in mine]
            rows[f"{name} | {signal.Signals(sig).name}"] = {
                "n": len(mine), "median_s": statistics.median(secs), "max_s": max(secs),
                "within_bound": sum(1 for x in secs if x <= BOUND_S),
                "problems": [s.problem for s in mine if s.problem]}
    return rows


def markdown(r: dict) -> str:
    lines = ["## Stop times after SIGINT / SIGTERM", "",
             f"Each process started, stopped once it said it was up (after a random 0-0.5 s), and its file "
             f"read back; bound {BOUND_S:g} s (DESIGN §6). Load average at the start: {r['loadavg']}; "
             f"Python {r['python']}.", "",
             "| process | signal | stops | median s | max s | within bound | problems |",
             "|---|---|---|---|---|---|---|"]
    for key, row in r["rows"].items():
        name, sig = key.split(" | ")
        lines.append(f"| `{name}` | {sig} | {row['n']} | {row['median_s']:.2f} | {row['max_s']:.2f} | "
                     f"{row['within_bound']}/{row['n']} | {len(row['problems'])} |")
    return "\n".join(lines) + "\n"


def run(out_dir: str | Path = "bench/results", stops: int = 20) -> dict:
    import tempfile

    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory() as tmp:
        load = os.getloadavg()
        result = measure(stops, Path(tmp), progress=lambda s: print(
            f"stops: {s.case} {s.signal}: {s.seconds:.2f} s{'' if s.problem is None else ' ' + s.problem}",
            file=sys.stderr, flush=True))
    r = {"bound_s": BOUND_S, "stops_per_signal": stops, "loadavg": [round(x, 2) for x in load],
         "python": sys.version.split()[0], "rows": summarise(result),
         "stops": [s.__dict__ for s in result]}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "stops.json").write_text(json.dumps(r, indent=2, default=str))
    md = markdown(r)
    (out_dir / "stops.md").write_text(md)
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stops", type=int, default=20, help="stops per signal and process (default 20)")
    ap.add_argument("--out", type=Path, default=Path("bench/results"))
    a = ap.parse_args()
    r = run(a.out, a.stops)
    print(markdown(r))
    return 0 if all(row["within_bound"] == row["n"] and not row["problems"] for row in r["rows"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
