"""The mouse: kinesthetic teaching by dragging the gripper in PyBullet's window, as a person would.

Under Xvfb (Mesa's software OpenGL), ``collect teleop --gui`` runs in tmux; the test reads where the
gripper is on screen from the log line the robot prints, starts an episode (Enter), drags the gripper
with ``xdotool`` mouse moves (PyBullet's own mouse picking; the arm is in gravity-compensated teaching
mode while no key is held), stops the episode and quits. The recorded end-effector path, projected
into the window with the GUI's camera, must follow the drag. A screenshot of the window (the arm,
the table, the drawn target and reference path) is saved beside the test's output and copied to
``out/test-artifacts/``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from collect.reader import read_recording
from sim.bus.transport import free_port
from test_schemas_foxglove import validate_recording
from test_teleop_keyboard import Tmux, _need

ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts"
WINDOW = (1024, 768)          # PyBullet's default window size
FOV_DEG = 90.0                # vertical field of view of PyBullet's GUI camera (its projection matrix)


def _start_xvfb(log_path: Path) -> tuple[subprocess.Popen, int]:
    """Xvfb on a display number it picks itself (``-displayfd``: no race with another X server starting
    at the same time, no stale socket files to guess from); (process, display number) once it listens."""
    r, w = os.pipe()
    with open(log_path, "wb") as log:     # its chatter to a file: a pipe nobody reads stops the X server
        xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=log, pass_fds=(w,))
    os.close(w)
    with os.fdopen(r) as f:               # Xvfb writes the number once it accepts connections
        line = f.readline()
    if not line.strip().isdigit():
        xvfb.kill()
        pytest.fail(f"Xvfb did not start: {log_path.read_text(errors='replace')[-500:]}")
    return xvfb, int(line)


def _project(points: np.ndarray) -> np.ndarray:
    """World points (N, 3) -> window pixels (N, 2) under the GUI's camera (sim.world.scene.GUI_CAMERA)."""
    import pybullet as pb

    from sim.world.scene import GUI_CAMERA

    dist, yaw, pitch, target = GUI_CAMERA
    V = np.asarray(pb.computeViewMatrixFromYawPitchRoll(target, dist, yaw, pitch, 0.0, 2)).reshape(4, 4).T
    P = np.asarray(pb.computeProjectionMatrixFOV(FOV_DEG, WINDOW[0] / WINDOW[1], 0.01, 1000.0)).reshape(4, 4).T
    clip = (P @ V @ np.column_stack([points, np.ones(len(points))]).T).T
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.column_stack([(ndc[:, 0] + 1) / 2 * WINDOW[0], (1 - ndc[:, 1]) / 2 * WINDOW[1]])


def test_a_person_drags_the_gripper_with_the_mouse_and_the_recorded_path_follows_the_drag(tmp_path):
    for tool, package in (("Xvfb", "xvfb"), ("xdotool", "xdotool"), ("import", "imagemagick"), ("tmux", "tmux")):
        _need(tool, package)
    xvfb, n = _start_xvfb(tmp_path / "xvfb.log")
    env = dict(os.environ, DISPLAY=f":{n}")
    out, robot = tmp_path / "mouse.mcap", f"gui{uuid.uuid4().hex[:6]}"
    tm = None
    try:
        tm = Tmux(f"DISPLAY=:{n} {sys.executable} -m collect.cli teleop -o {out} --gui --task reach "
                  f"--robot {robot} --listen tcp/127.0.0.1:{free_port()} --connect tcp/127.0.0.1:{free_port()}")
        screen = tm.wait_for(r"gripper is at pixel \(\d+, \d+\)", 120)
        if "could not" in screen.lower() and "display" in screen.lower():
            pytest.fail("PyBullet's GUI could not open under Xvfb: install Mesa's software OpenGL "
                        "(Debian: apt-get install -y libgl1-mesa-dri)")
        x0, y0 = map(int, re.findall(r"gripper is at pixel \((\d+), (\d+)\)", screen)[-1])
        tm.wait_for(r"\[idle\].*teach on", 60)

        def xdo(*args: str) -> str:
            return subprocess.run(["xdotool", *args], env=env, check=True, capture_output=True, text=True,
                                  timeout=30).stdout

        window = xdo("search", "--name", "Bullet Physics").split()[0]
        tm.keys("Enter")
        tm.wait_for(r"\[REC ep 0", 10)
        drag = np.array([-150.0, 90.0])                     # pixels: towards the viewer's lower left
        steps = 50
        xdo("mousemove", "--window", window, str(x0), str(y0))
        time.sleep(0.3)
        xdo("mousedown", "1")
        for k in range(1, steps + 1):                       # a hand moving the mouse for ~3 s
            x, y = np.array([x0, y0]) + drag * k / steps
            xdo("mousemove", "--window", window, str(int(x)), str(int(y)))
            time.sleep(0.06)
        time.sleep(1.0)
        shot = tmp_path / "teleop_gui_drag.png"
        subprocess.run(["import", "-window", window, str(shot)], env=env, check=True, timeout=60)
        xdo("mouseup", "1")
        time.sleep(0.5)
        final = tm.finish(r"done 1", 90)
    finally:
        if tm is not None:
            tm.kill()
        xvfb.terminate()
        try:
            xvfb.wait(10)
        except subprocess.TimeoutExpired:
            xvfb.kill()
    assert "EXIT=0" in final, final
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, ARTIFACTS / shot.name)
    assert shot.stat().st_size > 20_000                     # a rendered window, not a blank one

    validate_recording(out)
    ep = read_recording(out).episodes[0]
    # dragged, not driven (a loaded machine renders fewer frames, so fewer samples fall in the drag)
    assert ep.status == "complete" and ep.meta.settings["sources"].get("mouse", 0) >= 4
    px = _project(ep.ee_position + [0.0, 0.0, 0.06])       # the hand, where the mouse grabbed it
    moved = px[-1] - px[0]
    cos = float(moved @ drag / (np.linalg.norm(moved) * np.linalg.norm(drag)))
    assert cos > 0.9, (moved, drag)                          # the path went the way of the drag ...
    assert np.linalg.norm(moved) > 0.5 * np.linalg.norm(drag), moved     # ... most of the way
    # ... and along it: every sample near the mouse's straight line
    u = drag / np.linalg.norm(drag)
    rel = px - np.array([x0, y0])
    off_line = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
    assert off_line.max() < 40, off_line.max()
    world = ep.ee_position[-1] - ep.ee_position[0]
    assert np.linalg.norm(world) > 0.1, world               # centimetres of teaching, not a twitch
