"""Adapters that turn a source dataset on disk into tread_local.episodes.Episode records."""

from __future__ import annotations

import random
import re
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

from tread_local.config import RunConfig, SelectSection
from tread_local.episodes import Episode, EpisodeError
from tread_local.formats.lerobot_v3 import CODEBASE_VERSION, INFO_PATH, DatasetError
from tread_local.formats.lerobot_v3.reader import read_json_object
from tread_local.formats.lerobot_v21 import READ_VERSIONS
from tread_local.lock import output_lock

SourceKind = Literal["lerobot_v3", "lerobot_v21", "libero_hdf5", "rlds"]
V1_INFO_PATH = "meta_data/info.json"  # LeRobot v1.x's


def source_kind(path: str | Path) -> SourceKind:
    """Which reader a dataset path needs: a folder with meta/info.json is LeRobot v3.0 or v2.1 / v2.0 (its
    codebase_version says which); one with dataset_info.json and features.json an RLDS (TFDS) builder
    folder; a .hdf5/.h5 file, or a folder of them, is LIBERO HDF5. Anything else raises DatasetError."""
    from tread_local.sources.rlds import FEATURES_FILE as RLDS_FEATURES
    from tread_local.sources.rlds import INFO_FILE as RLDS_INFO
    from tread_local.sources.rlds import is_rlds_dir

    path = Path(path)
    if path.is_dir() and (path / INFO_PATH).is_file():
        return _lerobot_kind(path / INFO_PATH)
    if path.is_dir() and (path / V1_INFO_PATH).is_file():
        _lerobot_kind(path / V1_INFO_PATH)  # raises: no version before v2.0 is read
    if is_rlds_dir(path):
        return "rlds"
    from tread_local.sources.libero_hdf5 import (  # h5py only where it is needed
        SUFFIXES,
        is_hdf5_path,
    )

    if is_hdf5_path(path):
        return "libero_hdf5"
    if path.is_dir():
        raise DatasetError(
            f"{path}: not a LeRobot v3.0 dataset (no {INFO_PATH}) nor a folder of LIBERO HDF5 files "
            f"({', '.join('*' + s for s in SUFFIXES)}) nor an RLDS builder folder (no {RLDS_INFO} and {RLDS_FEATURES})"
        )
    if path.exists():
        raise DatasetError(
            f"{path}: not a dataset: need a LeRobot v3.0 folder or a LIBERO HDF5 file ({', '.join(SUFFIXES)})"
        )
    raise DatasetError(f"{path}: dataset folder or file does not exist")


def _lerobot_kind(info_path: Path) -> SourceKind:
    """lerobot_v3 or lerobot_v21 by the info.json's codebase_version; DatasetError naming any other version and
    the way out."""
    version = read_json_object(info_path).get("codebase_version")
    if version == CODEBASE_VERSION:
        return "lerobot_v3"
    if version in READ_VERSIONS:
        return "lerobot_v21"
    raise DatasetError(
        f"{info_path}: field 'codebase_version' is {version!r}; tread reads LeRobot {CODEBASE_VERSION}, "
        f"{', '.join(reversed(READ_VERSIONS))} datasets (a v1.x one: convert it with lerobot 0.3.3's "
        "python -m lerobot.datasets.v2.convert_dataset_v1_to_v2, then pass the v2.0 folder)"
    )


def open_source(path: str | Path, camera: str | None = None) -> list[Episode]:
    """The episodes of a LeRobot v3.0, v2.1 or v2.0 dataset or of LIBERO HDF5 demos (LIBERO's defaults: its
    control rate, images rotated upright), in index order; `camera` first in Episode.cameras. RLDS input
    is read through its copy in a run's output folder: `source_episodes`."""
    kind = source_kind(path)
    if kind == "lerobot_v3":
        from tread_local.sources.lerobot_v3 import open_lerobot_v3

        return open_lerobot_v3(path, camera)
    if kind == "lerobot_v21":
        from tread_local.sources.lerobot_v21 import open_lerobot_v21

        return open_lerobot_v21(path, camera)
    if kind == "rlds":
        raise DatasetError(f"{path}: an RLDS dataset is read through a run config (its rlds section and output)")
    from tread_local.sources.libero_hdf5 import open_libero_hdf5

    return open_libero_hdf5(path, camera)


def source_episodes(config: RunConfig) -> list[Episode]:
    """Every episode of the config's dataset: open_source's, or for RLDS input those of its LeRobot
    copy at `<output>/D` (converted first when missing or stale: sources/rlds.py)."""
    if source_kind(config.dataset) == "rlds":
        from tread_local.sources.rlds import open_rlds

        return open_rlds(config)
    return open_source(config.dataset, config.camera)


def config_episodes(config: RunConfig) -> list[Episode]:
    """The episodes a run config names (`episodes`, in its order; default: all), then those its
    `select` section keeps, metadata only."""
    episodes = source_episodes(config)
    if config.episodes is not None:
        by_index = {ep.index: ep for ep in episodes}
        missing = [i for i in config.episodes if i not in by_index]
        if missing:
            raise EpisodeError(f"{config.dataset}: episodes {missing} not in the dataset (field 'episodes')")
        episodes = [by_index[i] for i in config.episodes]
    return select_episodes(episodes, config.select)


def select_episodes(episodes: Sequence[Episode], select: SelectSection) -> list[Episode]:
    """`episodes` less those an `exclude` pattern matches (instruction, or the LIBERO file's name), then
    at most `per_task` of each instruction, drawn with a generator seeded by (seed, instruction): a task's
    draw does not depend on the other tasks or on the episodes' order. Order kept."""
    patterns = [re.compile(p) for p in select.exclude]
    file_name = {src: Path(src).name if Path(src).is_file() else "" for src in {ep.source for ep in episodes}}
    kept = [
        ep for ep in episodes if not any(p.search(ep.instruction) or p.search(file_name[ep.source]) for p in patterns)
    ]
    if select.per_task is None:
        return kept
    by_task: dict[str, list[int]] = {}
    for ep in kept:
        by_task.setdefault(ep.instruction, []).append(ep.index)
    chosen = set()
    for task, indices in by_task.items():
        draw = random.Random(f"{select.seed}\0{task}")  # str seeds hash with sha512: the same in every process
        chosen.update(draw.sample(sorted(indices), min(select.per_task, len(indices))))
    return [ep for ep in kept if ep.index in chosen]


def run_camera(config: RunConfig, episodes: Iterable[Episode]) -> str:
    """The camera the stages show: the config's, or the dataset's first ("" for no episodes)."""
    return config.camera or next((ep.cameras[0] for ep in episodes), "")


@contextmanager
def run_lock(config: RunConfig) -> Iterator[None]:
    """The lock of the config's output folder (tread_local/lock.py), taken once its dataset is known
    to be a dataset: a missing or mistyped dataset path creates no output folder."""
    source_kind(config.dataset)
    with output_lock(config.output_dir):
        yield
