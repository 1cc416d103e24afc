"""The Foxglove face of a robot: a live view over Foxglove's WebSocket protocol, and teleoperation from it.

``sim run --foxglove [HOST:]PORT`` (also ``serve start`` and ``collect teleop``) starts a ``foxglove-sdk``
WebSocket server (subprotocol ``foxglove.sdk.v1``; host 127.0.0.1 unless one is given; nothing listens
unless asked). Channels, for robot ``panda``:

    /panda/scene          foxglove.SceneUpdate      the Panda's own link meshes (each in its /tf frame,
                                                    ``frame_locked``; the viewer fetches the GLB files once
                                                    from this server, :mod:`sim.faces.meshes`), table,
                                                    end-effector path, target and reference path or learned
                                                    cycle, push force as an arrow
    /tf                   foxglove.FrameTransforms  every link frame
    /robot_description    std_msgs/msg/String       the URDF, meshes as package://lfd_panda/... (the 3D
                                                    panel's URDF layer); sent to each new subscriber
    /panda/ee_pose        foxglove.PoseInFrame
    /panda/state          lfd.RobotState            (JSON, as on zenoh)
    /panda/metrics        lfd.LiveMetrics           speed, push force, distance to target/cycle, V(x)
    /panda/wrench/external lfd.WrenchStamped        the push force as numbers
    /panda/policy/info    lfd.PolicyInfo            the policy's info (when one answers), once a second
    /panda/teleop/stats   lfd.FaceStats             what clients sent, what was dropped and why
    /panda/camera/NAME/image, .../calibration       the cameras, when any publishes (sim.faces.camera_view)
    /log                  foxglove.Log              the process's warnings and the face's own events; its
                                                    first line names the layout file (config/foxglove/
                                                    panda-live.json) that opens every panel set up

all at ``rate`` Hz (default 30; info and stats at 1 Hz), each message's log time being the wall-clock
instant the robot handed the state over (a client's receive time minus it is the view's latency).

Clients may publish (``ClientPublish``, encoding ``json``; e.g. Foxglove's Teleop and Publish panels):

    /cmd_vel                Twist          -> lfd.VelocityCommand (source ``foxglove/teleop``) on
                                              ``<robot>/cmd/ee_velocity``, re-sent at ``command_rate``
                                              while the last twist is younger than ``hold`` s (1.1: the
                                              panel's default rate is 1 Hz); a zero twist stops at once
    /panda/episode/control  EpisodeControl -> ``<robot>/episode/control`` (the recorder answers)
    /panda/push             PushRequest    -> ``<robot>/cmd/push`` (``{}``: a default 30 N push)

Commands go through the robot's own command path (zenoh; a put on the robot's session reaches its own
subscriber), so its limits and ``--accept-source`` apply; the face also bounds them first.

Threads. The robot's tick thread only calls :meth:`LiveView.on_tick` (one tuple assignment, O(1)).
The view thread wakes at ``rate`` Hz, takes the newest state, computes the link poses on its own
*kinematic twin* (a second PyBullet DIRECT client: the tick thread's client is never touched from
here) and logs the channels (skipped while no client subscribes). The input thread takes client
messages from a bounded :class:`~sim.bus.boundary.Inbox` (the SDK's callback checks the size before
anything else), decodes them through :mod:`sim.bus.messages`, and publishes. Every refused message is
counted by reason (:class:`~sim.bus.boundary.DropLog`), logged (throttled) and shown on the stats channel.
``follow`` mode feeds the view from zenoh (``<robot>/state``, ``<robot>/wrench/external``) instead,
for a process without the robot in it (``serve start``, ``collect teleop --attach``).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sim.bus.boundary import DropLog, Inbox, throttle_library_log
from sim.bus.limits import VelocityLimiter, VelocityLimits
from sim.bus.messages import (
    LOG_TOPIC,
    MAX_PAYLOAD_BYTES,
    ROBOT_DESCRIPTION_TOPIC,
    TF_TOPIC,
    FOXGLOVE_TELEOP_SOURCE,
    WORLD_FRAME,
    EpisodeControl,
    Keys,
    MessageError,
    PushRequest,
    RobotState,
    Twist,
    VelocityCommand,
    WrenchStamped,
    parse_json,
    schema_of,
    stamp,
    topic,
    vec3,
)
from sim.faces.meshes import PandaAssets, robot_description

log = logging.getLogger("sim.faces.foxglove")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
CMD_VEL_TOPIC = "/cmd_vel"                  # Foxglove's Teleop panel publishes here by default
MAX_CLIENT_MESSAGE = 4096                   # bytes: a Twist is ~100
MAX_CLIENT_CHANNELS = 64                    # advertised client channels remembered (over all clients)
DEFAULT_PUSH = (0.0, 30.0, 0.0)             # N: what an empty push request applies
PATH_SECONDS = 20.0                         # s of end-effector path shown
PATH_STEP = 0.001                           # m between the path's points (the scene's bulk: 24 B a point a frame)
LAYOUT_FILE = Path(__file__).resolve().parents[2] / "config" / "foxglove" / "panda-live.json"
SUBPROTOCOL = "foxglove.sdk.v1"             # the only one foxglove-sdk's server speaks (no setting for others)
HANDSHAKE_NOTE = (f"this view speaks the WebSocket subprotocol {SUBPROTOCOL} only: a client that offers only "
                  "the older foxglove.websocket.v1 (Foxglove Studio and Lichtblick releases before they added "
                  f"{SUBPROTOCOL}) is refused with HTTP 400; a recent Foxglove or Lichtblick connects")
FRAME_CPU_SHARE = 0.2                       # of a core the view's frames may take (30 Hz at 6.7 ms a frame): past it, fewer


class FaceError(ValueError):
    """A face that cannot start (e.g. its port is taken); the message is one line."""


def parse_endpoint(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host 127.0.0.1 unless given; port 0 picks a free one."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
        if not 0 <= p <= 65535:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT, got {text!r}") from None
    return host, p


def add_foxglove_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--foxglove", type=parse_endpoint, default=None, metavar="[HOST:]PORT",
                        help="serve a live view (and teleoperation from Foxglove's Teleop panel) over "
                             "Foxglove's WebSocket protocol on HOST:PORT (host default 127.0.0.1)")


@dataclass(frozen=True)
class FoxgloveSettings:
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    rate: float = 30.0              # Hz of the scene, tf, pose, state and metrics channels
    command_rate: float = 100.0     # Hz at which a fresh twist is re-sent as a command
    # s a twist stays in force: the Teleop panel re-publishes while a button is pressed, at 1 Hz unless set
    # higher; a zero twist (its stop button, "stop on release") ends the motion at once
    hold: float = 1.1
    source: str = FOXGLOVE_TELEOP_SOURCE
    limits: VelocityLimits = VelocityLimits()
    inbox: int = 256                # client messages waiting for the input thread
    name: str = "lfd-panda"


@dataclass
class Overlay:
    """What the view draws besides the arm, and the numbers it plots (all optional)."""

    target: np.ndarray | None = None                  # (3,) world: the goal, or the cycle's centre
    path: np.ndarray | None = None                    # (N, 3) world: reference path or learned cycle
    path_label: str = "reference path"
    periodic: bool = False                            # distance is to ``path`` (the cycle), not ``target``
    lyapunov: Callable[[np.ndarray], float] | None = None     # V(x) of the served model, x world (3,)
    info: Callable[[], dict | None] | None = None     # the policy's info; polled once a second
    recording: Callable[[], bool] | None = None       # an episode is being recorded

    def distance(self, x: np.ndarray) -> float | None:
        if self.periodic and self.path is not None and len(self.path):
            return float(np.min(np.linalg.norm(self.path - x, axis=1)))
        if self.target is not None:
            return float(np.linalg.norm(np.asarray(self.target) - x))
        return None


def task_overlay(task: str | None) -> Overlay:
    """The target and first reference path of ``task`` (None: nothing to draw)."""
    if task is None:
        return Overlay()
    from sim.world.tasks import get_task

    spec = get_task(task)
    path = spec.demo_paths(1, np.random.default_rng(0))[0][1]
    return Overlay(target=np.asarray(spec.target, dtype=float), path=np.asarray(path, dtype=float),
                   periodic=spec.periodic)


def policy_info_query(session: Any, keys: Keys, timeout: float = 0.5) -> Callable[[], dict | None]:
    """A poll of the policy's info queryable (``<robot>/policy/info``); None while none answers."""
    from sim.bus.transport import query_json

    def poll() -> dict | None:
        try:
            return query_json(session, keys.policy_info, timeout, max_bytes=MAX_PAYLOAD_BYTES)
        except TimeoutError:
            return None
        except MessageError as e:
            log.warning("%s", e)
        except Exception as e:  # a closed session: nothing to show
            log.debug("policy info: %s", e)
        return None
    return poll


