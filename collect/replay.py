"""``collect replay run.mcap [--episode N] [--speed S]``: an episode's recorded commands, sent to a robot again.

The commands go where every command goes — ``<robot>/cmd/ee_velocity`` (``lfd.VelocityCommand``, source
``replay``) — so the robot's speed and acceleration limits, its deadline and ``--accept-source`` apply
as to any other sender. The robot is the one this command starts at the episode's first end-effector
position, in lockstep (each tick waits for the command answering its state: the replay's physics depends
on the commands only, never on how busy the machine is); or with ``attach`` a robot already running
(``sim run``), first driven to that position by bounded velocity commands (a proportional approach, at
most ``APPROACH_SPEED``), then sent the commands on its own clock.

What is sent: at recorded time ``r`` after the episode's start — robot time x ``speed`` — the command in
force then (the latest at or before ``r``, zero when older than the robot's 50 ms deadline, as the robot
applied it), its twist times ``speed``: the same path, faster or slower (the robot's limits bound the
result). A recording without
commands (kinesthetic teaching: a hand moved the arm) replays the arm's measured twist at each state
sample instead, and says so. Gaps between recorded commands are kept: past the robot's 50 ms deadline
it holds still, as it did when recorded.

The replayed path is compared with the recorded one: the end-effector positions the robot published
during the replay, at the recorded instants (time-aligned; replay time scaled by ``speed``), and each
replayed point's distance to the recorded path (shape only): mean and max, in metres
(:class:`ReplaySummary`). ``record`` writes the replay itself to an MCAP recording (one episode).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collect.mcap_io import RecordingError
from collect.reader import complete_scan, recording_from_scan
from sim.bus.limits import VelocityLimits
from sim.bus.messages import REPLAY_SOURCE as SOURCE
from sim.bus.messages import EpisodeEvent, Keys, MessageError, RobotState, VelocityCommand, topic
from sim.bus.transport import ZenohOptions, open_session

log = logging.getLogger("collect.replay")
APPROACH_SPEED = 0.1          # m/s: an attached robot is driven to the episode's start at most this fast
APPROACH_GAIN = 2.0           # 1/s
APPROACH_TOLERANCE = 0.002    # m
APPROACH_TIMEOUT = 30.0       # s
SETTLE_S = 0.3                # s of holding still before and after the episode's commands
MAX_STATES = 2_000_000        # states kept for the comparison (~33 min at 1 kHz)
COMMAND_DEADLINE = 0.05       # s: the robot's --deadline (sim.node.NodeSettings.deadline)
KEEPALIVE = 0.01              # s between re-sends of a command still in force


@dataclass
class ReplaySummary:
    path: Path
    episode: int
    commands: int
    source: str                    # "commands" | "measured twist"
    duration_s: float              # of the recorded episode
    speed: float
    mean_m: float                  # time-aligned distance, replayed vs recorded end-effector position
    max_m: float
    path_mean_m: float             # distance of each replayed point to the recorded path
    path_max_m: float
    final_m: float                 # recorded final position to where the replay settled
    start_m: float = 0.0           # recorded first position to the replay's first
    above_limit: int = 0           # twists sent faster than the robot's default speed limit (it bounds them)
    out: Path | None = None

    def describe(self) -> str:
        mm = lambda v: f"{1e3 * v:.1f} mm"  # noqa: E731
        return (f"{self.path}: replayed episode {self.episode} from {mm(self.start_m)} off its start "
                f"({self.duration_s:.2f} s, {self.commands} "
                f"{'recorded commands' if self.source == 'commands' else 'measured twists (no commands recorded)'}"
                f", speed {self.speed:g}x): end-effector path vs recorded: mean {mm(self.mean_m)}, max "
                f"{mm(self.max_m)} time-aligned; to the recorded path mean {mm(self.path_mean_m)}, max "
                f"{mm(self.path_max_m)}; settled {mm(self.final_m)} from the recorded end"
                + (f"; {self.above_limit} of {self.commands} twists above the robot's {VelocityLimits.max_speed:g} m/s "
                   f"limit (it bounded them: try --speed {0.5 * min(1.0, self.speed):g})" if self.above_limit else "")
                + (f"; replay recorded to {self.out}" if self.out else ""))


def path_distances(t_rec: np.ndarray, x_rec: np.ndarray, t_rep: np.ndarray, x_rep: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(time-aligned distances at the recorded instants, distances of replayed points to the recorded path).

    Both paths are on one time axis (seconds from their starts, the replay's already scaled by speed);
    the replayed position at a recorded instant is interpolated; the path distance is to the nearest
    recorded segment."""
    x_at = np.column_stack([np.interp(t_rec, t_rep, x_rep[:, j]) for j in range(3)])
    aligned = np.linalg.norm(x_at - x_rec, axis=1)
    a, b = x_rec[:-1], x_rec[1:]
    ab = b - a
    ab2 = np.maximum((ab * ab).sum(axis=1), 1e-18)
    to_path = np.empty(len(x_rep))
    for i, p in enumerate(x_rep):
        u = np.clip(((p - a) * ab).sum(axis=1) / ab2, 0.0, 1.0)
        to_path[i] = np.min(np.linalg.norm(a + u[:, None] * ab - p, axis=1))
    return aligned, to_path


