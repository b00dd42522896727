"""Episodes of a local LeRobot v2.1 or v2.0 dataset, read lazily through formats.lerobot_v21 (nothing converted)."""

from __future__ import annotations

from pathlib import Path

from tread_local.episodes import Episode
from tread_local.formats.lerobot_v21 import LeRobotV21Dataset
from tread_local.sources.lerobot_v3 import dataset_episodes


def open_lerobot_v21(root: str | Path, camera: str | None = None) -> list[Episode]:
    """One Episode per dataset episode, in episode_index order, as open_lerobot_v3 gives them."""
    return dataset_episodes(LeRobotV21Dataset(root), camera)
