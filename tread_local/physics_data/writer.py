"""Physics datasets on disk: simulated episodes written by the sample data's writer (LeRobot v3.0 plus
ground_truth.jsonl), one episode at a time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tread_local.physics_data.episodes import CAMERAS, simulate, split_specs
from tread_local.sample_data.render import IMAGE_SIZE
from tread_local.sample_data.writer import write_sample_dataset

ROBOT_TYPE = "panda"


def generate_physics_dataset(
    root: Path,
    *,
    split: str = "dev",
    episodes: int = 4,
    cameras: Sequence[str] = tuple(CAMERAS),
    image_size: int = IMAGE_SIZE,
) -> Path:
    """`episodes` scripted robosuite demos of a split's tasks in turn (physics_data.SPLITS), written at root
    as a LeRobot v3.0 dataset with root/ground_truth.jsonl; deterministic per split; returns root."""
    specs = split_specs(split, episodes)
    return write_sample_dataset(root, simulate(specs, cameras=cameras, image_size=image_size), robot_type=ROBOT_TYPE)
