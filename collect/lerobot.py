"""``collect export --format lerobot``: a recording as a LeRobot dataset (codebase v3.0), without lerobot.

The format is the contract (``huggingface/lerobot`` 0.7.1, read in its own code; ``shared/INTEROP.md``);
the files are written with pyarrow, pandas (the tasks table LeRobot reads by its pandas index) and PyAV:

    DIR/meta/info.json                                 fps, features (dtype, shape, names), totals, paths
    DIR/meta/tasks.parquet                             task strings, indexed by ``task``, with task_index
    DIR/meta/episodes/chunk-000/file-000.parquet       one row per episode: length, data and video locations,
                                                       from/to timestamps in each video, per-episode stats
    DIR/meta/stats.json                                min, max, mean, std, count, q01 q10 q50 q90 q99
    DIR/data/chunk-000/file-000.parquet                one row per frame, one row group per episode
    DIR/videos/observation.images.NAME/chunk-000/file-000.mp4   all episodes of camera NAME, back to back
    DIR/README.md                                      what the features mean (for people; LeRobot ignores it)

A file holds episodes until it passes ``data_file_mb`` / ``video_file_mb`` (LeRobot's 100 / 200 MB), then
the next file index starts (chunk index every 1000 files), as LeRobot's own writer does.

**Frames** lie on a fixed grid: frame ``i`` of an episode is at ``t0 + i / fps``, ``t0`` the episode's first
state sample, up to its last one; ``timestamp = i / fps``. The recording is resampled onto that grid:

- ``observation.state`` (float32, 14): joint angles ``panda_joint1..7.pos`` (rad), linearly interpolated,
  and the end-effector pose ``ee.x, ee.y, ee.z`` (m, world) interpolated, ``ee.qx, ee.qy, ee.qz, ee.qw``
  by normalised linear interpolation of sign-aligned neighbours;
- ``action`` (float32, 6): the end-effector twist to command, ``ee.vx, ee.vy, ee.vz`` (m/s) and
  ``ee.wx, ee.wy, ee.wz`` (rad/s), world frame — what ``<robot>/cmd/ee_velocity`` takes. With
  ``action="command"`` (the default when the recording holds commands: teleoperation, served runs) it is
  the command in force at the frame's time: the latest one recorded at or before it, zero when that one
  is older than the robot's 50 ms deadline (the robot then holds still). With ``action="measured"`` (the
  default without commands: kinesthetic teaching, where a hand moved the arm) it is the arm's measured
  twist, interpolated — the demonstrated velocity a policy should reproduce;
- ``observation.images.NAME`` (video, H x W x 3): the camera image nearest in time to the frame (cameras
  render at their own rate; a slower camera repeats images), encoded as AV1 (libsvtav1, LeRobot's
  default, GOP 2, CRF 30) or H.264; a frame is found at ``from_timestamp + timestamp`` in its file.

Episodes: complete ones (aborted ones too with ``include_aborted``); discarded and incomplete ones are
never exported, and neither is an episode shorter than one frame period or one without images of a
camera the others have — each said in :attr:`LeRobotExport.skipped`. A recording without cameras
exports without videos, and says so. The dataset is written to ``DIR.partial`` and renamed at the end:
a failed export leaves nothing at ``DIR``. Errors are one-line :class:`RecordingError`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from collect.cameras import camera_names, camera_topics
from collect.mcap_io import RecordingError
from collect.reader import Episode, Scan, complete_scan, recording_from_scan
from sim.bus.messages import CompressedImage, Keys, MessageError, VelocityCommand, topic

log = logging.getLogger("collect.lerobot")

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000                 # files per chunk directory (LeRobot's default)
DATA_FILE_MB = 100                 # LeRobot's default file sizes
VIDEO_FILE_MB = 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
COMMAND_DEADLINE = 0.05            # s: the robot's --deadline (sim.node.NodeSettings.deadline)
IMAGE_STAT_FRAMES = 100            # frames per episode sampled for image statistics (LeRobot samples too)
ROBOT_TYPE = "franka_panda_sim"
STATE_EE_NAMES = ["ee.x", "ee.y", "ee.z", "ee.qx", "ee.qy", "ee.qz", "ee.qw"]
ACTION_NAMES = ["ee.vx", "ee.vy", "ee.vz", "ee.wx", "ee.wy", "ee.wz"]
ACTION_SOURCES = ("auto", "command", "measured")
# codec name for PyAV -> (options, canonical name in info.json); LeRobot's defaults for AV1
VIDEO_CODECS = {"av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "12"}),
                "h264": ("libx264", {"g": "2", "crf": "23", "preset": "medium"})}
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


# ---------------------------------------------------------------- resampling (pure functions)
def frame_times(t_first: float, t_last: float, fps: int) -> np.ndarray:
    """Grid times ``t_first + i / fps`` up to ``t_last`` (1 µs of slack against float round-off)."""
    n = int(np.floor((t_last - t_first) * fps + 1e-6)) + 1
    return t_first + np.arange(n) / fps


def interpolate(t: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Column-wise linear interpolation of samples (T, k) at times ``grid`` (inside [t0, t_end])."""
    return np.column_stack([np.interp(grid, t, values[:, j]) for j in range(values.shape[1])])


