"""``collect record``: kinesthetic teaching of the simulated Panda, recorded to MCAP.

For each demonstration the arm is put at the teacher's start pose and switched to teaching mode
(compliant, gravity-compensated); the scripted hand (:class:`sim.world.teacher.Teacher`) pulls the end
effector along the task's reference path with a spring-damper force, while scripted pushes
(``--pushes``) may hit it. Physics runs at 1 kHz; every ``1/rate`` s the recorder stores what the arm
actually did and the forces on it:

    /panda/state            lfd.RobotState            (what the learner reads; same as live runs)
    /panda/joint_states     foxglove.JointStates
    /panda/ee_pose          foxglove.PoseInFrame
    /panda/ee_twist         lfd.TwistInFrame
    /tf                     foxglove.FrameTransforms  (every link, at ``tf_rate``: Foxglove's 3-D panel
                                                        shows the arm; it interpolates between transforms)
    /panda/wrench/external  lfd.WrenchStamped         (source "teacher" every sample; "push" while one acts)
    /episodes               lfd.EpisodeEvent          (start / end / abort)
    /log                    foxglove.Log
    /panda/camera/NAME/...  foxglove.CompressedImage + CameraCalibration (``cameras``: every frame, at its
                                                        rate in simulation time; :mod:`collect.cameras`)

The teaching controller runs at ``control_rate`` (default 250 Hz; its torques and the hand's force
are held in between, re-applied at every 1 kHz physics step since PyBullet forgets them after one):
the controller is the costly part of a step; at 250 Hz recording runs about twice as fast as with
a 1 kHz controller, and the recorded trajectories stay within 0.2 mm of the 1 kHz ones (both measured
by ``collect.bench``). Pushes are evaluated and applied at every physics step.

The per-step path is kept to three PyBullet calls: re-send the held torques, the hand's force at
the end-effector position of the last control tick (at most 3 ms old: a lever of ~1 mm, i.e. a
stray moment of ~0.01 N·m; while a push acts the point is looked up every step), and step.
Reading the arm, the controller and the hand run at the control rate, the state messages and their
JSON at the sample rate (a sample that falls on a control tick reuses its reading: no physics step
lies between), ``/tf`` at ``tf_rate``. Measured CPU per recorded second (massage, on a loaded
2-core machine; ~67 ms in all): physics ~18 ms, messages ~17 ms (mostly JSON: ~130 floats per
sample; the MCAP writer's own share is ~4 µs a message), controller ticks ~20 ms (controller 11,
reading 4, hand 3, torques 2), held re-sends ~4 ms.

Cameras (``--camera``) are rendered by the camera process of :mod:`sim.faces.camera`
(:class:`~sim.faces.camera.RenderPipeline`): every frame, at the physics step nearest each camera period,
from the state of that step; the physics goes on while a frame renders, and waits when two are in flight —
with cameras a recording runs about as fast as the renderer (some 40 frames per second of 320x240).

Ctrl-C or SIGTERM (caught while recording, acted on between two physics steps so that the MCAP
writer is never cut mid-record) closes the running episode with an ``abort`` event — it is
excluded from export — and finalises a valid file.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
from sim.bus.messages import (
    TF_TOPIC,
    Keys,
    RobotState,
    TwistInFrame,
    WrenchStamped,
    ee_pose_from_state,
    frame_transform,
    frame_transforms,
    joint_states_from_state,
    topic,
)
from sim.process import stop_on_signals
from sim.world.control import TeachingController
from sim.world.pushes import schedule as push_schedule
from sim.world.scene import World
from sim.world.tasks import get_task
from sim.world.teacher import Teacher

PHYSICS_DT = 1e-3
PHYSICS_RATE = 1000.0
PRE_ROLL_S = 0.1          # unrecorded settling after the arm is put at a demo's start
CONTROL_RATE = 250.0
_NO_FORCE = np.zeros(3)
TF_RATE = 25.0            # Hz: the 13 link transforms are the largest message; the 3-D panel needs no more


@dataclass
class RecordSummary:
    path: Path
    task: str
    kind: str
    demos_requested: int
    episodes_complete: int
    episodes_aborted: int
    interrupted: bool
    sim_time_s: float          # recorded (episode) time
    wall_time_s: float         # the whole call
    setup_s: float             # of which: starting PyBullet, loading the arm, opening the file
    messages: int
    size_bytes: int
    pushes: list[str] = field(default_factory=list)      # labels of the pushes that acted

    @property
    def realtime_factor(self) -> float:
        """Recorded seconds per wall-clock second, end to end."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    @property
    def recording_factor(self) -> float:
        """The same without the one-off set-up (what a long recording tends to)."""
        busy = self.wall_time_s - self.setup_s
        return self.sim_time_s / busy if busy > 0 else float("inf")

    def describe(self) -> str:
        head = (f"{self.path}: {self.episodes_complete} complete episode(s) of {self.task} ({self.kind}), "
                f"{self.sim_time_s:.1f} s recorded in {self.wall_time_s:.1f} s "
                f"({self.realtime_factor:.1f}x real time; {self.recording_factor:.1f}x after "
                f"{self.setup_s:.1f} s set-up), {self.messages} messages, "
                f"{self.size_bytes / 1e6:.2f} MB" + (f", {len(self.pushes)} pushes" if self.pushes else ""))
        if self.interrupted:
            head += (f"\ninterrupted: the file is valid and keeps the {self.episodes_complete} episode(s) finished "
                     "so far; " + ("the interrupted one is marked 'abort' and excluded from export"
                                   if self.episodes_aborted else "no episode was running"))
        return head


