"""The one interface of an input format: a `Source` is a dataset path, its format's typed options and what
detection learned, opened once per command (sources.open_source) and handed down as plain, picklable data
to the runner, its preparation workers, the Ray actors and the exports.

A format is one module under sources/ holding one Source subclass (and its options model), and one line
in sources.SOURCES, the ordered registry open_source tries."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict

from tread_local.episodes import Episode
from tread_local.sources.copy import Conversion

D_DIR = "D"  # the LeRobot v3.0 copy of a source in another format, in the run's output folder
VideoMode = Literal["hardlink", "symlink", "copy"]  # how D links the source's mp4 files (export.video_mode)


class SourceOptions(BaseModel):
    """A format's settings, `source.options` in a run config, checked against the detected format's model
    when the source is opened. The base takes none."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class Source(ABC):
    """A dataset of one input format. `path`: the dataset's folder or file; `options`: its format's options."""

    format: ClassVar[str]  # the format's name, as D's record (meta/tread_source.json) names it
    options_model: ClassVar[type[SourceOptions]] = SourceOptions

    path: Path
    options: SourceOptions

    @classmethod
    @abstractmethod
    def detect(cls, path: Path) -> bool:
        """Whether `path` is a dataset of this format; DatasetError (one line) for one that is of this format
        but cannot be read (e.g. a LeRobot version tread does not read)."""

    @abstractmethod
    def episodes(self, camera: str | None, out: Path) -> list[Episode]:
        """Every episode, in index order, metadata only (frames, arrays and the frames identity a rerun compares,
        Episode.frames_identity, are read when asked for); `camera` (default: the dataset's first) first in
        Episode.cameras. `out`: the run's output folder, where a format read through its LeRobot copy (RLDS) keeps it
        (`d_copy`)."""

    @abstractmethod
    def d_copy(self, out: Path, video_mode: VideoMode) -> Conversion | None:
        """D, the LeRobot v3.0 copy at `<out>/D` that D_A / D_H point into, kept while complete and current,
        else (re)written; None where the source is a LeRobot v3.0 dataset, and so D itself."""

    def files(self) -> list[Path]:
        """The source's files (what D's size is measured against, and what a copy's hard links share)."""
        return [p for p in self.path.rglob("*") if p.is_file()]
