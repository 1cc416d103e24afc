"""``collect export --format lerobot``, proven by the real loader: lerobot 0.7.1's ``LeRobotDataset``, in its own
Python 3.12 virtualenv (tests/lerobot_env.py, made here if missing: never skipped), offline.

Three recordings: kinesthetic demos with two cameras (10 Hz, so every frame has a state sample and an image
of its own instant), a teleoperation driven by velocity commands with two cameras rendered live, and one
without cameras. Each export is loaded by lerobot and every frame it serves is compared with the recording,
read here with Foxglove's MCAP reader and resampled here (not by the exporter's code): states, actions,
timestamps, indices, task strings, frame counts; decoded video frames against the recorded JPEG and
against a fresh render of the same joint angles. lerobot accepts many broken datasets silently (missing
columns come back None, a small ``total_frames`` serves fewer items, shifted video timestamps serve wrong
frames), hence the cross-checks and the control that a frame from another instant does not pass.
"""

from __future__ import annotations

import base64
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from lerobot_env import lerobot_python
from recordings import teleop_recording

HERE = Path(__file__).parent
FPS_KINESTHETIC, FPS_TELEOP = 10, 15


# ---------------------------------------------------------------- the recording, read independently
def _messages(path: Path, topic: str) -> list[tuple[float, dict]]:
    """(log time s, JSON) of every message on ``topic``, by Foxglove's MCAP reader (not ours)."""
    with open(path, "rb") as f:
        return [(m.log_time * 1e-9, json.loads(m.data)) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _stamp(d: dict) -> float:
    return d["timestamp"]["sec"] + d["timestamp"]["nsec"] * 1e-9


def _episodes(path: Path) -> list[tuple[float, float, str]]:
    """(start, end, task) of the complete episodes, from the /episodes events (their own stamps, the states'
    clock: a state stamped at the end event's instant belongs to the episode)."""
    out, open_ = [], None
    for _, ev in _messages(path, "/episodes"):
        t = _stamp(ev)
        if ev["event"] == "start":
            open_ = (t, ev["task"])
        elif ev["event"] == "end" and open_ is not None:
            out.append((open_[0], t, open_[1]))
            open_ = None
    return out


def _expected(path: Path, robot: str, fps: int, action: str) -> list[dict]:
    """Per complete episode: the frame grid and the state and action lerobot must serve, resampled here."""
    states = _messages(path, f"/{robot}/state")
    st_t = np.array([_stamp(s) for _, s in states])
    q = np.array([s["joints"]["position"] for _, s in states])
    pos = np.array([[s["ee_pose"]["position"][k] for k in "xyz"] for _, s in states])
    quat = np.array([[s["ee_pose"]["orientation"][k] for k in "xyzw"] for _, s in states])
    vel = np.array([[s["ee_twist"][p][k] for p in ("linear", "angular") for k in "xyz"] for _, s in states])
    cmds = _messages(path, f"/{robot}/cmd/ee_velocity")
    c_t = np.array([t for t, _ in cmds])
    c_v = np.array([[c[p][k] for p in ("linear", "angular") for k in "xyz"] for _, c in cmds]).reshape(-1, 6)
    out = []
    for t0, t1, task in _episodes(path):
        sel = (st_t >= t0) & (st_t <= t1)
        t = st_t[sel]
        n = int(np.floor((t[-1] - t[0]) * fps + 1e-6)) + 1
        grid = t[0] + np.arange(n) / fps
        lerp = lambda v: np.column_stack([np.interp(grid, t, v[sel][:, j]) for j in range(v.shape[1])])  # noqa: E731
        qq = quat[sel].copy()
        for k in range(1, len(qq)):                   # q and -q are one rotation: take the near one
            qq[k] *= np.sign(np.dot(qq[k], qq[k - 1])) or 1.0
        qi = np.column_stack([np.interp(grid, t, qq[:, j]) for j in range(4)])
        state = np.hstack([lerp(q), lerp(pos), qi / np.linalg.norm(qi, axis=1, keepdims=True)])
        if action == "command":
            act = np.zeros((n, 6))
            for i, g in enumerate(grid):               # the latest command at or before g, if fresh
                k = np.flatnonzero(c_t <= g)
                if k.size and g - c_t[k[-1]] <= 0.05:
                    act[i] = c_v[k[-1]]
        else:
            act = lerp(vel)
        out.append({"grid": grid, "state": state, "action": act, "task": task})
    return out


def _jpeg_at(path: Path, topic: str, t: float) -> tuple[float, np.ndarray]:
    """The recorded image nearest to time ``t``: (its time, RGB), decoded by Pillow from the MCAP."""
    msgs = _messages(path, topic)
    times = np.array([m for m, _ in msgs])
    j = int(np.argmin(np.abs(times - t)))
    data = base64.b64decode(msgs[j][1]["data"])
    return times[j], np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


# ---------------------------------------------------------------- recordings and exports
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """{name: (recording, dataset dir, robot, fps, action)} and the loader's report on every dataset."""
    from collect.lerobot import export_lerobot
    from collect.record import record
    from sim.world.camera import parse_camera_specs

    py = lerobot_python()                                # made here if missing; fails loudly, never skips
    tmp = tmp_path_factory.mktemp("lerobot")
    kin, tel, bare = tmp / "kinesthetic.mcap", tmp / "teleop.mcap", tmp / "bare.mcap"
    record("reach", 3, kin, seed=1, progress=False, cameras=parse_camera_specs(["scene:128x96@10", "wrist:96x64@10"]))
    record("lasa:Sshape", 3, bare, seed=2, progress=False)
    teleop_recording(tel, "lr", ["scene:128x96@10", "wrist:96x64@8"])
    sets = {"kinesthetic": (kin, tmp / "ds_kinesthetic", "panda", FPS_KINESTHETIC, "measured"),
            "teleop": (tel, tmp / "ds_teleop", "lr", FPS_TELEOP, "command"),
            "bare": (bare, tmp / "ds_bare", "panda", 30, "measured")}
    results = {
        "kinesthetic": export_lerobot(kin, sets["kinesthetic"][1], fps=FPS_KINESTHETIC,
                                      task="move the gripper to the red ball"),
        # H.264, and files so small that every episode starts a new one: LeRobot's file rollover, read back
        "teleop": export_lerobot(tel, sets["teleop"][1], fps=FPS_TELEOP, vcodec="h264", video_file_mb=0.001,
                                 data_file_mb=0.001),
        "bare": export_lerobot(bare, sets["bare"][1]),
    }
    report = tmp / "lerobot.json"
    r = subprocess.run([str(py), str(HERE / "lerobot_check.py"), str(report), *(str(v[1]) for v in sets.values())],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    loaded = json.loads(report.read_text())
    return sets, results, {k: loaded[str(v[1])] for k, v in sets.items()}


@pytest.mark.parametrize("name", ["kinesthetic", "teleop", "bare"])
def test_lerobot_loads_every_frame_and_serves_the_recording(exported, name):
    sets, results, loaded = exported
    path, root, robot, fps, action = sets[name]
    rep, res = loaded[name], results[name]
    want = _expected(path, robot, fps, action)
    n = sum(len(e["grid"]) for e in want)
    assert res.action == action
    # what the loader reports, against the recording
    assert rep["lerobot"] == "0.7.1" and rep["fps"] == fps
    assert rep["total_episodes"] == rep["num_episodes"] == len(want) == 3
    assert rep["total_frames"] == rep["num_frames"] == rep["len"] == n
    assert [e["length"] for e in rep["episodes"]] == [len(e["grid"]) for e in want]
    feats = rep["features"]
    assert feats["observation.state"]["names"][:7] == [f"panda_joint{i}.pos" for i in range(1, 8)]
    assert feats["action"]["names"] == ["ee.vx", "ee.vy", "ee.vz", "ee.wx", "ee.wy", "ee.wz"]
    cams = [] if name == "bare" else ["scene", "wrist"]
    assert rep["video_keys"] == [f"observation.images.{c}" for c in cams]
    for c in cams:
        assert feats[f"observation.images.{c}"]["names"] == ["height", "width", "channels"]
        assert rep["policy_features"][f"observation.images.{c}"]["type"] == "FeatureType.VISUAL"
    assert rep["policy_features"]["action"]["type"] == "FeatureType.ACTION"
    assert set(rep["stats_keys"]) >= {"observation.state", "action", *[f"observation.images.{c}" for c in cams]}
    # every frame served, against the recording resampled here
    d = np.load(str(root) + ".lerobot.npz")
    assert d["observation.state"].shape == (n, 14) and d["action"].shape == (n, 6)
    state = np.vstack([e["state"] for e in want])
    act = np.vstack([e["action"] for e in want])
    np.testing.assert_allclose(d["observation.state"], state, rtol=1e-6, atol=2e-6)
    np.testing.assert_allclose(d["action"], act, rtol=1e-6, atol=1e-6)
    frame_index = np.concatenate([np.arange(len(e["grid"])) for e in want])
    assert np.array_equal(d["frame_index"], frame_index)
    np.testing.assert_allclose(d["timestamp"], frame_index / fps, atol=1e-5)
    assert np.array_equal(d["index"], np.arange(n))
    assert np.array_equal(d["episode_index"], np.concatenate([np.full(len(e["grid"]), k) for k, e in enumerate(want)]))
    task = "move the gripper to the red ball" if name == "kinesthetic" else want[0]["task"]
    assert rep["tasks"] == [task] * n and rep["tasks_table"] == {task: 0}
    if action == "command":      # the commanded twists are in there, and the holds before them are zeros
        assert np.abs(act).max() > 0.04 and (np.abs(act).sum(axis=1) == 0).any()
    if name == "teleop":         # every episode in files of its own (rollover), each read back right
        assert [e["videos/observation.images.scene/file_index"] for e in rep["episodes"]] == [0, 1, 2]
        assert [e["data/file_index"] for e in rep["episodes"]] == [0, 1, 2]


@pytest.mark.parametrize("name", ["kinesthetic", "teleop"])
def test_decoded_frames_are_the_recorded_images_within_jpeg_and_video_error(exported, name):
    sets, results, loaded = exported
    path, root, robot, fps, action = sets[name]
    want = _expected(path, robot, fps, action)
    d = np.load(str(root) + ".lerobot.npz")
    starts = np.cumsum([0] + [len(e["grid"]) for e in want])
    checked = controls = 0
    for cam in ("scene", "wrist"):
        key = f"observation.images.{cam}"
        for k, e in enumerate(want):
            for i in sorted({0, (len(e["grid"]) - 1) // 2, len(e["grid"]) - 1}):
                frame = d[f"{key}@{starts[k] + i}"].transpose(1, 2, 0)            # C,H,W -> H,W,C
                t_img, jpeg = _jpeg_at(path, f"/{robot}/camera/{cam}/image", e["grid"][i])
                assert frame.shape == jpeg.shape
                assert psnr(frame, jpeg) > 30, (cam, k, i, psnr(frame, jpeg))   # the codec's error only
                checked += 1
                # control: where the image of another instant of the episode is a different picture (the
                # arm moved enough), the decoded frame is told apart from it
                other = _jpeg_at(path, f"/{robot}/camera/{cam}/image",
                                 e["grid"][-1] if i == 0 else e["grid"][0])[1]
                if psnr(other, jpeg) < psnr(frame, jpeg) - 6:
                    assert psnr(frame, other) < psnr(frame, jpeg) - 3
                    controls += 1
    assert checked == 2 * 3 * 3
    if name == "kinesthetic":                       # reaches of 15-30 cm: the control always applies somewhere
        assert controls > 0


def test_a_decoded_frame_is_the_render_of_its_state_within_jpeg_and_video_error(exported):
    """Kinesthetic, 10 Hz cameras and 10 fps: each frame is the image rendered at a state sample; render
    that state again (the same deterministic renderer) and compare the decoded frame with the pixels."""
    from sim.world.camera import CameraRig, parse_camera_specs
    from sim.world.tasks import get_task

    sets, _, _ = exported
    path, root, robot, fps, action = sets["kinesthetic"]
    want = _expected(path, robot, fps, action)
    d = np.load(str(root) + ".lerobot.npz")
    specs = parse_camera_specs(["scene:128x96@10", "wrist:96x64@10"])
    errors = []
    with CameraRig(specs, target=get_task("reach").target) as rig:
        start = 0
        for e in want:
            for i in (0, len(e["grid"]) - 1):
                q = e["state"][i, :7]                      # a state sample's own joints (frame at its instant)
                raw = rig.render(q)
                for cam in ("scene", "wrist"):
                    frame = d[f"observation.images.{cam}@{start + i}"].transpose(1, 2, 0)
                    _, jpeg = _jpeg_at(path, f"/{robot}/camera/{cam}/image", e["grid"][i])
                    errors.append((psnr(jpeg, raw[cam]), psnr(frame, raw[cam])))
            start += len(e["grid"])
    jpeg_db, video_db = np.array(errors).T
    assert np.all(jpeg_db > 33), jpeg_db            # JPEG q90 of a rendered frame
    assert np.all(video_db > 28), video_db          # + AV1 at CRF 30
    assert np.all(video_db <= jpeg_db + 1.0)        # the video cannot be closer to the render than its source


# ---------------------------------------------------------------- bad input: one line each, nothing lost
def _collect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "collect.cli", *args], capture_output=True, text=True, timeout=300)


def _one_line_error(r: subprocess.CompletedProcess) -> str:
    err = [line for line in r.stderr.splitlines() if line.strip() and "pybullet build time" not in line]
    assert r.returncode == 2 and len(err) == 1, r.stderr
    return err[0]


def test_a_recording_without_cameras_exports_without_videos_and_says_so(exported):
    sets, results, loaded = exported
    res = results["bare"]
    assert res.cameras == {} and any("no camera topics: the dataset has no videos" in n for n in res.notes)
    assert not (sets["bare"][1] / "videos").exists()
    info = json.loads((sets["bare"][1] / "meta" / "info.json").read_text())
    assert info["video_path"] is None and loaded["bare"]["video_keys"] == []


def test_truncated_and_corrupt_recordings_are_one_line_errors(exported, tmp_path):
    path = exported[0]["kinesthetic"][0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    line = _one_line_error(_collect("export", "--format", "lerobot", str(cut), "-o", str(tmp_path / "a")))
    assert "truncated or corrupt MCAP" in line and "collect repair" in line and str(cut) in line
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording at all" * 100)
    assert "not an MCAP file" in _one_line_error(_collect("export", "--format", "lerobot", str(junk), "-o",
                                                          str(tmp_path / "b")))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert not list(tmp_path.glob("*.partial"))


def test_an_episode_shorter_than_one_frame_is_skipped_and_said_so_or_refused_alone(tmp_path):
    from collect.lerobot import export_lerobot
    from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
    from sim.bus.messages import RobotState

    def state(t: float) -> RobotState:
        return RobotState(t=t, seq=int(round(t * 100)), joint_names=[f"panda_joint{i}" for i in range(1, 8)],
                          q=[0.1 * t] * 7, dq=[0.0] * 7, tau=[0.0] * 7, ee_position=[0.5, 0.0, 0.3 + 0.01 * t],
                          ee_orientation=[1.0, 0.0, 0.0, 0.0], ee_linear_velocity=[0.0, 0.0, 0.01],
                          ee_angular_velocity=[0.0, 0.0, 0.0])

    run = RunMetadata(task="reach", kind="discrete", frame_origin=[0, 0, 0], frame_axes=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                      plane="none", target=[0.5, 0.0, 0.3], rate=100.0, seed=0)
    mixed, short = tmp_path / "mixed.mcap", tmp_path / "short.mcap"
    with RecordingWriter(mixed, run) as w:
        for index, (t0, n) in enumerate(((1.0, 101), (3.0, 2))):       # 1 s, then 0.01 s
            w.start_episode(index, t0)
            for k in range(n):
                w.write("/panda/state", RobotState.SCHEMA_NAME, state(t0 + 0.01 * k), t0 + 0.01 * k)
            w.end_episode(t0 + 0.01 * (n - 1))
    res = export_lerobot(mixed, tmp_path / "ds")
    assert res.episodes == [0] and res.frames == 31
    assert res.skipped == ["episode 1: 2 state sample(s) over 0.010 s, shorter than one frame at 30 fps (0.033 s)"]
    with RecordingWriter(short, run) as w:
        w.start_episode(0, 1.0)
        w.write("/panda/state", RobotState.SCHEMA_NAME, state(1.0), 1.0)
        w.end_episode(1.0)
    with pytest.raises(RecordingError, match="no episode to export.*shorter than one frame"):
        export_lerobot(short, tmp_path / "ds2")
    line = _one_line_error(_collect("export", "--format", "lerobot", str(short), "-o", str(tmp_path / "ds3")))
    assert "short.mcap: no episode to export" in line


@pytest.mark.parametrize("argv", [["sim.cli", "run"], ["collect.cli", "record", "--task", "reach", "-o", "x.mcap"],
                                  ["collect.cli", "teleop", "-o", "y.mcap"]])
def test_a_bad_camera_spec_is_a_one_line_error(argv, tmp_path):
    r = subprocess.run([sys.executable, "-m", *argv, "--camera", "cam:0x0@-1"], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    line = _one_line_error(r)
    assert "camera 'cam:0x0@-1': expected NAME:WIDTHxHEIGHT@HZ" in line
    assert not list(tmp_path.iterdir())                 # nothing written


def test_lerobot_train_takes_steps_on_an_exported_dataset(exported, tmp_path):
    """LeRobot's own training script (``lerobot-train``, ACT, on the CPU: a small one, two steps) trains on
    the kinesthetic dataset with its two cameras and writes a checkpoint: the format is what training reads."""
    import os

    sets, _, _ = exported
    root = sets["kinesthetic"][1]
    train = Path(lerobot_python()).parent / "lerobot-train"
    out = tmp_path / "train"
    r = subprocess.run([str(train), f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}",
                        "--policy.type=act", f"--output_dir={out}", "--job_name=act_ci", "--policy.device=cpu",
                        "--policy.push_to_hub=false", "--trackio.enable=false", "--steps=2", "--batch_size=2",
                        "--num_workers=0", "--log_freq=1", "--save_freq=2", "--policy.pretrained_backbone_weights=null",
                        "--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
                        "--policy.n_decoder_layers=1", "--policy.chunk_size=5", "--policy.n_action_steps=5"],
                       capture_output=True, text=True, timeout=900, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    losses = [float(w.split(":")[1]) for line in (r.stdout + r.stderr).splitlines() if " step:" in line
              for w in line.split() if w.startswith("loss:")]
    assert len(losses) == 2 and all(np.isfinite(losses)), losses
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").exists()