def interpolate_quaternions(t: np.ndarray, q: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation of unit quaternions (T, 4); neighbours sign-aligned first (q ≡ −q)."""
    q = np.array(q, dtype=float)
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    out = interpolate(t, q, grid)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def held_commands(t_cmd: np.ndarray, twist: np.ndarray, grid: np.ndarray,
                  deadline: float = COMMAND_DEADLINE) -> np.ndarray:
    """The command in force at each grid time: the latest at or before it, zero past ``deadline``."""
    out = np.zeros((grid.size, 6))
    if t_cmd.size == 0:
        return out
    idx = np.searchsorted(t_cmd, grid, side="right") - 1
    ok = idx >= 0
    ok[ok] = grid[ok] - t_cmd[idx[ok]] <= deadline
    out[ok] = twist[idx[ok]]
    return out


def nearest(t_src: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Index of the sample of ``t_src`` (sorted) nearest to each grid time."""
    j = np.clip(np.searchsorted(t_src, grid), 1, max(1, t_src.size - 1))
    if t_src.size == 1:
        return np.zeros(grid.size, dtype=int)
    left = grid - t_src[j - 1] <= t_src[j] - grid
    return np.where(left, j - 1, j)


def feature_stats(x: np.ndarray, axes: int | tuple[int, ...] = 0, keepdims: bool = False) -> dict[str, np.ndarray]:
    """LeRobot's statistics of a feature: min, max, mean, std, count and the quantiles, over ``axes``."""
    x = np.asarray(x, dtype=np.float64)
    out = {"min": x.min(axis=axes, keepdims=keepdims), "max": x.max(axis=axes, keepdims=keepdims),
           "mean": x.mean(axis=axes, keepdims=keepdims), "std": x.std(axis=axes, keepdims=keepdims)}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=axes, keepdims=keepdims)
    n = x.shape[0] if isinstance(axes, int) else x.shape[axes[0]]
    out["count"] = np.array([n])
    return out


# ---------------------------------------------------------------- what comes out
@dataclass
class LeRobotExport:
    out: Path
    fps: int
    episodes: list[int]                   # source episode indices, in dataset order
    frames: int
    cameras: dict[str, tuple[int, int]]   # name -> (height, width)
    action: str                           # "command" | "measured"
    tasks: list[str]
    vcodec: str
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    image_age_ms: dict[str, float] = field(default_factory=dict)   # max |frame time - image time|, per camera

    def summary(self) -> str:
        cams = ", ".join(f"{n} {w}x{h}" for n, (h, w) in self.cameras.items()) or "no cameras"
        return (f"{self.out}: LeRobot dataset {CODEBASE_VERSION}, {len(self.episodes)} episode(s) {self.episodes}, "
                f"{self.frames} frames at {self.fps} fps, {cams}"
                + (f" ({self.vcodec})" if self.cameras else "")
                + f", action = {'commanded' if self.action == 'command' else 'measured'} end-effector twist, "
                  f"task(s) {self.tasks}")


