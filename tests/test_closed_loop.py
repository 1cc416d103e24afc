"""The closed loop in separate processes on loopback: `sim run --lockstep` + `serve start`, real trained
models, scripted pushes. Point-to-point: back within 5 mm of the target after each of 5 pushes — over our
JSON keys, and over ROS 2 messages alone (`--ros2` on both sides: PoseStamped in, TwistStamped out);
periodic (massage): back within 5 mm of the learned cycle within 2 periods after each push."""

import dataclasses
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from learn import Demos, fit, save_model
from learn.fitting import learned_cycle
from learn.train import PRESETS
from sim.bus.transport import free_port
from sim.ticklog import read_tick_log
from sim.world.tasks import get_task

TOL = 5e-3   # m


def _fast(iterations):
    return dataclasses.replace(PRESETS["fast"], iterations=iterations, rollout_weight=0.0)


@pytest.fixture(scope="module")
def massage_model(tmp_path_factory):
    """Learned from the massage task's reference loops (the teacher's paths), as a limit cycle."""
    task = get_task("massage")
    paths = task.demo_paths(3, np.random.default_rng(0))
    meta = {"units": "m", "frame": {"origin": task.origin.tolist(), "axes": task.axes.T.tolist()}}
    motion = fit(Demos([task.to_task(p[1][::10]) for p in paths], [p[0][::10] for p in paths], source="massage loops",
                       kind="periodic", meta=meta), settings=_fast(150), progress=False, evaluate=False)
    path = tmp_path_factory.mktemp("m") / "massage.lfd"
    save_model(path, motion)
    return path, motion


