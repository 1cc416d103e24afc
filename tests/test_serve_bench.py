"""``serve bench`` end to end, short: every part runs with real processes and the report says what it measured."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from serve.bench import IN_ROBOT, OWN_PROCESS

CPUS = sorted(os.sched_getaffinity(0))


def test_serve_bench_measures_every_part_as_the_readme_runs_it_and_the_peer_pair_with_the_defaults(tmp_path):
    """1 s a part: the tick alone, the peer floor and loop pinned with the CPUs kept awake and once more with the
    commands' defaults, the ROS 2 floor and loops,
    one round of faces (off, the view in the robot, the view in sim view)."""
    r = subprocess.run([sys.executable, "-m", "serve.bench", "run", "--duration", "1", "--topology", "peer",
                        "--face-rounds", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "serve.json").read_text())
    md = (tmp_path / "serve.md").read_text()
    assert res["protocol"]["placement"] == {"robot": str(CPUS[0]), "policy": str(CPUS[1]), "cpu_latency": 0}
    loops = [res["topologies"]["peer"]["loop"], res["defaults"]["loop"], *res["ros2"]["loops"].values()]
    for loop in loops:
        assert loop["answered"] > 50 and loop["p50"] < 20.0          # it ran and answered (not a speed test)
        assert set(loop["policy_stage_cpu_us"]) >= {"decode", "model", "encode", "put"}
        assert 0 <= loop["lost"] <= loop["ticks"] and loop["policy_stale_skipped"] >= 0
    faces = res["ros2"]["faces"]
    for view in (IN_ROBOT, OWN_PROCESS):           # the third-party client got the view, the listener the topics
        assert faces[view]["foxglove_messages_to_client"][0] > 0, view
        assert faces[view]["ros2_samples_to_listener"][0] > 0, view
    assert res["summary"]["peer_defaults"]["loop_p50_ms"] > 0
    assert "peer, defaults: closed loop" in md and "Pinned (`--cpus`)" in md and "`--cpu-latency 0`" in md
    assert "| ROS 2 face + view sim view |" in md and "| ROS 2 face + view in the robot |" in md
    assert sum(1 for line in md.splitlines() if line.startswith("- ") and line.endswith("met")) >= 8
