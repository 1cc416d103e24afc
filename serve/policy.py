"""The policy node: robot state in, bounded end-effector velocity out, over zenoh.

On each ``<robot>/state`` the node evaluates the learned motion at the end-effector position, bounds
it (:mod:`sim.bus.limits`) and publishes a ``lfd.VelocityCommand`` carrying the state's ``seq`` on
``<robot>/cmd/ee_velocity``. Around that one hot path:

- **threads, not callbacks** (DESIGN §5): zenoh callbacks only queue the sample in a size-capped,
  bounded :class:`~sim.bus.boundary.Inbox`; the control worker decodes, computes and publishes. Stale
  states (more than one queued) are skipped so the answer always goes to the newest state.
- **no silent death**: the control loop runs supervised (:mod:`sim.supervisor`): an exception is
  logged with its traceback and the loop restarts; a loop that keeps dying stops the node, and
  ``serve start`` exits non-zero. ``info`` reports whether the loop is alive and its restarts.
- **watchdog**: when no valid state arrived for ``watchdog`` seconds, the worker publishes zero
  velocity at ``watchdog_rate`` until states come back (the robot also holds on its own deadline).
- **bad input**: oversized, malformed, NaN or foreign (other schema, other frame) payloads are
  dropped, counted and logged (first of each kind, then at most once a second) — never a crash.
- **other publishers**: commands on the command key from any ``source`` but ours are reported.
- **info**: the queryable ``<robot>/policy/info`` answers model metadata and live statistics (JSON).
- **faces**: where states come from and commands go is the node's *face* — :class:`JsonFace` (``lfd.*``
  JSON on the zenoh keys, the default) or :class:`serve.ros2_face.PolicyRosFace` (ROS 2 PoseStamped in,
  TwistStamped out over rmw_zenoh). The hot path, limits, watchdog, info and swaps are the same for both.
- **model swap**: a changed model file or a put on ``<robot>/policy/model`` (payload: a path) is
  loaded and checked off the hot path by :class:`serve.swap.ModelLoader` (regular files only, size
  capped, non-blocking open, ``learn check``'s fast form, a time limit), then swapped in with one
  reference assignment, so no tick is missed; on any refusal the old model keeps serving and the
  reason goes to the log and to ``info``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import zenoh

from serve.swap import ModelLoader, SwapRefused, SwapSettings, load_servable, path_from_payload
from sim.bus.boundary import DropLog, Inbox, NameBook
from sim.bus.limits import VelocityLimiter, VelocityLimits
from sim.bus.messages import (
    MAX_PAYLOAD_BYTES,
    WORLD_FRAME,
    ForeignMessage,
    Keys,
    MessageError,
    RobotState,
    StatePose,
    VelocityCommand,
)
from sim.bus.transport import json_encoding, query_json
from sim.pacer import HotLoopGil
from sim.stagecpu import StageCpu
from sim.supervisor import supervise

log = logging.getLogger("serve.policy")

LATENCY_WINDOW = 4096   # samples kept for the latency percentiles
POLICY_STAGES = ("decode", "model", "encode", "put")    # the hot path's stages, thread CPU in info (µs)
DECODE, MODEL, ENCODE, PUT = range(4)
_ZERO3 = (0.0, 0.0, 0.0)
RATE_WINDOW = 1.0       # s over which the state rate is measured
REFUSALS_KEPT = 5       # latest model refusals shown in info


class PolicyError(RuntimeError):
    """A model that cannot be served; the message is one line naming the file."""


class NodeDied(RuntimeError):
    """The node stopped by itself: a worker loop kept dying (the message says which and why)."""


@dataclass(frozen=True)
class PolicySettings:
    model_path: Path
    robot: str = "panda"
    limits: VelocityLimits = VelocityLimits()
    watchdog: float = 0.05          # s without a valid state before zero velocity is sent
    watchdog_rate: float = 100.0    # Hz of zero commands while states are missing
    poll_model: float = 0.25        # s between checks of the model file's mtime
    source: str = ""                # name in our commands; default "serve.policy/<zenoh id>"
    max_payload: int = MAX_PAYLOAD_BYTES   # bytes; larger samples are dropped unread
    swap: SwapSettings = SwapSettings()


def compiled_query(model: Any) -> bool:
    """Whether the model's 1 kHz query runs compiled (learn/discrete_point.c) or in numpy (built without a C
    compiler)."""
    return bool(getattr(getattr(model, "field", None), "compiled", False))


def model_summary(model: Any, path: Path | None) -> dict:
    meta = getattr(model, "metadata", {}) or {}
    return {
        "path": str(path) if path else None,
        "kind": getattr(model, "kind", None),
        "target_world": [float(x) for x in np.asarray(model.target).reshape(-1)],
        "compiled_query": compiled_query(model),
        "metadata": json.loads(json.dumps(meta, default=str)),
    }


@dataclass
class PolicyStats:
    states: int = 0
    commands: int = 0
    stale_skipped: int = 0
    watchdog_trips: int = 0
    zero_commands: int = 0
    model_swaps: int = 0
    model_errors: int = 0
    control_restarts: int = 0
    model_refusals: deque = field(default_factory=lambda: deque(maxlen=REFUSALS_KEPT))
    latencies_us: deque = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))
    state_times: deque = field(default_factory=lambda: deque(maxlen=5000))
    started: float = field(default_factory=time.monotonic)


class JsonFace:
    """The policy's default face: ``lfd.RobotState`` JSON in on ``<robot>/state``, ``lfd.VelocityCommand``
    JSON out on ``<robot>/cmd/ee_velocity``.

    A face ``open``s its subscriber (feeding ``deliver``, the node's size-capped inbox) and publisher,
    turns a queued sample into the :class:`StatePose` it answers (``state``: raises only ``MessageError``), ``encode``s a
    command into its payload and ``put``s it (two steps, so the hot path's stages are measured apart; ``send``
    does both) and ``describe``s itself for ``info``."""

    def open(self, session: zenoh.Session, keys: Keys, deliver: Callable[[Any], None]) -> list[Any]:
        self.keys = keys
        self._encoding = json_encoding(RobotState.SCHEMA_NAME)
        self._pub = session.declare_publisher(keys.cmd_ee_velocity, encoding=json_encoding(VelocityCommand.SCHEMA_NAME),
                                              express=True, congestion_control=zenoh.CongestionControl.DROP)
        return [self._pub, session.declare_subscriber(keys.state, deliver)]

    def state(self, sample: zenoh.Sample, max_payload: int) -> StatePose:
        encoding = sample.encoding
        if encoding != self._encoding:         # ours (the common case) is one comparison, in zenoh
            schema = _schema_of(sample)
            if schema is not None and schema != RobotState.SCHEMA_NAME:
                raise ForeignMessage(f"{sample.key_expr}: a message of schema {schema[:60]!r}")
        return StatePose.decode(sample.payload.to_bytes(), self.keys.state, max_payload)

    def encode(self, cmd: VelocityCommand) -> bytes:
        return cmd.encode()

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def send(self, cmd: VelocityCommand) -> None:
        self.put(self.encode(cmd))

    def describe(self) -> dict:
        return {"kind": "zenoh-json", "states": self.keys.state, "commands": self.keys.cmd_ee_velocity}


class PolicyNode:
    """Runs on an open zenoh session; use as a context manager (``start``/``stop``). ``face``: where states
    come from and commands go (default :class:`JsonFace`)."""

    def __init__(self, session: zenoh.Session, settings: PolicySettings, model: Any | None = None,
                 face: Any | None = None):
        self.session, self.settings = session, settings
        self.face = face if face is not None else JsonFace()
        self.keys = Keys(settings.robot)
        self.source = settings.source or f"serve.policy/{session.info.zid()}"
        self._model_path = Path(settings.model_path)
        self._model = model if model is not None else _load_initial(self._model_path, settings.swap)
        self._model_mtime = _mtime(self._model_path)
        self._limiter = VelocityLimiter(settings.limits)
        self._last_answered = (0, 0.0)
        self.stats = PolicyStats()
        self.drops = DropLog(log, reasons=("malformed", "nonfinite", "foreign"))
        self.publishers = NameBook()
        self._lock = threading.Lock()          # guards stats read by the info thread
        self._states = Inbox(self.drops, max_bytes=settings.max_payload)
        self._side = Inbox(self.drops, max_bytes=settings.max_payload, capacity=256,
                           size_of=lambda item: 0 if item[0] == "info" else len(item[1].payload),
                           key_of=lambda item: str(item[1].key_expr))
        self._loader = ModelLoader(settings.swap, self._swap_in, self._refused)
        self._cpu = StageCpu(POLICY_STAGES)    # sampled thread CPU of the hot path's stages
        self._gil: HotLoopGil | None = None
        self._stop = threading.Event()
        self.fatal: str | None = None          # why the node stopped by itself (a loop kept dying)
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "PolicyNode":
        s, k = self.session, self.keys
        self._decls = [
            *self.face.open(s, k, self._states),
            # our own commands are not delivered back (REMOTE): what arrives is someone else's
            s.declare_subscriber(k.cmd_ee_velocity, lambda smp: self._side(("cmd", smp)),
                                 allowed_origin=zenoh.Locality.REMOTE),
            s.declare_subscriber(k.policy_model, lambda smp: self._side(("model", smp))),
            s.declare_queryable(k.policy_info, lambda q: self._side(("info", q))),
        ]
        self._loader.start()
        self._gil = HotLoopGil().enter()      # info replies, swaps and faces never hold the answer up 5 ms
        self._control = supervise(self._control_loop, "policy-control", self._stop, self._die,
                                  on_restart=self._restarted)
        self._threads = [self._control,
                         supervise(self._side_loop, "policy-side", self._stop, self._die),
                         supervise(self._watch_model_file, "policy-model-watch", self._stop, self._die)]
        io = self.face.describe()
        self._states_name = io.get("states")
        log.info("policy up: %s (%s) on %s -> %s", self._model_path, getattr(self._model, "kind", "?"),
                 io.get("states"), io.get("commands"))
        if getattr(self._model, "kind", None) == "discrete" and not compiled_query(self._model):
            log.warning("the compiled query (learn/discrete_point.c) is not built: the model runs in numpy, "
                        "~3x slower per state; reinstall with a C compiler (pip install -e .)")
        return self

    def stop(self) -> None:
        if self._stop.is_set() and not self._threads:
            return
        self._stop.set()
        self._states.close()
        self._side.close()
        self._loader.stop()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._decls.clear()
        if self._gil is not None:
            self._gil.exit()
            self._gil = None

    def __enter__(self) -> "PolicyNode":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def model(self) -> Any:
        return self._model

    @property
    def stopped(self) -> threading.Event:
        return self._stop

    def _die(self, reason: str) -> None:
        self.fatal = reason
        log.critical("stopping the policy: %s", reason)
        self._stop.set()

    def _restarted(self) -> None:
        with self._lock:
            self.stats.control_restarts += 1
        self._limiter.reset()

    # ------------------------------------------------------------------ hot path
    def _control_loop(self) -> None:
        np.seterr(all="ignore")    # this thread's numpy (errstate is per thread): a model's overflow is checked, not printed
        period = 1.0 / self.settings.watchdog_rate
        last_state = None                      # armed by the first valid state: nothing to stop before
        stale = False
        states = self._states
        while not self._stop.is_set():
            timeout = self.settings.watchdog if not stale else period
            try:
                item = states.get(timeout=timeout)
            except queue.Empty:
                if last_state is not None and time.monotonic() - last_state >= self.settings.watchdog:
                    if not stale:
                        stale = True
                        with self._lock:
                            self.stats.watchdog_trips += 1
                        log.warning("no valid state on %s for %.0f ms: commanding zero velocity",
                                    self._states_name, 1e3 * self.settings.watchdog)
                    self._publish_zero()
                continue
            if item is None:
                return
            # every queued sample is checked (and counted); the newest valid state is answered
            cpu = self._cpu
            cpu.sample()
            newest = self._valid(*item)
            while len(states):                 # this thread is the only consumer: no race with the check
                item = states.get_nowait()
                if item is None:
                    return
                valid = self._valid(*item)
                if valid is not None:
                    if newest is not None:
                        with self._lock:
                            self.stats.stale_skipped += 1
                    newest = valid
            cpu.mark(DECODE)
            if newest is not None:
                self._answer(*newest)
                last_state = time.monotonic()
                if stale:
                    stale = False
                    log.info("states back on %s", self._states_name)
            cpu.done()

    def _valid(self, t_recv: float, sample: zenoh.Sample) -> tuple[float, StatePose] | None:
        state = self._valid_state(sample)
        return None if state is None else (t_recv, state)

    def _answer(self, t_recv: float, state: StatePose) -> None:
        """Model, limits, encode, put: the stages of :data:`POLICY_STAGES` (decode is the caller's)."""
        cpu = self._cpu
        model = self._model   # one read: a swap in between changes the next tick, not this one
        v_des = model.velocity_point(state.position)
        if len(v_des) != 3 or not math.isfinite(sum(v_des)):   # a sum of finite floats can overflow: zero, safe
            self.drops.drop("nonfinite", f"model gave a non-finite or misshaped velocity at {state.position}: "
                                         "commanding zero")
            v_des = _ZERO3
        v = self._limiter.bound(v_des, state.t)
        cpu.mark(MODEL)
        face = self.face
        payload = face.encode(VelocityCommand(t=state.t, seq=state.seq, linear=list(v), source=self.source))
        cpu.mark(ENCODE)
        face.put(payload)
        done = time.perf_counter()
        cpu.mark(PUT)
        self._last_answered = (state.seq, state.t)
        with self._lock:
            st = self.stats
            st.states += 1
            st.commands += 1
            st.latencies_us.append((done - t_recv) * 1e6)
            st.state_times.append(time.monotonic())

    def _valid_state(self, sample: zenoh.Sample) -> StatePose | None:
        try:
            state = self.face.state(sample, self.settings.max_payload)
        except MessageError as e:
            reason = e.reason if e.reason != "malformed" else ("nonfinite" if "finite" in str(e) else "malformed")
            return self._drop(reason, str(e))
        if state.frame_id != WORLD_FRAME:
            return self._drop("foreign", f"{sample.key_expr}: a state in frame {state.frame_id[:60]!r} "
                                         f"(expected {WORLD_FRAME!r})")
        return state

    def _drop(self, kind: str, msg: str) -> None:
        self.drops.drop(kind, msg)
        return None

    def _publish_zero(self) -> None:
        self._limiter.reset()
        # seq/t of the last state answered: a real-time robot takes the newest command (zero: stop),
        # a lockstep robot sees a duplicate answer to an old state and ignores it
        seq, t = self._last_answered
        self.face.send(VelocityCommand(t=t, seq=seq, linear=[0.0, 0.0, 0.0], source=self.source))
        with self._lock:
            self.stats.zero_commands += 1

    # ------------------------------------------------------------------ side channel
    def _side_loop(self) -> None:
        for kind, obj in self._side.until(self._stop):
            try:
                if kind == "cmd":
                    self._note_command(obj)
                elif kind == "info":
                    obj.reply(self.keys.policy_info, json.dumps(self.info()).encode(),
                              encoding=zenoh.Encoding.APPLICATION_JSON)
                elif kind == "model":
                    self._model_requested(obj)
            except zenoh.ZError as e:    # e.g. the querier went away before the reply
                log.warning("%s request failed: %s", kind, e)
            finally:
                if kind == "info":
                    obj.drop()

    def _note_command(self, sample: zenoh.Sample) -> None:
        try:
            cmd = VelocityCommand.decode(sample.payload.to_bytes(), str(sample.key_expr), self.settings.max_payload)
            source = cmd.source or "<no source>"
        except MessageError:
            source = "<malformed>"
        if source == self.source:
            return
        with self._lock:
            first = self.publishers.note(source)
        if first:
            log.warning("another publisher on %s: source %r (commands from two publishers fight; "
                        "the robot follows the latest)", self.keys.cmd_ee_velocity, source[:80])

    def _model_requested(self, sample: zenoh.Sample) -> None:
        try:
            path = path_from_payload(sample.payload.to_bytes())
        except SwapRefused as e:
            self._refused("<payload>", f"{self.keys.policy_model}: {e}")
            return
        self._loader.request(path)

    def _watch_model_file(self) -> None:
        while not self._stop.wait(self.settings.poll_model):
            path = self._model_path
            m = _mtime(path)
            if m is not None and m != self._model_mtime:
                self._model_mtime = m
                self._loader.request(str(path))

    def _swap_in(self, path: Path, model: Any) -> None:
        self._model_path, self._model_mtime = path, _mtime(path)
        self._model = model   # atomic: the control thread reads the reference once per tick
        with self._lock:
            self.stats.model_swaps += 1
        log.info("model swapped: %s (%s)", path, getattr(model, "kind", "?"))

    def _refused(self, path: str, reason: str) -> None:
        with self._lock:
            self.stats.model_errors += 1
            self.stats.model_refusals.append({"time": time.time(), "path": path[:300], "reason": reason[:500]})
        log.warning("model not swapped, keeping the current one: %s", reason)

    # ------------------------------------------------------------------ statistics
    def info(self) -> dict:
        with self._lock:
            st = self.stats
            lat = np.array(st.latencies_us) if st.latencies_us else None
            now = time.monotonic()
            recent = sum(1 for t in st.state_times if now - t <= RATE_WINDOW)
            out = {
                "robot": self.settings.robot,
                "source": self.source,
                "face": self.face.describe(),
                "model": model_summary(self._model, self._model_path),
                "limits": {"max_speed": self.settings.limits.max_speed,
                           "max_accel": self.settings.limits.max_accel},
                "uptime_s": now - st.started,
                "cpu_s": time.process_time(),
                "control": {"alive": self._control.is_alive() and not self._stop.is_set(),
                            "restarts": st.control_restarts, "fatal": self.fatal},
                "rate_hz": recent / RATE_WINDOW,
                "states": st.states,
                "commands": st.commands,
                "stale_skipped": st.stale_skipped,
                "dropped": self.drops.counts(),
                "watchdog_trips": st.watchdog_trips,
                "zero_commands": st.zero_commands,
                "model_swaps": st.model_swaps,
                "model_errors": st.model_errors,
                "model_refusals": list(st.model_refusals),
                "last_model_error": st.model_refusals[-1]["reason"] if st.model_refusals else None,
                "unknown_publishers": {k: {"count": v} for k, v in self.publishers.counts.items()},
                "latency_us": None if lat is None else {
                    "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                    "max": float(lat.max()), "n": int(lat.size)},
                "stage_cpu_us": self._cpu.summary(),
            }
        return out


def _load_initial(path: Path, swap: SwapSettings) -> Any:
    """The model ``serve start`` begins with passes the same gate as every swap (no time limit)."""
    try:
        return load_servable(path, swap)
    except SwapRefused as e:
        raise PolicyError(str(e)) from None


def _schema_of(sample: zenoh.Sample) -> str | None:
    """The schema name attached to a sample's encoding (``application/json;lfd.RobotState``)."""
    enc = str(sample.encoding)
    if ";" in enc:
        return enc.split(";", 1)[1] or None
    return None


def _mtime(path: Path) -> tuple[int, int] | None:
    """The file's (mtime, size): a changed file is reloaded."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


def query_info(session: zenoh.Session, robot: str = "panda", timeout: float = 2.0) -> dict:
    """Ask a running policy for ``<robot>/policy/info`` (the first reply)."""
    key = Keys(robot).policy_info
    try:
        return query_json(session, key, timeout)
    except TimeoutError:
        raise TimeoutError(f"{key}: no policy answered within {timeout} s") from None


def wait_for_policy(session: zenoh.Session, robot: str = "panda", timeout: float = 120.0) -> dict:
    """The info of a policy that may still be starting: asked every 0.1 s until ``timeout``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            return query_info(session, robot, timeout=0.5)
        except TimeoutError:
            time.sleep(0.1)
    raise TimeoutError(f"{Keys(robot).policy_info}: no policy answered within {timeout:.0f} s")


def run(settings: PolicySettings, session_factory: Callable[[], zenoh.Session],
        stop: threading.Event, face: Any | None = None,
        views: Sequence[Callable[[zenoh.Session, "PolicyNode"], Any]] = ()) -> None:
    """Serve until ``stop`` is set (the CLI sets it on Ctrl-C / SIGTERM); raises :class:`NodeDied`
    if the node stopped by itself (a loop that kept dying). ``face``: where states come from and
    commands go (see :class:`PolicyNode`; default the JSON keys). ``views`` (e.g. a Foxglove live
    view) are made with the session and the node, and closed at the end."""
    model = _load_initial(Path(settings.model_path), settings.swap)
    with session_factory() as session, PolicyNode(session, settings, model=model, face=face) as node:
        opened = [make(session, node) for make in views]
        try:
            while not stop.wait(0.2) and not node.stopped.is_set():
                pass
        finally:
            for v in reversed(opened):
                v.close()
        if node.fatal:
            raise NodeDied(node.fatal)