def record(task: str, demos: int, out: str | Path, seed: int = 0, rate: float = 100.0, gui: bool = False,
           pushes: str = "none", *, progress: bool = True, control_rate: float = CONTROL_RATE,
           tf_rate: float = TF_RATE, cameras: Sequence = (), stop: threading.Event | None = None) -> RecordSummary:
    """Record ``demos`` kinesthetic demonstrations of ``task`` into ``out`` (see module docstring).

    ``stop`` ends the recording at a safe point between physics steps (the file stays valid); without
    one, SIGINT/SIGTERM do (:func:`sim.process.stop_on_signals`)."""
    out = Path(out)
    if not out.parent.is_dir():
        raise RecordingError(f"{out}: cannot write (no directory {out.parent})")
    if demos < 1:
        raise RecordingError(f"{out}: number of demos must be at least 1, got {demos}")
    sample_every = _steps_per(rate, "--rate")
    control_every = _steps_per(control_rate, "control rate")
    tf_every = max(1, int(round(PHYSICS_RATE / sample_every / tf_rate)))     # in samples
    spec = get_task(task)                                    # ValueError naming valid tasks
    paths = spec.demo_paths(demos, np.random.default_rng([seed, 0]))
    teachers = [Teacher(p, duration=float(p[0][-1]), rng=np.random.default_rng([seed, 1, i]),
                        periodic=spec.periodic, plane_axes=spec.plane_axes) for i, p in enumerate(paths)]
    horizon = sum(PRE_ROLL_S + th.duration + 2 * PHYSICS_DT for th in teachers) + 1.0
    plan = push_schedule(pushes, horizon, seed=seed, plane_axes=spec.plane_axes)   # PushFileError: ValueError
    axes_rows = np.asarray(spec.axes, dtype=float).T                 # (k, 3): one row per task axis
    run = RunMetadata(
        task=spec.name, kind=spec.kind, frame_origin=spec.origin.tolist(), frame_axes=axes_rows.tolist(),
        plane=spec.plane, target=spec.to_task(spec.target).tolist(), rate=PHYSICS_RATE / sample_every,
        seed=seed, source="kinesthetic",
        extra={"task": spec.metadata(), "pushes": {"spec": pushes, "schedule": plan.to_json()},
               "physics_rate_hz": PHYSICS_RATE, "control_rate_hz": PHYSICS_RATE / control_every,
               "tf_rate_hz": PHYSICS_RATE / sample_every / tf_every,
               "demos_requested": demos, "cameras": [str(c) for c in cameras]})
    wall0 = time.perf_counter()
    complete, aborted, interrupted, recorded_s = 0, 0, False, 0.0
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(nullcontext(stop) if stop is not None
                                   else stop_on_signals("collect record"))
        pipeline = None
        if cameras:       # first: the camera process must not inherit the open file
            from sim.faces.camera import RenderPipeline
            pipeline = stack.enter_context(RenderPipeline(cameras, spec.target.tolist()))
        world = stack.enter_context(World(gui=gui, dt=PHYSICS_DT, seed=seed))
        writer = stack.enter_context(RecordingWriter(out, run))
        session = _Session(world, TeachingController(world.panda, orientation=spec.orientation), writer, plan,
                           sample_every, control_every, tf_every, stop, pipeline)
        if gui:
            _decorate(world, spec, paths)
        setup_s = time.perf_counter() - wall0
        writer.log(0.0, "info", f"recording {demos} demo(s) of {spec.name} ({spec.kind}), pushes {pushes}, seed {seed}")
        try:
            for i, teacher in enumerate(teachers):
                recorded_s += session.teach(i, teacher, spec.orientation,
                                            settings=_teacher_settings(teacher, paths[i]))
                complete += 1
                if progress:       # a line per demo: it shows the run is alive and how fast it goes
                    wall = time.perf_counter() - wall0
                    print(f"record {spec.name}: demo {complete}/{demos}, {recorded_s:.1f} s recorded "
                          f"({recorded_s / max(wall, 1e-9):.1f}x real time)", file=sys.stderr, flush=True)
        except KeyboardInterrupt:     # raised by teach() at a safe point when a stop was requested
            interrupted = True
            if writer.open_episode is not None:
                writer.end_episode(world.t, aborted=True, note="recording interrupted")
                aborted += 1
            writer.log(world.t, "warning", f"recording interrupted after {complete} complete episode(s)")
        writer.log(world.t, "info", f"{complete} episode(s) recorded")
        writer.close()
    return RecordSummary(path=out, task=spec.name, kind=spec.kind, demos_requested=demos,
                         episodes_complete=complete, episodes_aborted=aborted, interrupted=interrupted,
                         sim_time_s=recorded_s, wall_time_s=time.perf_counter() - wall0, setup_s=setup_s,
                         messages=writer.message_count, size_bytes=out.stat().st_size, pushes=session.pushes_seen)


