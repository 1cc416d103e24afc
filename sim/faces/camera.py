"""The camera face of a robot: images of the simulated Panda, rendered outside its 1 kHz tick.

``sim run --camera NAME:WIDTHxHEIGHT@HZ`` (repeatable; presets, optics and frames in
:mod:`sim.world.camera`) publishes, per camera NAME, for robot ``panda``:

    panda/camera/NAME/image        foxglove.CompressedImage    JPEG (base64 in the JSON, as Foxglove reads it)
    panda/camera/NAME/calibration  foxglove.CameraCalibration  the pinhole intrinsics, with every image

both stamped with the simulation time of the state the image shows, in the optical frame ``NAME_camera``
(``/tf``: ``world -> scene_camera``, ``panda_hand -> wrist_camera``). The live view shows them (Image panel,
and the camera in the 3D panel), ``collect teleop`` and ``collect record --from-zenoh`` record them.

Where the work happens. The tick thread only calls :meth:`CameraFace.on_tick` (one tuple assignment).
The face's scheduler thread wakes when the next camera is due, takes the newest state's joint angles
and sends them (~100 bytes) to the **camera process** (:func:`sim.world.camera.serve_renders`, started
with ``spawn``, in the idle scheduling class), which poses a visual copy of the arm, renders with PyBullet's
TinyRenderer, JPEG-encodes and builds the payloads; the scheduler publishes what comes back. Rendering
and encoding take no CPU of the robot's process and never the GIL its tick needs. A camera that cannot
keep its rate drops frames (late ones are skipped, the schedule restarts); :meth:`CameraFace.stats`
says how many and the rate achieved. A camera process that dies is restarted; one that keeps dying
stops the robot loudly (the face's ``fatal``), like every supervised worker.

:class:`RenderPipeline` is the same camera process driven synchronously, for recorders that run the
physics themselves faster than real time (``collect record --camera``): every frame asked for is
rendered (pipelined: the physics goes on while the previous frame renders), none dropped.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import threading
import time
from collections import deque
from typing import Any, Callable, Sequence

import numpy as np

from sim.bus.messages import Keys, RobotState
from sim.process import signal_mask_kept
from sim.supervisor import supervise
from sim.world.camera import CameraSpec, CameraSpecError, parse_camera_spec, serve_renders

log = logging.getLogger("sim.faces.camera")
START_TIMEOUT = 60.0          # s for the camera process to load the arm
REPLY_TIMEOUT = 10.0          # s a render may take before the process counts as hung


class CameraError(RuntimeError):
    """The camera process could not start or stopped answering (the message says why)."""


def camera_argument(text: str) -> CameraSpec:
    try:
        return parse_camera_spec(text)
    except CameraSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_camera_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", type=camera_argument, action="append", default=[], metavar="NAME:WxH@HZ",
                        help="render camera NAME (preset: scene, wrist) at WIDTHxHEIGHT pixels and HZ images per "
                             "second, e.g. scene:320x240@15 (repeatable; sim.world.camera states the optics)")


def check_unique(specs: Sequence[CameraSpec]) -> None:
    names = [s.name for s in specs]
    for n in names:
        if names.count(n) > 1:
            raise CameraSpecError(f"camera {n!r} given {names.count(n)} times: one --camera per camera")


class RenderProcess:
    """The camera process and its pipe: ``request`` a render, ``reply`` takes the answer."""

    def __init__(self, cameras: Sequence[CameraSpec], target: Sequence[float] | None = None, background: bool = True,
                 stop: threading.Event | None = None):
        self.cameras = list(cameras)
        self.target = None if target is None else [float(v) for v in target]
        self.background = background
        self._ctx = mp.get_context("spawn")     # never fork a process with zenoh's and PyBullet's threads
        self.proc = None
        self.conn = None
        self.restarts = 0
        self._cpu_mark: int | None = None      # the process's CPU ticks at the last request (see working)
        self.stop = stop
        self.start()

    def start(self) -> bool:
        """Start the process and wait until it has loaded the arm; False (and no process) if ``stop`` was
        set meanwhile — a stop during start-up is not kept waiting for it (it takes seconds on a busy machine)."""
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=serve_renders, args=(child, self.cameras, self.target, self.background),
                                 name="camera-render", daemon=True)
        with signal_mask_kept():            # the tick's thread must stay out of reach of SIGINT/SIGTERM
            proc.start()
        child.close()
        self.proc, self.conn = proc, parent
        t_end = time.monotonic() + START_TIMEOUT
        while not parent.poll(0.1):
            if self.stop is not None and self.stop.is_set():
                self.kill()
                return False
            if not proc.is_alive() or time.monotonic() > t_end:
                code = proc.exitcode
                self.kill()
                raise CameraError(f"the camera process died while starting (exit code {code})" if code is not None
                                  else f"the camera process did not start within {START_TIMEOUT:.0f} s")
        try:
            kind, text, _, _ = parent.recv()
        except (EOFError, OSError):
            self.kill()
            raise CameraError(f"the camera process died while starting (exit code {proc.exitcode})") from None
        if kind != "ready":
            self.kill()
            raise CameraError(f"the camera process could not start: {text}")
        return True

    def request(self, req_id: int, t: float, q: Sequence[float], names: Sequence[str]) -> None:
        stat = self._proc_stat()
        self._cpu_mark = None if stat is None else stat[1]
        try:
            self.conn.send((req_id, float(t), [float(v) for v in q], list(names)))
        except (BrokenPipeError, OSError):
            raise CameraError(f"the camera process is gone (exit code {self.proc.exitcode})") from None

    def reply(self, timeout: float) -> tuple[int, list, float] | None:
        """The next answer, None if none within ``timeout``; :class:`CameraError` if the process died."""
        try:
            if not self.conn.poll(timeout):
                if not self.proc.is_alive():
                    raise CameraError(f"the camera process died (exit code {self.proc.exitcode})")
                return None
            return self.conn.recv()
        except (EOFError, OSError):
            raise CameraError(f"the camera process died (exit code {self.proc.exitcode})") from None

    def _proc_stat(self) -> tuple[str, int] | None:
        """(state letter, utime + stime in clock ticks) of the process (stat(5)), None if unreadable."""
        try:
            with open(f"/proc/{self.proc.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return fields[0], int(fields[11]) + int(fields[12])
        except (OSError, AttributeError, IndexError, ValueError):
            return None

    def working(self) -> bool:
        """Whether the process is runnable or used CPU since the last request or call: starved, not hung."""
        stat = self._proc_stat()
        if stat is None:
            return False
        state, cpu = stat
        progressed, self._cpu_mark = cpu != self._cpu_mark, cpu
        return state == "R" or progressed

    def restart(self) -> None:
        self.kill()
        self.restarts += 1
        if not self.start():
            raise CameraError("stopped while the camera process restarted")

    def kill(self) -> None:
        if self.proc is None:
            return
        try:
            self.conn.send(None)         # it exits after the frame in hand (tens of ms)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(0.5)
        if self.proc.is_alive():         # it holds nothing worth waiting for
            self.proc.kill()
            self.proc.join(2.0)
        self.conn.close()
        self.proc = None

    close = kill


class _CameraStats:
    """Per camera: images published, bytes, rate, frames skipped because the renderer was busy."""

    def __init__(self) -> None:
        self.images = self.skipped = self.jpeg_bytes = self.payload_bytes = 0
        self.first = self.last = None        # wall-clock of the first and latest image
        self.render_ms: deque = deque(maxlen=1000)

    def add(self, jpeg_bytes: int, payload_bytes: int, now: float) -> None:
        self.images += 1
        self.jpeg_bytes += jpeg_bytes
        self.payload_bytes += payload_bytes
        self.first = now if self.first is None else self.first
        self.last = now

    def summary(self, rate: float) -> dict:
        span = (self.last - self.first) if self.images > 1 else 0.0
        return {"images": self.images, "asked_hz": rate, "skipped": self.skipped,
                "rate_hz": (self.images - 1) / span if span > 0 else None,
                "jpeg_bytes": self.jpeg_bytes, "payload_bytes": self.payload_bytes,
                "jpeg_bytes_per_s": self.jpeg_bytes / span if span > 0 else None,
                "render_ms_p50": float(np.median(self.render_ms)) if self.render_ms else None}


class CameraFace:
    """Cameras of robot ``keys.robot`` on an open zenoh ``session`` (module doc): a :class:`sim.faces.Face`."""

    name = "cameras"

    def __init__(self, session: Any, keys: Keys, cameras: Sequence[CameraSpec],
                 target: Sequence[float] | None = None, stop: threading.Event | None = None):
        check_unique(cameras)
        self.session, self.keys, self.cameras = session, keys, list(cameras)
        self._latest: tuple[float, int, list[float]] | None = None      # (t, seq, q): the hand-over
        self._stop = threading.Event()
        self._robot_stop = stop
        self.fatal: str | None = None
        self._stats = {c.name: _CameraStats() for c in self.cameras}
        self._pubs = {c.name: (session.declare_publisher(keys.camera_image(c.name)),
                               session.declare_publisher(keys.camera_calibration(c.name))) for c in self.cameras}
        self._followers: list = []
        self.renderer = RenderProcess(self.cameras, target, stop=stop)
        if self.renderer.proc is None:           # stopped while it started: nothing to schedule
            self._stop.set()
            self._thread = None
            return
        self._thread = supervise(self._loop, "camera-scheduler", self._stop, self._die,
                                 on_restart=self._revive)
        log.info("cameras %s rendering in process %d", ", ".join(str(c) for c in self.cameras),
                 self.renderer.proc.pid)

    # ------------------------------------------------------------ feeding
    def on_tick(self, state: RobotState, push: np.ndarray) -> None:
        """The tick thread's hand-over: O(1), never blocks (the scheduler takes the newest when due)."""
        self._latest = (state.t, state.seq, state.q)

    def follow(self) -> None:
        """Feed the cameras from zenoh (``<robot>/state``) instead: a robot in another process."""
        def keep(sample) -> None:
            self._sample = sample
        self._sample = None
        self._followers = [self.session.declare_subscriber(self.keys.state, keep)]

    def _newest(self) -> tuple[float, int, list[float]] | None:
        if not self._followers:
            return self._latest
        sample, self._sample = self._sample, None
        if sample is not None:
            from sim.bus.messages import MessageError
            try:
                s = RobotState.decode(sample.payload.to_bytes(), self.keys.state)
                self._latest = (s.t, s.seq, s.q)
            except MessageError as e:
                log.warning("%s", e)
        return self._latest

    # ------------------------------------------------------------ the scheduler thread
    def _loop(self) -> None:
        periods = {c.name: 1.0 / c.rate for c in self.cameras}
        due = {c.name: time.monotonic() for c in self.cameras}
        last_seq = {c.name: -1 for c in self.cameras}
        req = 0
        while not self._stop.is_set():
            now = time.monotonic()
            wait = min(due.values()) - now
            if wait > 0:
                self._stop.wait(wait)
                continue
            item = self._newest()
            names = []
            for name, d in due.items():
                if d > now:
                    continue
                if now - d > periods[name]:          # more than a period late: skip, restart the schedule
                    self._stats[name].skipped += int((now - d) / periods[name])
                    due[name] = now + periods[name]
                else:
                    due[name] = d + periods[name]
                if item is not None and item[1] != last_seq[name]:
                    names.append(name)
            if not names:
                continue
            t, seq, q = item
            req += 1
            self.renderer.request(req, t, q, names)
            reply = None
            t_end = time.monotonic() + REPLY_TIMEOUT
            while reply is None and not self._stop.is_set():
                reply = self.renderer.reply(min(0.1, max(0.0, t_end - time.monotonic())))
                if reply is None and time.monotonic() > t_end:
                    if not self.renderer.working():
                        raise CameraError(f"the camera process did not answer within {REPLY_TIMEOUT:.0f} s")
                    # runnable but starved: the machine is busy and the renderer takes only idle CPU
                    log.warning("cameras: no frame for %.0f s, the machine is busy (the renderer waits for "
                                "idle CPU)", REPLY_TIMEOUT)
                    t_end = time.monotonic() + REPLY_TIMEOUT
            if reply is None:
                return
            _, frames, cpu = reply
            for name, _t, image, calib, jpeg_bytes in frames:
                image_pub, calib_pub = self._pubs[name]
                image_pub.put(image)
                calib_pub.put(calib)
                st = self._stats[name]
                st.add(jpeg_bytes, len(image), time.monotonic())
                st.render_ms.append(1e3 * cpu / len(frames))
                last_seq[name] = seq

    def _revive(self) -> None:
        """After the scheduler died (e.g. the camera process did): a fresh camera process."""
        if not self._stop.is_set():
            self.renderer.restart()

    def _die(self, reason: str) -> None:
        self.fatal = f"cameras: {reason}"
        log.error("%s", self.fatal)
        self._stop.set()
        if self._robot_stop is not None:
            self._robot_stop.set()

    # ------------------------------------------------------------ lifetime
    def stats(self) -> dict:
        return {c.name: self._stats[c.name].summary(c.rate) for c in self.cameras}

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:     # it polls the pipe in 0.1 s steps; a restart under way is not waited for
            self._thread.join(0.5)
        for sub in self._followers:
            try:
                sub.undeclare()
            except Exception:
                pass
        for pubs in self._pubs.values():
            for p in pubs:
                try:
                    p.undeclare()
                except Exception:
                    pass
        self.renderer.close()