def episode_plan(path: str | Path, episode: int | None) -> tuple[object, object, np.ndarray, np.ndarray, str]:
    """(recording, episode, command times from the episode start, twists (N, 6), source) of the episode
    to replay (default: the first complete one)."""
    scan = complete_scan(path, drop_data=lambda t: "/camera/" in t)
    rec = recording_from_scan(scan)
    where = str(rec.path)
    done = [e for e in rec.episodes if e.complete]
    if episode is None:
        if not done:
            raise RecordingError(f"{where}: no complete episode to replay ({len(rec.episodes)} episode(s))")
        ep = done[0]
    else:
        found = [e for e in rec.episodes if e.index == episode]
        if not found:
            raise RecordingError(f"{where}: no episode {episode} (episodes: {[e.index for e in rec.episodes]})")
        ep = found[-1]
        if not ep.complete:
            log.warning("%s: episode %d is %s; replaying it anyway", where, episode, ep.status)
    if ep.t.size < 2:
        raise RecordingError(f"{where}: episode {ep.index} has {ep.t.size} state sample(s): nothing to replay")
    keys = Keys(rec.run.robot)
    name = topic(keys.cmd_ee_velocity)
    t0, t1 = float(ep.t[0]), float(ep.t[-1])
    ts, tw = [], []
    for m in scan.messages:
        t = m.log_time * 1e-9
        if scan.topic_of(m) == name and t0 <= t <= t1:
            try:
                c = VelocityCommand.decode(m.data, name)
            except MessageError as e:
                raise RecordingError(f"{where}: malformed command at t={t:.3f}s ({e})") from None
            ts.append(t - t0)
            tw.append([*c.linear, *c.angular])
    if ts:
        order = np.argsort(ts, kind="stable")
        return rec, ep, np.asarray(ts)[order], np.asarray(tw).reshape(-1, 6)[order], "commands"
    # kinesthetic: the demonstrated motion itself, as the twist to command at each state sample
    return rec, ep, ep.t - t0, np.hstack([ep.ee_velocity, ep.ee_angular_velocity]), "measured twist"