# ---------------------------------------------------------------- the export
def export_lerobot(path: str | Path, out: str | Path, *, fps: int = 30, task: str | None = None,
                   include_aborted: bool = False, action: str = "auto", vcodec: str = "av1",
                   overwrite: bool = False, data_file_mb: float = DATA_FILE_MB,
                   video_file_mb: float = VIDEO_FILE_MB,
                   progress: Callable[[str], None] | None = None) -> LeRobotExport:
    """Write recording ``path`` as a LeRobot dataset in directory ``out`` (module docstring)."""
    out = Path(out)
    if isinstance(fps, bool) or not isinstance(fps, int) or not 1 <= fps <= 1000:
        raise RecordingError(f"--fps must be an integer in 1..1000 (LeRobot stores an integer), got {fps!r}")
    if action not in ACTION_SOURCES:
        raise RecordingError(f"--action must be one of {ACTION_SOURCES}, got {action!r}")
    if vcodec not in VIDEO_CODECS:
        raise RecordingError(f"--vcodec must be one of {tuple(VIDEO_CODECS)}, got {vcodec!r}")
    if task is not None and not task.strip():
        raise RecordingError("--task must not be empty")
    if out.exists() and not overwrite:
        raise RecordingError(f"{out}: already exists; choose another -o or pass --overwrite")
    if not out.parent.is_dir():
        raise RecordingError(f"{out}: cannot write (no directory {out.parent})")

    scan = complete_scan(path, drop_data=_is_image_topic)   # images stay in the file until encoded
    rec = recording_from_scan(scan)
    keys = Keys(rec.run.robot)
    where = str(rec.path)
    cameras = camera_names(rec.topics, keys)
    commands = _commands(scan, keys, where)
    source = action if action != "auto" else ("command" if commands[0].size else "measured")
    if source == "command" and not commands[0].size:
        raise RecordingError(f"{where}: --action command, but the recording holds no commands on "
                             f"{topic(keys.cmd_ee_velocity)} (a kinesthetic recording: use --action measured)")
    result = LeRobotExport(out=out, fps=fps, episodes=[], frames=0, cameras={}, action=source, tasks=[],
                           vcodec=vcodec)
    if not cameras:
        result.notes.append(f"{where}: no camera topics: the dataset has no videos "
                            f"(record with --camera NAME:WxH@HZ to add them)")
    usable = ("complete", "aborted") if include_aborted else ("complete",)
    chosen: list[Episode] = []
    for e in rec.episodes:
        if e.status not in usable:
            hint = " (pass --include-aborted to take it)" if e.status == "aborted" else ""
            result.skipped.append(f"episode {e.index}: {e.status}{hint}")
        elif e.t.size < 2 or e.t[-1] - e.t[0] < 1.0 / fps:
            span = float(e.t[-1] - e.t[0]) if e.t.size else 0.0
            result.skipped.append(f"episode {e.index}: {e.t.size} state sample(s) over {span:.3f} s, shorter than "
                                  f"one frame at {fps} fps ({1.0 / fps:.3f} s)")
        elif np.any(np.diff(e.t) <= 0):
            raise RecordingError(f"{where}: episode {e.index} has non-increasing state times")
        else:
            chosen.append(e)
    images = {name: _image_times(scan, keys, name) for name in cameras}
    for e in list(chosen):
        for name in cameras:
            t_img = images[name]
            if not np.any((t_img >= e.t[0] - 0.5) & (t_img <= e.t[-1] + 0.5)):
                result.skipped.append(f"episode {e.index}: no image of camera {name!r}")
                chosen.remove(e)
                break
    if not chosen:
        raise RecordingError(f"{where}: no episode to export ({'; '.join(result.skipped) or 'the recording has none'})")

    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    try:
        _Writer(partial, rec.run, scan, keys, cameras, images, commands, result, task, data_file_mb,
                video_file_mb, progress).write(chosen)
        if out.exists():
            shutil.rmtree(out)
        os.replace(partial, out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return result


def _is_image_topic(name: str) -> bool:
    """``/<robot>/camera/<name>/image`` of any robot."""
    parts = name.split("/")
    return len(parts) == 5 and parts[2] == "camera" and parts[4] == "image"


def _commands(scan: Scan, keys: Keys, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), twists (N, 6)) of the recorded commands, by their recorded (log) time."""
    name = topic(keys.cmd_ee_velocity)
    ts, tw = [], []
    for m in scan.messages:
        if scan.topic_of(m) != name:
            continue
        try:
            c = VelocityCommand.decode(m.data, name)
        except MessageError as e:
            raise RecordingError(f"{where}: malformed message on {name} at t={m.log_time * 1e-9:.3f}s "
                                 f"({str(e).removeprefix(name + ': ')})") from None
        ts.append(m.log_time * 1e-9)
        tw.append([*c.linear, *c.angular])
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts, dtype=float)[order], np.asarray(tw, dtype=float).reshape(-1, 6)[order]


def _image_times(scan: Scan, keys: Keys, name: str) -> np.ndarray:
    t_image, _ = camera_topics(keys, name)
    return np.sort(np.array([m.log_time * 1e-9 for m in scan.messages if scan.topic_of(m) == t_image]))


class _Writer:
    """Writes the chosen episodes into ``root`` (a fresh directory), then the metadata."""

    def __init__(self, root: Path, run, scan: Scan, keys: Keys, cameras: list[str], image_times: dict,
                 commands: tuple[np.ndarray, np.ndarray], result: LeRobotExport, task: str | None,
                 data_file_mb: float, video_file_mb: float, progress: Callable[[str], None] | None):
        self.root, self.run, self.scan, self.keys = root, run, scan, keys
        self.cameras, self.image_times, self.commands, self.result = cameras, image_times, commands, result
        self.task, self.progress = task, progress
        self.fps = result.fps
        self.data_limit, self.video_limit = data_file_mb * 1e6, video_file_mb * 1e6
        self.where = str(scan.path)
        self.episode_rows: list[dict] = []
        self.task_index: dict[str, int] = {}
        self.all_state: list[np.ndarray] = []
        self.all_action: list[np.ndarray] = []
        self.image_samples: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        self.joint_names: list[str] = []

    # ------------------------------------------------------------ per episode
    def write(self, episodes: list[Episode]) -> None:
        self.root.mkdir(parents=True)
        data = _ParquetFiles(self.root, self.fps, self.data_limit)
        videos = {c: _VideoFiles(self.root, f"observation.images.{c}", self.fps, self.result.vcodec,
                                 self.video_limit) for c in self.cameras}
        with open(self.scan.path, "rb") as f:
            from mcap.reader import make_reader
            reader = make_reader(f)
            try:
                for k, e in enumerate(episodes):
                    self._episode(k, e, data, videos, reader)
                    if self.progress is not None:
                        self.progress(f"episode {e.index} -> {k}: {self.episode_rows[-1]['length']} frames")
            finally:
                data.close()
                for v in videos.values():
                    v.close()
        self._metadata(videos)

    def _episode(self, k: int, e: Episode, data: "_ParquetFiles", videos: dict, reader) -> None:
        fps, res = self.fps, self.result
        grid = frame_times(float(e.t[0]), float(e.t[-1]), fps)
        n = grid.size
        self.joint_names = self.joint_names or list(e.joint_names)
        if list(e.joint_names) != self.joint_names:
            raise RecordingError(f"{self.where}: episode {e.index} has joints {e.joint_names}, "
                                 f"the others {self.joint_names}")
        state = np.hstack([interpolate(e.t, e.q, grid), interpolate(e.t, e.ee_position, grid),
                           interpolate_quaternions(e.t, e.ee_orientation, grid)]).astype(np.float32)
        if res.action == "command":
            t_cmd, twist = self.commands
            action = held_commands(t_cmd, twist, grid)
        else:
            action = np.hstack([interpolate(e.t, e.ee_velocity, grid), interpolate(e.t, e.ee_angular_velocity, grid)])
        action = action.astype(np.float32)
        task = self.task or (e.events[0].task if e.events and e.events[0].task else self.run.task)
        ti = self.task_index.setdefault(task, len(self.task_index))
        start = res.frames
        row: dict[str, Any] = {"episode_index": k, "tasks": [task], "length": n}
        row.update(data.add(k, start, state, action, ti))
        row["dataset_from_index"], row["dataset_to_index"] = start, start + n
        stats = {"observation.state": feature_stats(state), "action": feature_stats(action)}
        for name in self.cameras:
            loc, sample = self._video(e, name, grid, videos[name], reader)
            row.update(loc)
            stats[f"observation.images.{name}"] = _image_stats(sample, n)
            self.image_samples[name].append(sample)
        ts = (np.arange(n) / fps).astype(np.float32)
        for col, v in (("timestamp", ts), ("frame_index", np.arange(n)), ("episode_index", np.full(n, k)),
                       ("index", np.arange(start, start + n)), ("task_index", np.full(n, ti))):
            stats[col] = feature_stats(v[:, None])
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        for feat, st in stats.items():
            for s, v in st.items():
                row[f"stats/{feat}/{s}"] = np.asarray(v).tolist()
        self.episode_rows.append(row)
        self.all_state.append(state)
        self.all_action.append(action)
        res.episodes.append(e.index)
        res.frames += n

    def _video(self, e: Episode, name: str, grid: np.ndarray, video: "_VideoFiles", reader):
        """Encode camera ``name`` at the grid's frames; returns its episode columns and sampled frames."""
        t_image, _ = camera_topics(self.keys, name)
        lo, hi = int((grid[0] - 0.5) * 1e9), int((grid[-1] + 0.5) * 1e9)
        msgs = [(m.log_time * 1e-9, m.data) for _, _, m in reader.iter_messages(topics=[t_image], starting_at=lo,
                                                                                 ending_at=hi)]
        t_src = np.array([t for t, _ in msgs])
        pick = nearest(t_src, grid)
        age = float(np.max(np.abs(t_src[pick] - grid))) * 1e3
        self.result.image_age_ms[name] = max(self.result.image_age_ms.get(name, 0.0), age)
        sample_at = set(np.linspace(0, grid.size - 1, min(IMAGE_STAT_FRAMES, grid.size)).round().astype(int).tolist())
        samples = []
        loc = video.begin_episode()
        last, rgb = -1, None
        for i, j in enumerate(pick):
            if j != last:
                rgb = self._decode(msgs[j][1], t_image, msgs[j][0], name)
                last = j
            video.frame(rgb)
            if i in sample_at:
                samples.append(rgb)
        loc.update(video.end_episode(grid.size))
        h, w = rgb.shape[:2]
        if self.result.cameras.setdefault(name, (h, w)) != (h, w):
            raise RecordingError(f"{self.where}: camera {name!r} changes size to {w}x{h} in episode {e.index}")
        return {f"videos/observation.images.{name}/{k}": v for k, v in loc.items()}, np.stack(samples)

    def _decode(self, payload: bytes, where: str, t: float, name: str) -> np.ndarray:
        from sim.world.camera import decode_jpeg, size_ok
        try:
            img = CompressedImage.decode(payload, where)
            rgb = decode_jpeg(img.data) if img.format == "jpeg" else _decode_png(img.data)
        except (MessageError, ValueError) as e:
            raise RecordingError(f"{self.where}: bad image on {where} at t={t:.3f}s ({e})") from None
        if not size_ok(rgb.shape[1], rgb.shape[0]):
            raise RecordingError(f"{self.where}: camera {name!r} images are {rgb.shape[1]}x{rgb.shape[0]}: "
                                 "video needs even sizes of at least 64x48")
        return rgb

    # ------------------------------------------------------------ metadata
    def _metadata(self, videos: dict) -> None:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        res, root = self.result, self.root
        res.tasks = list(self.task_index)
        features: dict[str, dict] = {
            "observation.state": {"dtype": "float32", "shape": [7 + len(STATE_EE_NAMES)],
                                  "names": [f"{j}.pos" for j in self.joint_names] + STATE_EE_NAMES},
            "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": ACTION_NAMES},
        }
        features["observation.state"]["shape"] = [len(features["observation.state"]["names"])]
        for name in self.cameras:
            h, w = res.cameras[name]
            features[f"observation.images.{name}"] = {"dtype": "video", "shape": [h, w, 3],
                                                      "names": ["height", "width", "channels"],
                                                      "info": videos[name].info}
        features.update(json.loads(json.dumps(DEFAULT_FEATURES)))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE, "total_episodes": len(res.episodes),
                "total_frames": res.frames, "total_tasks": len(res.tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": res.fps,
                "splits": {"train": f"0:{len(res.episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                               if self.cameras else None),
                "features": features}
        meta = root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True)
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        pd.DataFrame({"task_index": list(self.task_index.values())},
                     index=pd.Index(list(self.task_index), name="task")).to_parquet(meta / "tasks.parquet")
        columns = {k: [r[k] for r in self.episode_rows] for k in self.episode_rows[0]}
        pq.write_table(pa.Table.from_pydict(columns), meta / "episodes" / "chunk-000" / "file-000.parquet")
        n = res.frames
        stats: dict[str, dict] = {"observation.state": feature_stats(np.vstack(self.all_state)),
                                  "action": feature_stats(np.vstack(self.all_action))}
        for name in self.cameras:
            stats[f"observation.images.{name}"] = _image_stats(np.concatenate(self.image_samples[name]), n)
        lengths = [r["length"] for r in self.episode_rows]
        stats["timestamp"] = feature_stats(np.concatenate([np.arange(m) / res.fps for m in lengths])[:, None])
        stats["frame_index"] = feature_stats(np.concatenate([np.arange(m) for m in lengths])[:, None])
        stats["episode_index"] = feature_stats(np.concatenate([np.full(m, k) for k, m in enumerate(lengths)])[:, None])
        stats["index"] = feature_stats(np.arange(n)[:, None])
        stats["task_index"] = feature_stats(np.concatenate(
            [np.full(m, self.task_index[r["tasks"][0]]) for m, r in zip(lengths, self.episode_rows)])[:, None])
        (meta / "stats.json").write_text(json.dumps({f: {s: np.asarray(v).tolist() for s, v in st.items()}
                                                     for f, st in stats.items()}, indent=2))
        (root / "README.md").write_text(_card(info, res, self.run, self.where))