def _closed_loop(tmp_path, model, pushes, duration, start, robot, ros2=False):
    port, log = free_port(), tmp_path / "ticks.npz"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    face = ["--ros2"] if ros2 else []
    policy = subprocess.Popen([sys.executable, "-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                               "--listen", f"tcp/127.0.0.1:{port}", *face],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    schedule = tmp_path / "pushes.json"
    schedule.write_text(json.dumps(pushes))
    try:
        sim = subprocess.run([sys.executable, "-m", "sim.cli", "run", "--lockstep", "--lockstep-timeout", "2",
                              "--robot", robot,
                              "--duration", str(duration), "--start", ",".join(map(str, start)),
                              "--pushes", str(schedule), "--tick-log", str(log),
                              "--connect", f"tcp/127.0.0.1:{port}", *face],
                             capture_output=True, text=True, env=env, timeout=120)
        assert sim.returncode == 0, sim.stderr
        stats = json.loads(sim.stderr.strip().splitlines()[-1])
    finally:
        policy.send_signal(signal.SIGINT)
        try:
            _, perr = policy.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            policy.kill()
            raise
    assert policy.returncode == 0, perr
    assert stats["timeouts"] == 0 and stats["lost"] == 0, stats    # lockstep: every state answered
    d = read_tick_log(log)
    unanswered = np.flatnonzero(~np.isfinite(d["latency"]))        # ... and the tick log says so, to its last row
    assert unanswered.size == 0, f"{unanswered.size} of {d['latency'].size} rows unanswered, from row {unanswered[:1]}"
    return stats, d


def _pushes(t0s, duration, peak, directions):
    return [{"t0": t, "duration": duration, "force": (peak * np.asarray(d) / np.linalg.norm(d)).tolist(),
             "label": f"p{i}"} for i, (t, d) in enumerate(zip(t0s, directions))]


@pytest.mark.parametrize("face", ["json", "ros2"])
def test_point_to_point_returns_to_the_target_after_each_of_five_pushes(tmp_path, reach_model, face):
    path, motion = reach_model
    target = np.asarray(motion.target)
    t0s = [1.5, 3.0, 4.5, 6.0, 7.5]
    pushes = _pushes(t0s, 0.25, 40.0, [[1, 0, 0.1], [0, 1, 0], [-1, -0.5, 0], [0.3, -1, -0.1], [-1, 1, 0.2]])
    robot = f"cl{face}"
    stats, d = _closed_loop(tmp_path, path, pushes, 9.0, target + [-0.03, 0.03, 0.02], robot, ros2=face == "ros2")
    if face == "ros2":   # every command the robot obeyed came in as a ROS 2 TwistStamped
        assert set(stats["sources"]) == {f"ros2:/{robot}/cmd/ee_velocity"}, stats["sources"]
        assert stats["ros2"]["commands"] == {"cmd": stats["commands"]} and stats["dropped"] == {}
    t, x = d["t"], d["position"]
    dist = np.linalg.norm(x - target, axis=1)
    ends = t0s[1:] + [t[-1] + 1e-3]
    for t0, t_next in zip(t0s, ends):
        during = (t >= t0) & (t < t0 + 0.4)
        i0 = np.flatnonzero(t >= t0)[0]
        moved = np.linalg.norm(x[during] - x[i0], axis=1).max()
        assert moved > 0.005, f"the push at {t0} s moved the arm only {1e3 * moved:.1f} mm"
        before_next = np.flatnonzero(t < t_next - 0.01)[-1]
        assert dist[before_next] < TOL, f"push at {t0} s: {1e3 * dist[before_next]:.1f} mm from the target"
    assert dist[-1] < TOL


def _distance_to_polyline(x, cycle):
    """Distance of each point of x (N, 3) to the closed polyline cycle (M, 3)."""
    a, b = cycle, np.roll(cycle, -1, axis=0)
    ab = b - a
    s = np.clip(np.einsum("nmk,mk->nm", x[:, None, :] - a[None], ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
    closest = a[None] + s[..., None] * ab[None]
    return np.linalg.norm(x[:, None, :] - closest, axis=2).min(axis=1)


def test_massage_returns_to_the_learned_cycle_within_two_periods_after_each_push(tmp_path, massage_model):
    path, motion = massage_model
    cycle_task, period = learned_cycle(motion, n=400)
    cycle = motion.frame.to_world(cycle_task)
    # lockstep is deterministic: starting at cycle[0], after half a period and again one period later
    # the arm is on the opposite side of the loop; push it there outwards, across the loop
    t0s = [0.5 * period, 1.5 * period]
    outward = -(cycle[0] - cycle.mean(axis=0)) * [1, 1, 0]
    pushes = _pushes(t0s, 0.3, 45.0, [outward, outward])
    start = cycle[0] + [0.0, 0.0, 0.01]
    stats, d = _closed_loop(tmp_path, path, pushes, t0s[-1] + 1.2 * period, start, "cl-massage")
    t, x = d["t"], d["position"]
    dist = _distance_to_polyline(x[::5], cycle)
    tt = t[::5]
    assert dist[(tt > 0.5) & (tt < t0s[0])].max() < TOL          # on the cycle before the first push
    for t0 in t0s:
        pushed = (tt >= t0) & (tt <= t0 + 0.5)
        assert dist[pushed].max() > 1.5 * TOL, "the push moved the arm off the cycle"
        window = (tt > t0 + 0.3) & (tt <= t0 + 2 * period)
        back = np.flatnonzero(dist[window] < TOL)
        assert back.size, f"push at {t0:.2f} s: not back within 2 periods (min {1e3 * dist[window].min():.1f} mm)"
        # and it stays on the cycle from then on, until the next push
        nxt = min([t1 for t1 in t0s if t1 > t0], default=np.inf)
        later = window & (tt >= tt[window][back[0]]) & (tt < nxt)
        assert dist[later].max() < TOL
    # the arm actually goes round (a point on the cycle that does not move would also be "on it")
    phase = np.unwrap(np.arctan2(x[:, 1] - cycle[:, 1].mean(), x[:, 0] - cycle[:, 0].mean()))
    assert abs(phase[-1] - phase[0]) > 2 * np.pi * 2.5