def replay(path: str | Path, episode: int | None = None, speed: float = 1.0, *, attach: bool = False,
           record: str | Path | None = None, zenoh_options: ZenohOptions | None = None,
           stop: threading.Event | None = None, robot: str | None = None) -> ReplaySummary:
    """Replay an episode of recording ``path`` (module docstring); returns the comparison."""
    if not (isinstance(speed, (int, float)) and 0.1 <= speed <= 10.0):
        raise RecordingError(f"--speed must be in [0.1, 10], got {speed}")
    if record is not None and Path(record).exists():
        raise RecordingError(f"{record}: already exists; choose another file for the replay's recording")
    rec, ep, t_cmd, twist, source = episode_plan(path, episode)
    keys = Keys(robot or rec.run.robot)
    stop = stop or threading.Event()
    states: deque = deque(maxlen=MAX_STATES)
    with open_session(zenoh_options, stop) as session:
        sub = session.declare_subscriber(keys.state, lambda s: states.append(s.payload.to_bytes()))
        pub = session.declare_publisher(keys.cmd_ee_velocity)
        node_thread, writer, recorder = None, None, None
        robot_stop = threading.Event()

        def episode_event(event: str) -> None:
            if recorder is not None:
                session.put(keys.episode, EpisodeEvent(t=0.0, episode=0, event=event, task=rec.run.task,
                                                       note=f"replay of {path} episode {ep.index}").encode())
        try:
            if not attach:
                node_thread = _start_robot(session, keys, ep.ee_position[0], robot_stop)
            _wait_state(states, keys, stop, 60.0)
            if record is not None:
                writer, recorder = _start_recording(record, rec.run, session, keys)
            if attach:
                _approach(pub, states, keys, ep.ee_position[0], stop)
                _hold(pub, SETTLE_S, stop)
                states.clear()
                episode_event("start")
                _send(pub, t_cmd / speed, twist * speed, np.append(np.diff(t_cmd), np.inf), states, keys, stop)
                _hold(pub, SETTLE_S, stop)
                replayed = [RobotState.decode(p, keys.state) for p in list(states)]
            else:
                replayed = _lockstep(pub, states, keys, t_cmd, twist, source, speed, float(ep.t[-1] - ep.t[0]),
                                     stop, episode_event)
            episode_event("end")
            time.sleep(0.1)
        finally:
            sub.undeclare()
            pub.undeclare()
            robot_stop.set()
            if recorder is not None:
                recorder.close()
                writer.close()
            if node_thread is not None:
                node_thread.join(10)
    if len(replayed) < 2:
        raise RecordingError(f"no states from robot {keys.robot!r} during the replay")
    t_rep = np.array([s.t for s in replayed])
    x_rep = np.array([s.ee_position for s in replayed])
    t_rep = (t_rep - t_rep[0]) * speed                  # on the recorded time axis
    x_rec, t_rec = ep.ee_position, ep.t - ep.t[0]
    settled = x_rep[-1]                                   # after the hold that follows the last command
    keep = t_rep <= t_rec[-1] + 1e-9
    aligned, to_path = path_distances(t_rec, x_rec, t_rep[keep], x_rep[keep])
    return ReplaySummary(path=Path(path), episode=ep.index, commands=len(t_cmd), source=source,
                         duration_s=float(t_rec[-1]), speed=speed, mean_m=float(aligned.mean()),
                         max_m=float(aligned.max()), path_mean_m=float(to_path.mean()), path_max_m=float(to_path.max()),
                         final_m=float(np.linalg.norm(settled - x_rec[-1])),
                         start_m=float(np.linalg.norm(x_rep[0] - x_rec[0])),
                         above_limit=int(np.sum(np.linalg.norm(twist[:, :3] * speed, axis=1) > VelocityLimits.max_speed)),
                         out=Path(record) if record is not None else None)


# ---------------------------------------------------------------- pieces
def _lockstep(pub, states: deque, keys: Keys, t_cmd: np.ndarray, twist: np.ndarray, source: str, speed: float,
              duration: float, stop: threading.Event, episode_event) -> list[RobotState]:
    """Answer each state of the lockstep robot with the twist in force at its instant: zeros for
    ``SETTLE_S``, the episode (recorded time = robot time x speed), zeros for ``SETTLE_S``. Returns the
    states of the episode and the settling after it. The robot's physics then depends on the commands
    only: the replay is the same on a busy machine as on an idle one."""
    if source == "commands":      # zero-order hold with the robot's deadline, as the robot applied them
        def at(r: float) -> np.ndarray:
            k = int(np.searchsorted(t_cmd, r, side="right")) - 1
            return twist[k] if k >= 0 and r - t_cmd[k] <= COMMAND_DEADLINE else np.zeros(6)
    else:                         # a measured twist: interpolated between its samples
        def at(r: float) -> np.ndarray:
            return np.array([np.interp(r, t_cmd, twist[:, j]) for j in range(6)])
    t0 = None
    seen = -1
    out: list[RobotState] = []
    started = False
    t_end = time.monotonic() + 60.0 + 5.0 * (duration / speed + 2 * SETTLE_S)
    while not stop.is_set():
        if time.monotonic() > t_end:
            raise RecordingError("the robot stopped answering during the replay")
        if not states:
            time.sleep(0.0002)
            continue
        s = RobotState.decode(states.popleft(), keys.state)
        if s.seq <= seen:
            continue                 # a re-published state already answered
        seen = s.seq
        t0 = s.t if t0 is None else t0
        tau = s.t - t0 - SETTLE_S
        if 0.0 <= tau and not started:
            started = True
            episode_event("start")
        tw = at(tau * speed) * speed if 0.0 <= tau <= duration / speed else np.zeros(6)
        pub.put(VelocityCommand(t=s.t, seq=s.seq, linear=tw[:3].tolist(), angular=tw[3:].tolist(),
                                source=SOURCE).encode())
        if tau >= 0.0:
            out.append(s)
        if tau > duration / speed + SETTLE_S:
            return out
    return out