# ---------------------------------------------------------------- geometry of the drawing
def _quat_from_z(d: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation (x, y, z, w) taking +z onto unit vector ``d``."""
    return _quat_between(np.array([0.0, 0.0, 1.0]), d)


def _quat_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the URDF rotation rpy (fixed axes x, then y, then z)."""
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def _quat_between(a: np.ndarray, d: np.ndarray) -> tuple[float, float, float, float]:
    c = float(np.dot(a, d))
    if c < -0.999999:      # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return float(axis[0]), float(axis[1]), float(axis[2]), 0.0
    x, y, z = np.cross(a, d)
    q = np.array([x, y, z, 1.0 + c])
    q /= np.linalg.norm(q)
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


class _LogTap(logging.Handler):
    """Forwards the process's log records (INFO and above) to the view's ``/log`` channel: a bounded
    deque, drained by the view thread (the logging thread never waits on the face)."""

    def __init__(self, capacity: int = 256):
        super().__init__(logging.INFO)
        self.records: deque = deque(maxlen=capacity)

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith("sim.faces.foxglove") and record.levelno < logging.WARNING:
            return
        self.records.append((record.created, record.levelno, record.getMessage()[:1000], record.name,
                             record.pathname, record.lineno))


_LEVELS = {logging.DEBUG: "Debug", logging.INFO: "Info", logging.WARNING: "Warning", logging.ERROR: "Error",
           logging.CRITICAL: "Fatal"}


# ---------------------------------------------------------------- the face
class LiveView:
    """The Foxglove face of robot ``keys.robot`` on an open zenoh ``session`` (see the module doc).

    Feed it with :meth:`on_tick` from the robot's tick thread, or call :meth:`follow` to feed it
    from zenoh. ``close`` stops the server and the threads.
    """

    name = "foxglove"          # its statistics in the robot's summary

    def __init__(self, session: Any, keys: Keys, settings: FoxgloveSettings = FoxgloveSettings(),
                 overlay: Overlay | None = None):
        import foxglove
        from foxglove import channels as fch
        from foxglove.websocket import Capability, ServerListener

        self.session, self.keys, self.settings = session, keys, settings
        self.overlay = overlay or Overlay()
        self.drops = DropLog(log, reasons=("oversize", "overflow", "malformed", "unknown topic", "unknown channel",
                                           "encoding", "channels"))
        self.received = 0
        self.commands = 0
        self._latest: tuple[int, RobotState, np.ndarray] | None = None   # (wall ns, state, push): the hand-over
        self._stop = threading.Event()
        self._inbox = Inbox(self.drops, max_bytes=MAX_CLIENT_MESSAGE, capacity=settings.inbox,
                            budget=settings.inbox * MAX_CLIENT_MESSAGE,
                            size_of=lambda m: len(m[2]), key_of=lambda m: f"client {m[0]} channel {m[1]}")
        self._channels: dict[tuple[int, int], tuple[str, str]] = {}     # (client, channel) -> (topic, encoding)
        self._channels_lock = threading.Lock()
        self._twist: tuple[float, np.ndarray, np.ndarray] | None = None
        self._commanded = 0.0          # m/s this face commands now (for the metrics)
        self._push_count = 0
        self._followers: dict[str, Any] = {}     # key -> subscriber (follow)
        self.ctx = foxglove.Context()
        k = keys

        def json_channel(name: str, schema_name: str):
            schema = foxglove.Schema(name=schema_name, encoding="jsonschema",
                                     data=json.dumps(schema_of(schema_name)).encode())
            return foxglove.Channel(name, schema=schema, message_encoding="json", context=self.ctx)

        self.ch_scene = fch.SceneUpdateChannel(f"/{k.robot}/scene", context=self.ctx)
        self.ch_tf = fch.FrameTransformsChannel(TF_TOPIC, context=self.ctx)
        self.ch_pose = fch.PoseInFrameChannel(topic(k.ee_pose), context=self.ctx)
        self.ch_log = fch.LogChannel(LOG_TOPIC, context=self.ctx)
        self.ch_state = json_channel(topic(k.state), RobotState.SCHEMA_NAME)
        self.ch_metrics = json_channel(f"/{k.robot}/metrics", "lfd.LiveMetrics")
        self.ch_wrench = json_channel(topic(k.wrench_external), WrenchStamped.SCHEMA_NAME)
        self.ch_info = json_channel(topic(k.policy_info), "lfd.PolicyInfo")
        self.ch_stats = json_channel(f"/{k.robot}/teleop/stats", "lfd.FaceStats")
        self.ch_urdf = json_channel(ROBOT_DESCRIPTION_TOPIC, "std_msgs/msg/String")
        self.assets = PandaAssets()            # the link meshes, fetched by viewers through the server
        from sim.faces.camera_view import CameraChannels
        self._cameras = CameraChannels(session, k, self.ctx, self.ch_tf, self.drops)   # images, if any camera sends
        self.client_topics = {CMD_VEL_TOPIC: self._on_twist, topic(k.episode_control): self._on_episode,
                              f"/{k.robot}/push": self._on_push}

        view = self

        class Listener(ServerListener):
            def on_subscribe(self, client, channel) -> None:
                # latched: a new subscriber gets the URDF and the greeting (which names the layout) next frame
                if channel.topic == ROBOT_DESCRIPTION_TOPIC:
                    view._urdf_due = True
                elif channel.topic == view.ch_scene.topic():
                    view._links_due = True
                elif channel.topic == LOG_TOPIC:
                    view._hello_due = True

            def on_client_advertise(self, client, channel) -> None:
                with view._channels_lock:
                    if len(view._channels) >= MAX_CLIENT_CHANNELS:
                        view.drops.drop("channels", f"client {client.id}: more than {MAX_CLIENT_CHANNELS} "
                                                    f"client channels; {channel.topic[:80]!r} ignored")
                        return
                    view._channels[(client.id, channel.id)] = (str(channel.topic)[:200], str(channel.encoding))

            def on_client_unadvertise(self, client, client_channel_id: int) -> None:
                with view._channels_lock:
                    view._channels.pop((client.id, client_channel_id), None)

            def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
                view._inbox((client.id, client_channel_id, data))      # size cap first, then a bounded queue

        # the SDK logs a line per bad client request (5000 unknown channel ids in one subscribe: 5000 lines):
        # throttled like our own drops, and its bare "handshake failed" says what is refused
        throttle_library_log("foxglove", explain={"handshake failed": HANDSHAKE_NOTE})
        try:
            self.server = foxglove.start_server(
                name=settings.name, host=settings.host, port=settings.port,
                capabilities=[Capability.ClientPublish], supported_encodings=["json"],
                server_listener=Listener(), asset_handler=self.assets, context=self.ctx)
        except Exception as e:     # the SDK's own error type: a port in use, a host not of this machine
            raise FaceError(f"Foxglove view: cannot listen on {settings.host}:{settings.port} ({e})") from None
        self.port = self.server.port
        if not _is_loopback(settings.host):
            log.warning("Foxglove view listens on %s:%d: anyone who reaches it can drive the arm "
                        "(within the robot's limits)", settings.host, self.port)
        self._twin = None           # made at the first frame (see _twin_of)
        self._urdf = json.dumps({"data": robot_description()}).encode()
        self._urdf_due = self._hello_due = self._links_due = True
        self.frames, self.frame_cpu = 0, 0.0      # frames drawn; a frame's thread CPU (s, averaged)
        self._tap = _LogTap()
        logging.getLogger().addHandler(self._tap)
        self._cmd_pub = session.declare_publisher(k.cmd_ee_velocity)
        self._threads = [threading.Thread(target=self._view_loop, name="foxglove-view", daemon=True),
                         threading.Thread(target=self._input_loop, name="foxglove-input", daemon=True)]
        if self.overlay.info is not None:
            self._threads.append(threading.Thread(target=self._info_loop, name="foxglove-info", daemon=True))
        for t in self._threads:
            t.start()
        log.info("Foxglove live view on ws://%s:%d (open it in Foxglove: Open connection -> Foxglove WebSocket)",
                 settings.host, self.port)

    # ------------------------------------------------------------ feeding
    def on_tick(self, state: RobotState, push: np.ndarray) -> None:
        """The tick thread's hand-over: O(1), never blocks (the view takes the newest at its rate)."""
        self._latest = (time.time_ns(), state, push)

    def follow(self) -> None:
        """Feed the view from zenoh instead: ``<robot>/state/sampled`` (50 Hz, enough for 30 Hz frames) and
        ``<robot>/wrench/external`` samples are kept newest-only by the callback and decoded by the view
        thread at its rate. ``<robot>/state`` (1 kHz) is followed too until a well-formed sampled state comes:
        a robot that publishes no sampled states is still shown, and ours is not sent every state."""
        newest: dict[str, Any] = {}

        def keep(sample) -> None:
            newest[str(sample.key_expr)] = (time.time_ns(), sample)
        self._newest = newest
        self._followers = {key: self.session.declare_subscriber(key, keep)
                           for key in (self.keys.state_sampled, self.keys.state, self.keys.wrench_external)}

    def _followed(self, last_push: np.ndarray) -> tuple[int, RobotState, np.ndarray] | None:
        """The newest push and state (a sampled one first: it is never more than 20 ms older), or None."""
        k, newest = self.keys, self._newest
        sampled, every = newest.pop(k.state_sampled, None), newest.pop(k.state, None)
        wrench = newest.pop(k.wrench_external, None)
        push = last_push
        if wrench is not None:
            try:
                push = np.asarray(WrenchStamped.decode(wrench[1].payload.to_bytes(), k.wrench_external).force)
            except MessageError as e:
                self.drops.drop("malformed", str(e))
        for item in (sampled, every):
            if item is None:
                continue
            try:
                state = RobotState.decode(item[1].payload.to_bytes(), str(item[1].key_expr))
            except MessageError as e:
                self.drops.drop("malformed", str(e))
                continue
            if item is sampled and k.state in self._followers:
                self._unfollow(k.state)      # the robot sends the view's rate: no need of every state
            return item[0], state, push
        return None

    def _unfollow(self, key: str) -> None:
        try:
            self._followers.pop(key).undeclare()
        except Exception as e:           # a session closing under us: the view is stopping anyway
            log.debug("undeclaring the subscriber of %s: %s", key, e)

    def following(self) -> list[str]:
        """The keys this view follows now (``follow``)."""
        return sorted(self._followers)

    # ------------------------------------------------------------ view thread
    def _view_loop(self) -> None:
        """Frames at ``rate`` Hz, or slower: the period stretches so that the frames take at most
        ``FRAME_CPU_SHARE`` of a core (their thread CPU, averaged): on a busy machine, or with a scene that
        costs more, the view gives up frames, not the robot's ticks (it shares their process and its GIL)."""
        period = min_period = 1.0 / self.settings.rate
        path: deque = deque(maxlen=int(PATH_SECONDS * self.settings.rate))
        last_seq, last_static, last_stats = -1, 0.0, 0.0
        push = np.zeros(3)
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:     # a frame more than a period late: start the schedule afresh,
                next_t = time.monotonic()   # a shorter slip is caught up so the rate stays `rate`
            try:
                item = self._followed(push) if self._followers else self._latest
                now = time.monotonic()
                if now - last_stats >= 1.0:
                    self._log_stats()
                    last_stats = now
                self._latched()
                self._drain_log()
                self._cameras.publish()
                if item is None or item[1].seq == last_seq:
                    continue
                wall_ns, state, push = item
                last_seq = state.seq
                if not path or math.dist(path[-1], state.ee_position) > PATH_STEP:   # a still arm adds nothing
                    path.append(tuple(state.ee_position))
                if now - last_static >= 1.0:
                    static = True
                    last_static = now
                else:
                    static = False
                cpu0 = time.thread_time()
                self._publish(wall_ns, state, np.asarray(push, dtype=float), path, static)
                self.frame_cpu = 0.8 * self.frame_cpu + 0.2 * (time.thread_time() - cpu0)
                period = max(min_period, self.frame_cpu / FRAME_CPU_SHARE)
                self.frames += 1
            except Exception:     # a slip in drawing must not end the view; logged with its traceback
                log.exception("live view: frame failed")

    def stats(self) -> dict:
        """Frames drawn, the frame rate the CPU budget allows now, a frame's thread CPU (ms, averaged)."""
        return {"frames": self.frames, "frame_cpu_ms": 1e3 * self.frame_cpu,
                "rate_hz": min(self.settings.rate, FRAME_CPU_SHARE / self.frame_cpu) if self.frame_cpu > 0
                else self.settings.rate}

    def _publish(self, wall_ns: int, state: RobotState, push: np.ndarray, path: deque, static: bool) -> None:
        from foxglove.messages import (FrameTransform, FrameTransforms, Pose, PoseInFrame, Quaternion,
                                       Timestamp, Vector3)

        ts = stamp(state.t)
        stamp_fx = Timestamp(ts["sec"], ts["nsec"])
        x = np.asarray(state.ee_position, dtype=float)
        if self.ch_scene.has_sinks() or self.ch_tf.has_sinks():
            poses = self._twin_of().poses(state.q)
            if self.ch_scene.has_sinks():
                self.ch_scene.log(self._scene(stamp_fx, poses, x, push, path, static), log_time=wall_ns)
            if self.ch_tf.has_sinks():
                self.ch_tf.log(FrameTransforms(transforms=[
                    FrameTransform(timestamp=stamp_fx, parent_frame_id=p, child_frame_id=c,
                                   translation=Vector3(x=t[0], y=t[1], z=t[2]),
                                   rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3]))
                    for p, c, t, r in self._twin.transforms(poses)]), log_time=wall_ns)
        o = state.ee_orientation
        self.ch_pose.log(PoseInFrame(timestamp=stamp_fx, frame_id=state.frame_id, pose=Pose(
            position=Vector3(x=x[0], y=x[1], z=x[2]), orientation=Quaternion(x=o[0], y=o[1], z=o[2], w=o[3]))),
            log_time=wall_ns)
        self.ch_state.log(state.encode(), log_time=wall_ns)
        if self.ch_wrench.has_sinks():
            self.ch_wrench.log(WrenchStamped(t=state.t, force=push.tolist(), source="push").encode(), log_time=wall_ns)
        if self.ch_metrics.has_sinks():
            ov = self.overlay
            lyap = None
            if ov.lyapunov is not None:
                v = float(ov.lyapunov(x))
                lyap = v if math.isfinite(v) else None
            metrics = {"timestamp": ts, "speed": float(np.linalg.norm(state.ee_linear_velocity)),
                       "commanded_speed": self._commanded, "push_force": float(np.linalg.norm(push)),
                       "recording": bool(ov.recording()) if ov.recording is not None else False}
            distance = ov.distance(x)
            if distance is not None:            # unknown numbers are left out (one type per field)
                metrics["distance"] = distance
            if lyap is not None:
                metrics["lyapunov"] = lyap
            self.ch_metrics.log(json.dumps(metrics).encode(), log_time=wall_ns)

    def _scene(self, ts, poses, x: np.ndarray, push: np.ndarray, path: deque, static: bool):
        from foxglove.messages import (ArrowPrimitive, Color, CubePrimitive, LinePrimitive, Point3, Pose,
                                       Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Vector3)

        def pose(p, q=(0.0, 0.0, 0.0, 1.0)) -> Pose:
            return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))

        entities = [SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="ee_path", lines=[LinePrimitive(
                        thickness=0.004, points=[Point3(x=p[0], y=p[1], z=p[2]) for p in path],
                        color=Color(r=0.1, g=0.5, b=1.0, a=1.0))] if len(path) > 1 else [])]
        f = float(np.linalg.norm(push))
        arrows = []
        if f > 1e-6:
            u = push / f
            length = 0.1 + 0.004 * f              # 10 cm + 4 mm per newton, ending at the end effector
            arrows.append(ArrowPrimitive(pose=pose(x - u * length, _quat_between(np.array([1.0, 0.0, 0.0]), u)),
                                         shaft_length=0.75 * length, shaft_diameter=0.012,
                                         head_length=0.25 * length, head_diameter=0.03,
                                         color=Color(r=1.0, g=0.3, b=0.1, a=1.0)))
        entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="push", arrows=arrows))
        if self._links_due:          # once per new subscriber: they stay (and follow /tf) until replaced
            self._links_due = False
            entities.extend(self._links(ts))
        if static:
            from sim.world.scene import TABLE_CENTER, TABLE_HALF_EXTENTS

            ov = self.overlay
            entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="table", cubes=[CubePrimitive(
                pose=pose(TABLE_CENTER), size=Vector3(x=2 * TABLE_HALF_EXTENTS[0], y=2 * TABLE_HALF_EXTENTS[1],
                                                      z=2 * TABLE_HALF_EXTENTS[2]),
                color=Color(r=0.62, g=0.5, b=0.38, a=1.0))]))
            target = []
            if ov.target is not None:
                target = [SpherePrimitive(pose=pose(ov.target), size=Vector3(x=0.03, y=0.03, z=0.03),
                                          color=Color(r=0.9, g=0.15, b=0.15, a=0.9))]
            lines = []
            if ov.path is not None and len(ov.path) > 1:
                pts = ov.path[:: max(1, len(ov.path) // 400)]
                lines = [LinePrimitive(thickness=0.003, points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                                                              for p in pts],
                                       color=Color(r=0.2, g=0.8, b=0.3, a=0.9))]
            entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="target", spheres=target, lines=lines))
        return SceneUpdate(entities=entities)

    def _links(self, ts) -> list:
        """The Panda's own meshes, one entity per link in its /tf frame (``frame_locked``: they follow the
        frame as /tf moves it, so they are sent once to each new subscriber, not every frame: a viewer
        rebuilds a model it is sent again); the viewer fetches each mesh once by its ``package://`` URI
        from this server (:class:`~sim.faces.meshes.PandaAssets`)."""
        from foxglove.messages import ModelPrimitive, Pose, Quaternion, SceneEntity, Vector3

        out = []
        for lv in self.assets.visuals:
            q = _quat_from_rpy(*lv.rpy)
            out.append(SceneEntity(timestamp=ts, frame_id=lv.link, id=f"link/{lv.link}", frame_locked=True,
                                   models=[ModelPrimitive(
                                       pose=Pose(position=Vector3(x=lv.xyz[0], y=lv.xyz[1], z=lv.xyz[2]),
                                                 orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])),
                                       scale=Vector3(x=1.0, y=1.0, z=1.0), url=lv.uri,
                                       media_type="model/gltf-binary")]))
        return out

    def _log_stats(self) -> None:
        stats = {"timestamp": stamp(time.time()), "received": self.received, "dropped": self.drops.counts(),
                 "commands": self.commands, "clients": len({c for c, _ in list(self._channels)})}
        self.ch_stats.log(json.dumps(stats).encode(), log_time=time.time_ns())

    def _latched(self) -> None:
        """What a subscriber gets once when it subscribes: the URDF, and the greeting on /log that names
        the layout file to open."""
        from foxglove.messages import Log, LogLevel, Timestamp

        if self._urdf_due and self.ch_urdf.has_sinks():
            self._urdf_due = False
            self.ch_urdf.log(self._urdf, log_time=time.time_ns())
        if self._hello_due and self.ch_log.has_sinks():
            self._hello_due = False
            s = stamp(time.time())
            self.ch_log.log(Log(timestamp=Timestamp(s["sec"], s["nsec"]), level=LogLevel.Info, name="lfd-panda",
                                message=greeting(self.keys.robot)), log_time=time.time_ns())

    def _drain_log(self) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        while self._tap.records:
            created, level, message, name, file, line = self._tap.records.popleft()
            s = stamp(created)
            self.ch_log.log(Log(timestamp=Timestamp(s["sec"], s["nsec"]),
                                level=getattr(LogLevel, _LEVELS.get(level, "Info")),
                                message=message, name=name, file=file, line=line), log_time=int(created * 1e9))

    def _info_loop(self) -> None:
        while not self._stop.wait(1.0):
            try:
                info = self.overlay.info()
                if info is not None:
                    self.ch_info.log(json.dumps(info, default=str).encode(), log_time=time.time_ns())
            except Exception:
                log.exception("live view: policy info failed")

    # ------------------------------------------------------------ input thread
    def _input_loop(self) -> None:
        period = 1.0 / self.settings.command_rate
        next_cmd = time.monotonic()
        seq = 0
        limiter = VelocityLimiter(self.settings.limits)     # the robot bounds it again, whoever sends
        while not self._stop.is_set():
            try:
                item = self._inbox.get(timeout=max(0.0, next_cmd - time.monotonic()))
            except queue.Empty:
                item = ()
            if item is None:
                return
            if item:
                try:
                    self._handle(*item[1])
                except Exception:   # the contract is MessageError only; anything else is still one bad message
                    self.drops.drop("malformed", "a client message broke its handler")
                    log.exception("live view: client message handler failed")
            now = time.monotonic()
            if now >= next_cmd:
                next_cmd = now + period
                twist = self._twist
                if twist is not None and now - twist[0] <= self.settings.hold:
                    v = limiter(twist[1], now)
                    self._cmd_pub.put(VelocityCommand(
                        t=time.time(), seq=seq, linear=v.tolist(), angular=limiter.angular(twist[2]).tolist(),
                        source=self.settings.source).encode())
                    self._commanded = float(np.linalg.norm(v))
                    seq += 1
                    self.commands += 1
                else:
                    self._commanded = 0.0

    def _handle(self, client: int, channel: int, data: bytes) -> None:
        self.received += 1
        with self._channels_lock:
            adv = self._channels.get((client, channel))
        if adv is None:
            self.drops.drop("unknown channel", f"client {client}: data on channel {channel}, never advertised")
            return
        name, encoding = adv
        handler = self.client_topics.get(name)
        if handler is None:
            self.drops.drop("unknown topic", f"client {client}: {name[:80]!r} is not one this view accepts "
                                             f"({', '.join(self.client_topics)})")
            return
        if encoding != "json":
            self.drops.drop("encoding", f"client {client}: {name} in encoding {encoding[:40]!r}, expected json")
            return
        try:
            handler(data, name)
        except MessageError as e:
            self.drops.drop("malformed", f"client {client}: {e}")

    def _on_twist(self, data: bytes, where: str) -> None:
        tw = Twist.decode(data, where, MAX_CLIENT_MESSAGE)
        self._twist = (time.monotonic(), np.asarray(tw.linear, dtype=float), np.asarray(tw.angular, dtype=float))

    def _on_episode(self, data: bytes, where: str) -> None:
        ctl = EpisodeControl.decode(data, where, MAX_CLIENT_MESSAGE)
        self.session.put(self.keys.episode_control, ctl.encode())
        log.info("episode %s requested from Foxglove", ctl.action)

    def _on_push(self, data: bytes, where: str) -> None:
        d = parse_json(data, where, MAX_CLIENT_MESSAGE)
        if isinstance(d, dict) and "force" not in d:         # {} : the default push
            d = {**d, "force": vec3(DEFAULT_PUSH)}
        self._push_count += 1
        if isinstance(d, dict):
            d.setdefault("label", f"foxglove push {self._push_count}")
            d["source"] = self.settings.source
        req = PushRequest.decode(json.dumps(d), where, MAX_CLIENT_MESSAGE)
        self.session.put(self.keys.cmd_push, req.encode())

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        self._stop.set()
        self._inbox.close()
        for t in self._threads:
            t.join(5)
        logging.getLogger().removeHandler(self._tap)
        self._cameras.close()
        for key in list(self._followers):
            self._unfollow(key)
        try:
            self._cmd_pub.undeclare()
        except Exception:
            pass
        self.server.stop()
        if self._twin is not None:
            self._twin.close()

    def _twin_of(self):
        """The kinematic twin, made on the first frame: a frame follows the robot's first state, so a
        ``--gui`` robot's window is connected first (PyBullet's GUI client answers
        ``getDebugVisualizerCamera`` with zeros when a DIRECT client was connected before it)."""
        if self._twin is None:
            from sim.world.panda import KinematicTwin

            self._twin = KinematicTwin()
        return self._twin

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def watch_robot(session: Any, keys: Keys, endpoint: tuple[str, int], overlay: Overlay,
                limits: VelocityLimits, stop: threading.Event) -> dict:
    """The live view of a robot running in another process, following it over zenoh (``sim view``),
    until ``stop`` is set; returns the view's counts. Teleoperation from Foxglove goes out on the
    robot's command key as from the robot's own view (the robot bounds it either way)."""
    if overlay.info is None:
        overlay.info = policy_info_query(session, keys)
    with LiveView(session, keys, FoxgloveSettings(host=endpoint[0], port=endpoint[1], limits=limits),
                  overlay) as view:
        view.follow()
        # in slices, not one wait: a stop signal that lands on a thread started before the process blocked
        # it (OpenBLAS's, at numpy's import) reaches Python's handler only when the main thread runs
        while not stop.wait(0.2):
            pass
        return {**view.stats(), "following": view.following(), "dropped": view.drops.counts()}


def greeting(robot: str) -> str:
    """The first /log line of the view: what it is and the layout that shows it."""
    return (f"lfd-panda live view of robot {robot}. Layout with every panel set up: {LAYOUT_FILE} "
            "(Lichtblick or Foxglove: Layouts -> Import from file)")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def robot_face(endpoint: tuple[str, int], overlay: Overlay | None = None,
               limits: VelocityLimits = VelocityLimits(), **kw: Any) -> Callable:
    """A :data:`sim.faces.FaceFactory`: the live view of an in-process robot node."""
    def make(session, node, stop) -> LiveView:
        ov = overlay or Overlay()
        if ov.info is None:
            ov.info = policy_info_query(session, node.keys)
        return LiveView(session, node.keys, FoxgloveSettings(host=endpoint[0], port=endpoint[1], limits=limits,
                                                             **kw), ov)
    return make