class _Session:
    """One recording in progress: the world, the teaching controller, the file, the push plan."""

    def __init__(self, world, controller, writer: RecordingWriter, plan,
                 sample_every: int, control_every: int, tf_every: int, stop: threading.Event, pipeline=None):
        self.world, self.panda, self.controller = world, world.panda, controller
        self.writer, self.plan = writer, plan
        self.sample_every, self.control_every, self.tf_every = sample_every, control_every, tf_every
        self.ch = _Channels(writer.keys)
        self.stop = stop
        self.seq = 0                        # sample counter over the whole recording (RobotState.seq)
        self.pushes_seen: list[str] = []
        self.pipeline = pipeline            # cameras (RenderPipeline) or None
        if pipeline is not None:
            from collect.cameras import CameraWriter
            self.cameras = CameraWriter(writer, writer.keys)
            self.periods = {c.name: 1.0 / c.rate for c in pipeline.cameras}

    def teach(self, index: int, teacher, orientation: np.ndarray, settings: dict) -> float:
        """Record one demonstration as episode ``index``; returns its recorded duration (s)."""
        world, panda, w = self.world, self.panda, self.writer
        panda.reset_to_ee(teacher.start, orientation)
        self.controller.reset()
        self._settle(int(round(PRE_ROLL_S / PHYSICS_DT)))
        t0 = world.t
        w.start_episode(index, t0, note=json.dumps({"start": teacher.start.round(4).tolist(),
                                                    "duration_s": round(teacher.duration, 3)}))
        f_hand, tau, f_list, at = np.zeros(3), None, [0.0, 0.0, 0.0], None
        push_was_on, last_sample_t, push_label = False, t0, ""
        has_pushes = bool(self.plan.pushes)
        control_every, sample_every = self.control_every, self.sample_every
        pipeline = self.pipeline
        cam_due = {} if pipeline is None else dict.fromkeys(self.periods, t0)
        for k in range(int(teacher.duration / PHYSICS_DT) + 1):
            if self.stop.is_set():      # checked between steps: never inside a record being written
                raise KeyboardInterrupt
            control, sample = k % control_every == 0, k % sample_every == 0
            if control:      # controller and hand: held in between (see module docstring)
                r = panda.read()
                f_hand = teacher.force(k * PHYSICS_DT, r.ee_position, r.ee_linear_velocity)
                f_list = f_hand.tolist()
                at = r.ee_position.tolist()     # where the hand's force acts until the next tick
                tau = self.controller.torques(r)
                if world.gui:
                    world.set_marker("hand", teacher.reference(k * PHYSICS_DT), 0.01, (0.2, 0.6, 1.0, 0.8))
            if has_pushes:
                f_push = self.plan.force_at(world.t)
                push_on = bool(f_push.any())
            else:
                f_push, push_on = _NO_FORCE, False
            if sample:
                labels = [p.label for p in self.plan.active(world.t)] if push_on else []
                push_label = "+".join(labels) or push_label      # the trailing zero keeps its label
                links = panda.link_transforms() if (k // sample_every) % self.tf_every == 0 else None
                # no physics step since the control tick's read: the same reading is the state now
                state = panda.state_of(r if control else panda.read(), self.seq, world.t)
                _sample(w, self.ch, state, f_hand, f_push if (push_on or push_was_on) else None, push_label, links)
                self._log_new_pushes(labels)
                push_was_on, last_sample_t, self.seq = push_on, world.t, self.seq + 1
            if cam_due:      # the cameras due at this step (the one nearest each period), from its state
                names = [n for n, d in cam_due.items() if world.t + PHYSICS_DT / 2 >= d]
                if names:
                    for n in names:
                        cam_due[n] += self.periods[n]
                    q_now = (r if control else panda.read()).q
                    self._frames(pipeline.submit(world.t, q_now.tolist(), names))
            # PyBullet forgets torques and forces after one step: held ones are re-sent every step
            if control:
                panda.apply_torques(tau)
            else:
                panda.reapply_torques()
            if push_on:      # a push may be fast: its point is looked up now (the hand's is held)
                panda.apply_external_force((f_hand + f_push).tolist())
            else:
                panda.apply_external_force(f_list, at)
            world.step()
        if pipeline is not None:
            self._frames(pipeline.drain())
        w.end_episode(last_sample_t, settings=settings)
        return last_sample_t - t0

    def _frames(self, frames: list) -> None:
        for name, t, image, calibration, _ in frames:
            self.cameras.frame(name, t, image, calibration)

    def _settle(self, n: int) -> None:
        """Let the arm settle in teaching mode after being put at the start (no hand, not recorded)."""
        for k in range(n):
            if self.stop.is_set():      # checked between steps: never inside a record being written
                raise KeyboardInterrupt
            if k % self.control_every == 0:
                self.panda.apply_torques(self.controller.torques())
            else:
                self.panda.reapply_torques()
            self.world.step()

    def _log_new_pushes(self, labels: list[str]) -> None:
        for lab in labels:
            if lab not in self.pushes_seen:
                self.pushes_seen.append(lab)
                peak = max((float(np.linalg.norm(p.force)) for p in self.plan.pushes if p.label == lab), default=0.0)
                self.writer.log(self.world.t, "info", f"push {lab}: peak {peak:.0f} N")


# ---------------------------------------------------------------- pieces
class _Channels:
    """Topic names of one robot's recording (computed once, not per sample)."""

    def __init__(self, keys: Keys):
        self.state, self.joints = topic(keys.state), topic(keys.joint_states)
        self.pose, self.twist, self.wrench = topic(keys.ee_pose), topic(keys.ee_twist), topic(keys.wrench_external)


def _sample(w: RecordingWriter, ch: _Channels, s: RobotState, f_hand: np.ndarray,
            f_push: np.ndarray | None, push_label: str, links: list | None) -> None:
    t = s.t
    w.write(ch.state, RobotState.SCHEMA_NAME, s, t)
    w.write(ch.joints, "foxglove.JointStates", joint_states_from_state(s), t)
    w.write(ch.pose, "foxglove.PoseInFrame", ee_pose_from_state(s), t)
    w.write(ch.twist, TwistInFrame.SCHEMA_NAME,
            TwistInFrame(t=t, linear=s.ee_linear_velocity, angular=s.ee_angular_velocity), t)
    if links is not None:
        w.write(TF_TOPIC, "foxglove.FrameTransforms", frame_transforms([frame_transform(t, *tr) for tr in links]), t)
    w.write(ch.wrench, WrenchStamped.SCHEMA_NAME,
            WrenchStamped(t=t, force=f_hand.tolist(), source="teacher", label="hand"), t)
    if f_push is not None:   # while a push acts, and once more (zero) when it has ended: the full profile
        w.write(ch.wrench, WrenchStamped.SCHEMA_NAME,
                WrenchStamped(t=t, force=f_push.tolist(), source="push", label=push_label), t)


def _steps_per(rate: float, what: str) -> int:
    """Physics steps per period of ``rate``; the rate must divide the 1 kHz physics rate."""
    if not (isinstance(rate, (int, float)) and 0 < rate <= PHYSICS_RATE):
        raise RecordingError(f"{what} must be in (0, {PHYSICS_RATE:g}] Hz, got {rate}")
    n = PHYSICS_RATE / rate
    if abs(n - round(n)) > 1e-9:
        raise RecordingError(f"{what} {rate:g} Hz does not divide the {PHYSICS_RATE:g} Hz physics rate "
                             f"(e.g. 50, 100, 200, 250, 500, 1000)")
    return int(round(n))


def _teacher_settings(teacher, path) -> dict:
    """The per-demo variation drawn by the teacher (for the episode metadata record)."""
    return {"start": teacher.start.round(5).tolist(), "duration_s": teacher.duration,
            "motion_time_s": teacher.motion_time, "nominal_duration_s": float(path[0][-1]),
            "hand_stiffness": teacher.K, "hand_damping": teacher.D}


def _decorate(world, spec, paths) -> None:
    """GUI only: the target, the reference paths and the task's surface."""
    world.set_marker("target", spec.target, 0.012, (0.9, 0.2, 0.2, 0.8))
    for p in paths:
        world.draw_path(p[1])
    if spec.surface is not None:
        axes = np.column_stack([spec.plane_axes, np.cross(spec.plane_axes[:, 0], spec.plane_axes[:, 1])])
        world.add_surface(spec.origin - np.array([0.0, 0.0, 0.02]), axes, spec.surface, spec.surface_half_size)
