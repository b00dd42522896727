"""The LeRobot v3.0 layout: where a dataset's files lie, the per-frame columns every dataset has, and how a
derived dataset's files are put in place (linked, or copied).

Layout (as lerobot 0.4.4 reads it)::

    meta/info.json                              codebase_version, fps, features, path patterns
    meta/stats.json                             dataset-level stats per numeric / video feature
    meta/tasks.parquet                          one row per task: task string (pandas index), task_index
    meta/episodes/chunk-XXX/file-XXX.parquet    one row per episode: tasks, length, data and video
                                                file indices, videos/<key>/from_timestamp, stats/...
    data/chunk-XXX/file-XXX.parquet             one row per frame, episodes in order
    videos/<key>/chunk-XXX/file-XXX.mp4         one or more episodes per file, back to back

Frame ``i`` of an episode is shown at ``videos/<key>/from_timestamp + i / fps`` seconds of its mp4.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tread_local.atomic import FolderKind

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk folder, lerobot's default
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
# What the dataset writers replace: a LeRobot dataset (any version has meta/info.json), never a folder of other files.
LEROBOT_DATASET = FolderKind("a LeRobot dataset", (INFO_PATH,))

# Per-frame columns every v3.0 dataset has; the writers renumber them, read_arrays leaves them out.
BOOKKEEPING_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    _parent_made(path).write_text(json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def _parent_made(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# Errors of os.link that mean "this filesystem cannot hard-link here", so copying is the answer.
_NO_HARDLINK_ERRNOS = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP}


def _place_file(source: Path, staged: Path, final: Path, mode: str) -> bool:
    """Put `source` at `staged` (which will move to `final`); True if its bytes were copied."""
    _parent_made(staged)
    if mode == "symlink":
        # Relative to where the link will live after the rename, so the pair can move together.
        os.symlink(os.path.relpath(source, final.parent), staged)
        return False
    if mode == "hardlink":
        try:
            os.link(source, staged)
            return False
        except OSError as exc:
            if exc.errno not in _NO_HARDLINK_ERRNOS:
                raise
    shutil.copyfile(source, staged)
    return True
