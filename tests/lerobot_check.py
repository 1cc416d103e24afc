"""Run by the LeRobot virtualenv (Python 3.12, lerobot 0.7.1), never by ours: load exported datasets with
the real loader, offline, iterate every frame, and dump what it served for the test to cross-check.

    python lerobot_check.py OUT.json DATASET_DIR [DATASET_DIR ...]

For each dataset: ``LeRobotDataset("local/<dir name>", root=DIR)`` with ``HF_HUB_OFFLINE=1`` (set before
lerobot is imported: with every file present it never goes online); what its metadata reports (episodes,
frames, fps, features, camera keys, tasks); the policy-feature conversion (``dataset_to_policy_features``,
which needs camera ``names``); every item ``ds[i]`` for i in 0..len-1: state, action, timestamp, indices,
task string; and the decoded images (uint8, C x H x W) of the first, middle and last frame of each episode.
Arrays go to ``DIR.lerobot.npz``, the rest to OUT.json. Nothing here asserts: the test does, with the
recording in hand.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"            # before lerobot (and huggingface_hub) are imported

import numpy as np  # noqa: E402


def check(root: Path) -> dict:
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    ds = LeRobotDataset(f"local/{root.name}", root=root)
    meta = ds.meta
    policy = {k: {"type": str(v.type), "shape": list(v.shape)} for k, v in dataset_to_policy_features(meta.features).items()}
    n = len(ds)
    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                                              "episode_index", "index", "task_index")}
    tasks, images = [], {}
    episodes = meta.episodes
    wanted = set()
    for e in range(meta.total_episodes):
        a, b = int(episodes[e]["dataset_from_index"]), int(episodes[e]["dataset_to_index"])
        wanted |= {a, (a + b - 1) // 2, b - 1}
    for i in range(n):
        item = ds[i]
        for k in cols:
            cols[k].append(np.asarray(item[k]))
        tasks.append(item["task"])
        if i in wanted:
            for key in meta.camera_keys:
                images[f"{key}@{i}"] = np.round(np.asarray(item[key]) * 255.0).astype(np.uint8)
    arrays = {k: np.stack(v) for k, v in cols.items()}
    np.savez(str(root) + ".lerobot.npz", **arrays, **images)
    return {"lerobot": lerobot.__version__, "len": n, "num_frames": ds.num_frames, "num_episodes": ds.num_episodes,
            "total_frames": meta.total_frames, "total_episodes": meta.total_episodes, "fps": ds.fps,
            "features": meta.features, "camera_keys": meta.camera_keys, "video_keys": meta.video_keys,
            "tasks_table": {str(t): int(r.task_index) for t, r in meta.tasks.iterrows()},
            "tasks": tasks, "policy_features": policy,
            "episodes": [{k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in episodes[e].items()}
                         for e in range(meta.total_episodes)],
            "stats_keys": sorted(meta.stats) if meta.stats is not None else None,
            "video_backend": getattr(ds, "_video_backend", None)}


def main() -> int:
    out = Path(sys.argv[1])
    report = {str(Path(d)): check(Path(d)) for d in sys.argv[2:]}
    out.write_text(json.dumps(report, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
