"""Recordings the tests make the way a user would: a teleoperated robot driven over zenoh."""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Sequence


IMAGES_PER_EPISODE = 10      # per camera: what the export tests read back in each episode


def teleop_recording(out: Path, robot: str = "lr", cameras: Sequence[str] = ()) -> None:
    """Three episodes of a robot (task reach) driven by velocity commands from a joystick at ~100 Hz, each
    starting and ending with the arm at rest; ``cameras`` rendered live and recorded."""
    from collect.teleop import record_teleop
    from sim.bus.messages import EpisodeEvent, Keys, VelocityCommand
    from sim.bus.transport import ZenohOptions, free_port, open_session
    from sim.world.camera import parse_camera_specs

    keys, port = Keys(robot), free_port()
    result = {}
    rec = threading.Thread(target=lambda: result.update(s=record_teleop(
        out, 3, 100.0, 0, False, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), robot=keys.robot, task="reach",
        cameras=parse_camera_specs(list(cameras)))))
    rec.start()
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        ready = queue.SimpleQueue()
        first = keys.camera_image(cameras[0].split(":")[0]) if cameras else keys.state
        sub = s.declare_subscriber(first, lambda smp: ready.put(1))
        ready.get(timeout=90)                           # robot (and cameras) are up
        images = {c.split(":")[0]: 0 for c in cameras}
        counters = [s.declare_subscriber(keys.camera_image(name), lambda smp, name=name: images.__setitem__(
            name, images[name] + 1)) for name in images]
        cmd = s.declare_publisher(keys.cmd_ee_velocity)
        for i, v in enumerate(([0.06, 0.0, 0.0], [0.0, -0.06, 0.03], [-0.05, 0.04, 0.0])):
            at_start = dict(images)
            s.put(keys.episode, EpisodeEvent(t=0.0, episode=i, event="start", task="reach").encode())
            time.sleep(0.2)                              # holding still first: zero actions
            t_end = time.monotonic() + 0.8
            while time.monotonic() < t_end:
                cmd.put(VelocityCommand(t=0.0, seq=0, linear=v, source="joystick").encode())
                time.sleep(0.01)
            # at rest until every camera has given the episode its images (a loaded machine renders fewer
            # per second: an episode is as long in pictures, however slow)
            t_end = time.monotonic() + 60.0
            time.sleep(0.3)
            while any(images[n] - at_start[n] < IMAGES_PER_EPISODE for n in images) and time.monotonic() < t_end:
                time.sleep(0.05)
            s.put(keys.episode, EpisodeEvent(t=0.0, episode=i, event="end").encode())
            time.sleep(0.2)
        rec.join(60)
        sub.undeclare()
        cmd.undeclare()
        for c in counters:
            c.undeclare()
    assert not rec.is_alive() and result["s"].episodes_complete == 3