def camera_face(cameras: Sequence[CameraSpec], target: Sequence[float] | None = None) -> Callable:
    """A :data:`sim.faces.FaceFactory`: the cameras of an in-process robot node."""
    def make(session, node, stop) -> CameraFace:
        return CameraFace(session, node.keys, cameras, target, stop)
    return make


class RenderPipeline:
    """Every frame asked for, rendered in the camera process while the caller goes on (module doc).

    ``submit(t, q, names)`` asks for cameras ``names`` (default all) at the state ``(t, q)`` and returns what has come back
    meanwhile; at most ``depth`` requests are in flight (then it waits for the oldest). ``drain()``
    returns the rest. Results are ``(name, t, image payload, calibration payload, jpeg bytes)`` in
    request order."""

    def __init__(self, cameras: Sequence[CameraSpec], target: Sequence[float] | None = None, depth: int = 2):
        check_unique(cameras)
        self.cameras = list(cameras)
        self.names = [c.name for c in self.cameras]
        self.depth = depth
        self.renderer = RenderProcess(self.cameras, target, background=False)   # no tick to give way to
        self._in_flight = 0
        self._req = 0
        self.frames = 0
        self.cpu_s = 0.0

    def submit(self, t: float, q: Sequence[float], names: Sequence[str] | None = None) -> list:
        out = []
        while self._in_flight >= self.depth:
            out += self._take(REPLY_TIMEOUT)
        self._req += 1
        self.renderer.request(self._req, t, q, self.names if names is None else names)
        self._in_flight += 1
        while self._in_flight:                  # whatever is ready already, without waiting
            got = self._take(0.0)
            if not got:
                break
            out += got
        return out

    def _take(self, timeout: float) -> list:
        reply = self.renderer.reply(timeout)
        if reply is None:
            if timeout > 0:
                raise CameraError(f"the camera process did not answer within {timeout:.0f} s")
            return []
        self._in_flight -= 1
        _, frames, cpu = reply
        self.frames += len(frames)
        self.cpu_s += cpu
        return frames

    def drain(self) -> list:
        out = []
        while self._in_flight:
            out += self._take(REPLY_TIMEOUT)
        return out

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> "RenderPipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
