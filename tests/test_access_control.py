"""The access-control example (config/access-control/): under it an anonymous session cannot connect,
and a logged-in viewer's commands never reach the robot, while the policy user's do.

The files are used as a user would (``--config FILE``), only the port and the credentials path are
set for the test; the router is a zenoh session in router mode (no zenohd here)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.bus import ros2
from sim.bus.messages import Keys, VelocityCommand
from sim.bus.rmw_zenoh import RosNode
from sim.bus.transport import TransportError, ZenohOptions, free_port, open_session
from sim.ticklog import read_tick_log

CONFIG = Path(__file__).resolve().parent.parent / "config" / "access-control"


def _router_config(tmp_path: Path, port: int) -> Path:
    text = (CONFIG / "router.json5").read_text()
    text = text.replace('"config/access-control/credentials.txt"', json.dumps(str(CONFIG / "credentials.txt")))
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    path = tmp_path / "router.json5"
    path.write_text(text)
    return path


def _as(user: str, port: int, **kw) -> ZenohOptions:
    return ZenohOptions(mode=None, config_file=CONFIG / f"{user}.json5", connect=[f"tcp/127.0.0.1:{port}"], **kw)


def test_anonymous_and_viewer_commands_never_reach_the_robot(tmp_path):
    port = free_port()
    keys = Keys("panda")
    log = tmp_path / "ticks.bin"
    with open_session(ZenohOptions(mode="router", config_file=_router_config(tmp_path, port))):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--config", str(CONFIG / "robot.json5"),
                                "--connect", f"tcp/127.0.0.1:{port}", "--duration", "4", "--tick-log", str(log),
                                "--deadline", "0.1", "--ros2"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        try:
            # no credentials, or wrong ones: the router refuses the session itself
            with pytest.raises(TransportError, match="cannot open zenoh session"):
                open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{port}"], wait_for_router=1.0))
            wrong = tmp_path / "wrong.json5"
            wrong.write_text((CONFIG / "policy.json5").read_text().replace("change-me-policy", "guess"))
            with pytest.raises(TransportError):
                open_session(ZenohOptions(mode=None, config_file=wrong, connect=[f"tcp/127.0.0.1:{port}"],
                                          wait_for_router=1.0))
            with open_session(_as("viewer", port)) as viewer, open_session(_as("policy", port)) as policy:
                states = []
                viewer.declare_subscriber(keys.state, lambda s: states.append(1))   # a viewer may look
                t_end = time.monotonic() + 60
                while len(states) < 50 and time.monotonic() < t_end:
                    time.sleep(0.01)
                assert states, "the viewer sees the robot's states"
                ros_viewer = RosNode(viewer, "viewer_teleop")  # and the same over ROS 2 (/cmd_vel)
                cmd_vel = ros_viewer.publisher("/cmd_vel", ros2.TWIST)
                for k in range(800):                            # 0.8 s of a viewer commanding +y
                    viewer.put(keys.cmd_ee_velocity, VelocityCommand(
                        t=0.0, seq=k, linear=[0.0, 0.2, 0.0], source="viewer").encode())
                    if k % 10 == 0:
                        cmd_vel.put(ros2.twist([0.0, 0.2, 0.0], [0.0, 0.0, 0.0]))
                    time.sleep(1e-3)
                ros_viewer.close()
                for k in range(800):                            # then the policy user commanding +x
                    policy.put(keys.cmd_ee_velocity, VelocityCommand(
                        t=0.0, seq=k, linear=[0.05, 0.0, 0.0], source="policy").encode())
                    time.sleep(1e-3)
                out, err = sim.communicate(timeout=60)
        finally:
            if sim.poll() is None:
                sim.kill()
    assert sim.returncode == 0, err
    stats = json.loads(err.strip().splitlines()[-1])
    assert "viewer" not in stats["sources"] and stats["sources"].get("policy", 0) > 100, stats["sources"]
    assert not any(src.startswith("ros2:") for src in stats["sources"]), stats["sources"]
    x = read_tick_log(log)["position"]
    assert np.abs(x[:, 1] - x[0, 1]).max() < 3e-3           # never moved along the viewer's +y
    assert x[-1, 0] - x[0, 0] > 0.01                       # moved along the policy's +x
