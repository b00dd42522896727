"""Read a LeRobot v2.1 dataset with a real v2.1 lerobot release, the way openpi's data loader does,
and dump what it returns to an .npz; run in a subprocess by tests/hooks/test_openpi_v21.py.

    PYTHONPATH=<lerobot 0.3.3 + datasets 3.6 dir> HF_LEROBOT_HOME=<home> \\
        python lerobot_v21_reader.py HORIZON REPO_ID OUT.npz [REPO_ID OUT.npz ...]

openpi (src/openpi/training/data_loader.py, create_torch_dataset) builds ``LeRobotDatasetMetadata(repo_id)``
and ``LeRobotDataset(repo_id, delta_timestamps={key: [t / fps for t in range(action_horizon)]})`` with no
root, so the dataset must lie at $HF_LEROBOT_HOME/<repo_id>; the prompt is ``meta.tasks[task_index]``
(transforms.PromptFromLeRobotTask).

Every frame of every episode is decoded the way ``LeRobotDataset._query_videos`` does for one item
(``decode_video_frames(root / meta.get_video_file_path(episode, key), timestamps, tolerance_s,
backend)``), but with all of an episode's timestamps in one call (one decoder per file instead of
one per item); the first and last item of every episode also go through ``ds[i]`` whole, which
must give the same frames, the action chunk and its padding, and the task string.
"""

import json
import sys

import numpy as np


def to_uint8(t):
    """lerobot's float (..., C, H, W) in [0, 1] -> uint8 (..., H, W, C), as the test compares them."""
    return (t.permute(*range(t.ndim - 3), -2, -1, -3).numpy() * 255).round().astype(np.uint8)


def main(repo_id: str, out: str, horizon: int) -> None:
    import lerobot
    import torch
    from lerobot.datasets.lerobot_dataset import (
        CODEBASE_VERSION,
        LeRobotDataset,
        LeRobotDatasetMetadata,
    )
    from lerobot.datasets.video_utils import decode_video_frames

    meta = LeRobotDatasetMetadata(repo_id)
    ds = LeRobotDataset(
        repo_id, delta_timestamps={"action": [t / meta.fps for t in range(horizon)]}, video_backend="torchcodec"
    )
    cameras = list(meta.video_keys)
    columns = {
        k: torch.stack(ds.hf_dataset[k]).numpy()
        for k in ("observation.state", "action", "task_index", "episode_index", "index", "timestamp")
    }
    frames = {cam: [] for cam in cameras}
    items = {"item_index": [], "item_action": [], "item_action_is_pad": [], **{f"item_{cam}": [] for cam in cameras}}
    item_tasks = []
    for e in range(meta.total_episodes):
        start, end = int(ds.episode_data_index["from"][e]), int(ds.episode_data_index["to"][e])
        timestamps = columns["timestamp"][start:end].tolist()
        for cam in cameras:
            path = ds.root / meta.get_video_file_path(e, cam)
            frames[cam].append(to_uint8(decode_video_frames(path, timestamps, ds.tolerance_s, ds.video_backend)))
        for i in sorted({start, end - 1}):
            item = ds[i]
            items["item_index"].append(i)
            items["item_action"].append(item["action"].numpy())
            items["item_action_is_pad"].append(item["action_is_pad"].numpy())
            for cam in cameras:
                items[f"item_{cam}"].append(to_uint8(item[cam]))
            item_tasks.append(item["task"])
    info = {
        "lerobot_file": lerobot.__file__,
        "codebase_version": CODEBASE_VERSION,
        "tasks": {str(k): v for k, v in meta.tasks.items()},
        "episodes": {str(k): v for k, v in meta.episodes.items()},
        "item_tasks": item_tasks,
        "cameras": cameras,
        "len": len(ds),
        "stats_keys": sorted(meta.stats),
    }
    arrays = {k.replace("observation.", ""): v for k, v in columns.items()}
    arrays |= {f"frames_{cam}": np.concatenate(v) for cam, v in frames.items()}
    arrays |= {k: np.stack(v) for k, v in items.items()}
    np.savez(out, info=np.array(json.dumps(info)), **arrays)


if __name__ == "__main__":
    for repo, npz in zip(sys.argv[2::2], sys.argv[3::2], strict=True):  # one process: lerobot's import takes seconds
        main(repo, npz, int(sys.argv[1]))