def _image_stats(frames: np.ndarray, count: int) -> dict[str, np.ndarray]:
    """Per-channel statistics in 0..1 of sampled uint8 frames (N, H, W, 3), shaped (3, 1, 1) as LeRobot's.

    From each channel's 256-bin histogram: exact for 8-bit pixels, and cheap (no float copy of the frames)."""
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *[f"q{int(round(q * 100)):02d}"
                                                                         for q in QUANTILES])}
    levels = np.arange(256, dtype=np.float64)
    for c in range(3):
        h = np.bincount(frames[..., c].ravel(), minlength=256).astype(np.float64)
        n = h.sum()
        mean = float(h @ levels / n)
        cdf = np.cumsum(h) / n
        nz = np.flatnonzero(h)
        out["min"].append(levels[nz[0]])
        out["max"].append(levels[nz[-1]])
        out["mean"].append(mean)
        out["std"].append(float(np.sqrt(max(h @ (levels - mean) ** 2 / n, 0.0))))
        for q in QUANTILES:
            out[f"q{int(round(q * 100)):02d}"].append(float(np.searchsorted(cdf, q)))
    st = {k: (np.asarray(v) / 255.0).reshape(3, 1, 1) for k, v in out.items()}
    st["count"] = np.array([count])
    return st


def _decode_png(data: bytes) -> np.ndarray:
    import io

    from PIL import Image
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


