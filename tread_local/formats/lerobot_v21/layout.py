"""The LeRobot v2.1 layout (and v2.0's, which differs only in its stats files): where a dataset's files lie.

Layout (as lerobot 0.3.3, the last release of the v2.1 codebase, reads it: ``datasets/utils.py`` and
``LeRobotDatasetMetadata`` / ``LeRobotDataset`` in ``datasets/lerobot_dataset.py``; the commit openpi
pins, 0cf8648, has the same paths, ``load_hf_dataset``, ``get_episode_data_index`` and ``__getitem__``
under ``lerobot/common/datasets/``)::

    meta/info.json             codebase_version "v2.1", fps, features, data_path / video_path patterns,
                               total_episodes / frames / tasks / videos / chunks, chunks_size, splits
    meta/episodes.jsonl        one line per episode: episode_index, tasks (list of strings), length
    meta/tasks.jsonl           one line per task: task_index, task
    meta/episodes_stats.jsonl  one line per episode: episode_index, stats {feature: min/max/mean/std/count}
                               (v2.1 only)
    meta/stats.json            dataset-level stats (v2.0's only stats; lerobot 0.3.3 recomputes a v2.1
                               dataset's from episodes_stats, and writes none itself)
    data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet
    videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4

``episode_chunk`` = episode_index // chunks_size (1000). The reader concatenates data/ in file order and
takes episode e's rows to be rows [sum of lengths before e, + length e), so ``index`` runs 0..N-1 in that
order. Frame i of an episode is queried at its row's ``timestamp`` (= i / fps, restarting at 0 in
every episode) in the episode's own mp4, within ``tolerance_s`` (1e-4 s). Task = ``tasks[task_index]``.
"""

from __future__ import annotations

CODEBASE_VERSION = "v2.1"  # what the writer writes
READ_VERSIONS = ("v2.0", "v2.1")  # what the reader reads
INFO_PATH = "meta/info.json"
EPISODES_PATH = "meta/episodes.jsonl"
TASKS_PATH = "meta/tasks.jsonl"
EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
STATS_PATH = "meta/stats.json"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
STAT_NAMES = ("min", "max", "mean", "std", "count")  # what lerobot 0.3.3's aggregate_stats reads
TOLERANCE_S = 1e-4  # lerobot's default tolerance_s between a row's timestamp and frame_index / fps
