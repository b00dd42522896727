"""Episodes of a local LeRobot v3.0 dataset, read lazily through formats.lerobot_v3."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

from tread_local.episodes import Episode
from tread_local.formats.lerobot_v3 import DatasetError, LeRobotV3Dataset


def open_lerobot_v3(root: str | Path, camera: str | None = None) -> list[Episode]:
    """One Episode per dataset episode, in meta/episodes order (see dataset_episodes)."""
    return dataset_episodes(LeRobotV3Dataset(root), camera)


def dataset_episodes(
    dataset: LeRobotV3Dataset, camera: str | None = None, numbering: Sequence[int] | None = None
) -> list[Episode]:
    """One Episode per episode of an opened dataset, in its episodes' order; `numbering` gives each its
    Episode.index (a copy's source numbers; default: its episode_index).

    `camera` is the configured camera key (default: the first camera feature, camera_keys). It comes first in
    every Episode.cameras, followed by the dataset's other video keys. The instruction is the
    episode's first task, or "" when it has none. Frames and arrays are read only when an Episode asks for them.
    """
    if not dataset.camera_keys:
        raise DatasetError(f"{dataset.root}: no video features, so no camera to read")
    chosen = dataset.camera_keys[0] if camera is None else camera
    dataset.check_camera(chosen)
    cameras = (chosen, *(k for k in dataset.camera_keys if k != chosen))
    episodes = []
    for meta in dataset.episodes:
        # An episode without a task is kept (instruction ""), so that only that episode fails.
        episodes.append(
            Episode(
                source=str(dataset.root),
                index=meta.index if numbering is None else numbering[meta.index],
                instruction=meta.tasks[0] if meta.tasks else "",
                fps=dataset.fps,
                length=meta.length,
                cameras=cameras,
                read_frames=functools.partial(dataset.decode_frames, meta.index),
                read_arrays=functools.partial(dataset.read_arrays, meta.index),
            )
        )
    return episodes
