"""The input formats: one module each, holding a Source (sources/base.py), tried in SOURCES' order by open_source;
and which of a source's episodes a run relabels."""

from __future__ import annotations

import json
import random
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError

from tread_local.config import RunConfig, SelectSection
from tread_local.episodes import Episode, EpisodeError
from tread_local.errors import ConfigError, validation_lines
from tread_local.formats.lerobot_v3 import INFO_PATH, DatasetError
from tread_local.sources.base import Source
from tread_local.sources.lerobot_v3 import LeRobotV3Source
from tread_local.sources.lerobot_v21 import LeRobotV21Source
from tread_local.sources.libero_hdf5 import SUFFIXES, LiberoHdf5Source
from tread_local.sources.rlds import FEATURES_FILE as RLDS_FEATURES
from tread_local.sources.rlds import INFO_FILE as RLDS_INFO
from tread_local.sources.rlds import RldsSource

# The input formats, in the order open_source tries them: the first whose detect(path) holds reads the path.
SOURCES: tuple[type[Source], ...] = (
    LeRobotV3Source,
    LeRobotV21Source,
    RldsSource,
    LiberoHdf5Source,
)


def open_source(path: str | Path, options: Mapping[str, Any] | None = None, where: str = "config") -> Source:
    """The dataset at `path` as the Source of its format, the first of SOURCES that detects it: a folder with
    meta/info.json is LeRobot v3.0 or v2.1 / v2.0 (its codebase_version says which), one with dataset_info.json
    and features.json an RLDS (TFDS) builder folder, a .hdf5/.h5 file or a folder of them LIBERO HDF5; anything
    else raises DatasetError. `options` (a config's source.options) are checked against that format's options
    model: a ConfigError naming the field (`where`: the config file). Called once per command; the Source is
    handed down."""
    path = Path(path)
    for kind in SOURCES:
        if kind.detect(path):
            try:
                checked = kind.options_model.model_validate(dict(options or {}))
            except ValidationError as e:
                raise ConfigError("\n".join(validation_lines(e, where, prefix=("source", "options")))) from None
            return kind(path, checked)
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


def config_source(config: RunConfig, where: str = "config") -> Source:
    """The dataset a run config names, as its format's Source: open_source with the config's source.options."""
    return open_source(config.dataset, config.source.options, where)


def check_output(config: RunConfig, source: Source) -> None:
    """Refuse an output folder that is the dataset or lies inside it: a run writes its lock, cache,
    labels and datasets there."""
    out, data = config.output_dir.resolve(), Path(source.path).resolve()
    if out == data or data in out.parents:
        where = "the dataset" if out == data else f"inside the dataset {source.path}"
        raise ConfigError(
            f"field 'output': {config.output_dir} is {where}; a run writes its labels and datasets there: choose a "
            "folder outside it (default: <dataset>.tread beside the dataset)"
        )


def run_episodes(config: RunConfig, source: Source) -> list[Episode]:
    """The episodes of `source` a run config names (`episodes`, in its order; default: all), then those its
    `select` section keeps, metadata only."""
    episodes = source.episodes(config.camera, config.output_dir)
    if config.episodes is not None:
        by_index = {ep.index: ep for ep in episodes}
        missing = [i for i in config.episodes if i not in by_index]
        if missing:
            raise EpisodeError(f"{config.dataset}: episodes {missing} not in the dataset (field 'episodes')")
        episodes = [by_index[i] for i in config.episodes]
    return select_episodes(episodes, config.select)


SUMMARY_FILE = "summary.json"  # a finished run's record, in its output folder (tread_local/finish.py writes it)


class RecordedSelection(SelectSection):
    """How a finished run chose its episodes, as its summary.json records them (`selection_record`)."""

    episodes: list[int] | None = None  # the run's `episodes`; its `select` fields are this model's own
    selected: int = Field(ge=0)  # how many episodes they kept

    def applied(self, config: RunConfig) -> RunConfig:
        """`config` choosing its episodes as the run did."""
        select = SelectSection.model_validate(self.model_dump(exclude={"episodes", "selected"}))
        return config.model_copy(update={"episodes": self.episodes, "select": select})


def selection_record(config: RunConfig, selected: int) -> dict[str, object]:
    """What summary.json records as `selection`: the run's `episodes` and `select`, and how many they kept."""
    return {"episodes": config.episodes, **config.select.model_dump(), "selected": selected}


def recorded_selection(out: Path) -> RecordedSelection | None:
    """The selection the summary.json of the run in output folder `out` records; None where there is no such file or
    no `selection` in it (a run that never finished, or one older than the record). A malformed record is a
    ConfigError naming the file and the field."""
    summary = out / SUMMARY_FILE
    if not summary.is_file():
        return None
    try:
        record = json.loads(summary.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{summary}: not JSON ({e})") from None
    if not isinstance(record, dict) or record.get("selection") is None:
        return None
    try:
        return RecordedSelection.model_validate(record["selection"])
    except ValidationError as e:
        raise ConfigError(validation_lines(e, str(summary), prefix=("selection",))[0]) from None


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
