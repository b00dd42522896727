"""LeRobot v3.0 input: episodes of a local dataset, read lazily through formats.lerobot_v3. Such a source is
D itself: D_A / D_H point into its own files."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tread_local.episodes import Episode
from tread_local.formats.lerobot_v3 import CODEBASE_VERSION, INFO_PATH, DatasetError, LeRobotV3Dataset
from tread_local.formats.lerobot_v3.reader import read_json_object
from tread_local.formats.lerobot_v21 import READ_VERSIONS
from tread_local.sources.base import Source, VideoMode
from tread_local.sources.copy import Conversion

V1_INFO_PATH = "meta_data/info.json"  # LeRobot v1.x's


@dataclass(frozen=True)
class LeRobotV3Source(Source):
    format = "lerobot_v3"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return lerobot_version(path) == CODEBASE_VERSION

    def episodes(self, camera: str | None, out: Path) -> list[Episode]:
        return open_lerobot_v3(self.path, camera)

    def d_copy(self, out: Path, video_mode: VideoMode) -> Conversion | None:
        return None


def lerobot_version(path: Path) -> str | None:
    """The codebase_version of the LeRobot dataset folder `path` (None: no meta/info.json); DatasetError for
    one that tread does not read (v1.x included), naming the way out."""
    if path.is_dir() and (path / INFO_PATH).is_file():
        return _read_version(path / INFO_PATH)
    if path.is_dir() and (path / V1_INFO_PATH).is_file():
        _read_version(path / V1_INFO_PATH)  # raises: no version before v2.0 is read
    return None


def _read_version(info_path: Path) -> str:
    version = read_json_object(info_path).get("codebase_version")
    if version == CODEBASE_VERSION or version in READ_VERSIONS:
        return version
    raise DatasetError(
        f"{info_path}: field 'codebase_version' is {version!r}; tread reads LeRobot {CODEBASE_VERSION}, "
        f"{', '.join(reversed(READ_VERSIONS))} datasets (a v1.x one: convert it with lerobot 0.3.3's "
        "python -m lerobot.datasets.v2.convert_dataset_v1_to_v2, then pass the v2.0 folder)"
    )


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
    episode's first task, or "" when it has none. Frames, arrays and frames identities (the reader's
    frames_identity: the mp4's path, size and the episode's span in it) are read only when an Episode asks for them.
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
                read_identity=functools.partial(dataset.frames_identity, meta.index),
            )
        )
    return episodes