class _ParquetFiles:
    """``data/chunk-CCC/file-FFF.parquet``: one row group per episode, a new file past the size limit."""

    def __init__(self, root: Path, fps: int, limit: float):
        self.root, self.fps, self.limit = root, fps, limit
        self.chunk = self.file = 0
        self.writer = None
        self.path: Path | None = None

    def add(self, episode: int, start: int, state: np.ndarray, action: np.ndarray, task_index: int) -> dict:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.writer is not None and self.path.stat().st_size >= self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        n = state.shape[0]
        table = pa.table({
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel(), pa.float32()),
                                                                   state.shape[1]),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel(), pa.float32()), action.shape[1]),
            "timestamp": pa.array((np.arange(n) / self.fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, episode, dtype=np.int64)),
            "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
            "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
        })
        if self.writer is None:
            self.path = self.root / "data" / f"chunk-{self.chunk:03d}" / f"file-{self.file:03d}.parquet"
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, table.schema, compression="snappy")
        self.writer.write_table(table, row_group_size=n)
        return {"data/chunk_index": self.chunk, "data/file_index": self.file}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _VideoFiles:
    """``videos/KEY/chunk-CCC/file-FFF.mp4`` of one camera: episodes back to back, a new file past the limit."""

    def __init__(self, root: Path, key: str, fps: int, vcodec: str, limit: float):
        self.root, self.key, self.fps, self.vcodec, self.limit = root, key, fps, vcodec, limit
        self.chunk = self.file = 0
        self.container = self.stream = None
        self.path: Path | None = None
        self.frames_in_file = self.bytes_in_file = 0
        self.info: dict = {}

    def begin_episode(self) -> dict:
        if self.container is not None and self.bytes_in_file >= self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        return {"chunk_index": self.chunk, "file_index": self.file, "from_timestamp": self.frames_in_file / self.fps}

    def frame(self, rgb: np.ndarray) -> None:
        import av

        if self.container is None:
            self._open(rgb.shape[1], rgb.shape[0])
        elif (rgb.shape[1], rgb.shape[0]) != (self.stream.width, self.stream.height):
            raise RecordingError(f"{self.key}: frames change size to {rgb.shape[1]}x{rgb.shape[0]}")
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self.stream.encode(vf):
            self.bytes_in_file += packet.size       # the muxer writes lazily: count what it was given
            self.container.mux(packet)
        self.frames_in_file += 1

    def end_episode(self, n: int) -> dict:
        return {"to_timestamp": self.frames_in_file / self.fps}

    def _open(self, width: int, height: int) -> None:
        import av

        os.environ.setdefault("SVT_LOG", "1")           # SVT-AV1 prints its banner on stderr otherwise
        codec, options = VIDEO_CODECS[self.vcodec]
        self.path = self.root / "videos" / self.key / f"chunk-{self.chunk:03d}" / f"file-{self.file:03d}.mp4"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w", options={"movflags": "faststart"})
        self.stream = self.container.add_stream(codec, self.fps, options=dict(options))
        self.stream.pix_fmt = "yuv420p"
        self.stream.width, self.stream.height = width, height
        self.frames_in_file = self.bytes_in_file = 0
        if not self.info:
            self.info = {"video.height": height, "video.width": width,
                         "video.codec": {"libsvtav1": "av1", "libx264": "h264"}[codec], "video.pix_fmt": "yuv420p",
                         "video.fps": self.fps, "video.channels": 3, "has_audio": False, "is_depth_map": False,
                         "video.g": int(options["g"]), "video.crf": int(options["crf"]),
                         "video.preset": int(options["preset"]) if options["preset"].isdigit() else options["preset"]}

    def close(self) -> None:
        if self.container is None:
            return
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        self.container = self.stream = None
        self.frames_in_file = self.bytes_in_file = 0      # the next file starts at its own time 0


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def _card(info: dict, res: LeRobotExport, run, where: str) -> str:
    f = info["features"]
    cams = "\n".join(f"- `observation.images.{n}`: {w}x{h} camera `{n}` (sim/world/camera.py states its pose and "
                     f"intrinsics), {res.vcodec}" for n, (h, w) in res.cameras.items()) or "- no cameras"
    act = ("the commanded end-effector twist in force at the frame (zero past the robot's 50 ms deadline)"
           if res.action == "command" else "the measured end-effector twist (kinesthetic teaching: the hand's motion)")
    return f"""# LeRobot dataset exported by lfd-panda

Source: `{where}` ({run.source} recording of task `{run.task}`, {run.software}); `collect export --format lerobot`.
LeRobot codebase {CODEBASE_VERSION}, {res.fps} fps, {info['total_episodes']} episodes, {info['total_frames']} frames.

- `observation.state` {f['observation.state']['names']}: joint angles (rad) and end-effector pose (m, quaternion
  x y z w), world frame, interpolated onto the frame grid
- `action` {f['action']['names']}: {act}; m/s and rad/s, world frame (what `panda/cmd/ee_velocity` takes)
{cams}

Load it: `LeRobotDataset("local/NAME", root="<this directory>")`.
"""