def _start_robot(session, keys: Keys, start: np.ndarray, stop: threading.Event) -> threading.Thread:
    """A lockstep robot in this process, its end effector at ``start``: each tick waits for the command
    answering its state (the replay's), so the replay does not depend on how busy the machine is."""
    from sim.node import NodeSettings, RobotNode

    errors: list = []
    ready = threading.Event()

    def run() -> None:
        try:
            node = RobotNode(session, NodeSettings(robot=keys.robot, lockstep=True,
                                                   start_position=tuple(float(v) for v in start)))
        except Exception as e:     # an unreachable start: said by the caller
            errors.append(e)
            ready.set()
            return
        ready.set()
        try:
            node.run(stop)
        finally:
            node.world.close()

    t = threading.Thread(target=run, name="robot", daemon=True)
    t.start()
    ready.wait(60)
    if errors:
        raise RecordingError(f"the robot could not start at the episode's first position: {errors[0]}")
    return t


def _wait_state(states: deque, keys: Keys, stop: threading.Event, timeout: float) -> RobotState:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and not stop.is_set():
        if states:
            try:
                return RobotState.decode(states[-1], keys.state)
            except MessageError:
                pass
        time.sleep(0.02)
    raise RecordingError(f"no state from robot {keys.robot!r} on {keys.state} within {timeout:.0f} s "
                         "(is it running? pass --connect to reach it)")


def _command(pub, v, w=(0.0, 0.0, 0.0)) -> None:
    pub.put(VelocityCommand(t=time.time(), seq=0, linear=[float(x) for x in v], angular=[float(x) for x in w],
                            source=SOURCE).encode())


def _hold(pub, seconds: float, stop: threading.Event) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end and not stop.is_set():
        _command(pub, (0.0, 0.0, 0.0))
        time.sleep(0.01)


def _approach(pub, states: deque, keys: Keys, target: np.ndarray, stop: threading.Event) -> None:
    """Drive an attached robot to ``target`` with bounded proportional velocity commands."""
    t_end = time.monotonic() + APPROACH_TIMEOUT
    while not stop.is_set():
        x = np.asarray(_wait_state(states, keys, stop, 5.0).ee_position)
        e = np.asarray(target) - x
        d = float(np.linalg.norm(e))
        if d < APPROACH_TOLERANCE:
            return
        if time.monotonic() > t_end:
            raise RecordingError(f"the robot did not reach the episode's start within {APPROACH_TIMEOUT:.0f} s "
                                 f"({1e3 * d:.0f} mm away)")
        v = APPROACH_GAIN * e
        n = float(np.linalg.norm(v))
        _command(pub, v if n <= APPROACH_SPEED else v * (APPROACH_SPEED / n))
        time.sleep(0.01)


def _send(pub, t_send: np.ndarray, twist: np.ndarray, gaps: np.ndarray, states: deque, keys: Keys,
          stop: threading.Event) -> None:
    """Command ``k`` when the robot's clock (its newest state's time) reaches ``start + t_send[k]``: a robot
    that runs slower than real time (a busy machine) gets the commands at its own pace, as recorded.

    Where the recording had the next command within the robot's deadline (``gaps[k]``, recorded time),
    the command is re-sent every ``KEEPALIVE`` s until then, so a late delivery never makes the robot hold
    where it did not; a longer recorded gap is left alone: the robot holds still there, as it did."""
    start = _wait_state(states, keys, stop, 5.0).t
    for k, (t, tw) in enumerate(zip(t_send, twist)):
        _until(start + t, states, keys, stop)
        if stop.is_set():
            return
        _command(pub, tw[:3], tw[3:])
        if k + 1 < len(t_send) and gaps[k] <= COMMAND_DEADLINE:
            sent = t
            while not stop.is_set():
                now = _wait_state(states, keys, stop, 5.0).t - start
                if now >= t_send[k + 1] - KEEPALIVE:
                    break
                if now - sent >= KEEPALIVE:
                    _command(pub, tw[:3], tw[3:])
                    sent = now
                time.sleep(0.002)


def _until(when: float, states: deque, keys: Keys, stop: threading.Event) -> None:
    while not stop.is_set():
        now = _wait_state(states, keys, stop, 5.0).t
        if now >= when - 5e-4:
            return
        time.sleep(min(when - now, 0.002))


def _start_recording(out, run, session, keys: Keys):
    """A recorder of the replay (the teleoperation recorder: states, commands, one episode)."""
    from dataclasses import replace

    from collect.mcap_io import RecordingWriter
    from collect.teleop_recorder import TeleopRecorder

    writer = RecordingWriter(out, replace(run, source="teleop", rate=100.0,
                                          extra={**run.extra, "replay_of": str(run.task)}), keys=keys)
    recorder = TeleopRecorder(writer, session, keys, every=10)
    recorder.follow()
    return writer, recorder
