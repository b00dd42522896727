"""A LeRobot v3.0 copy of a source held in another format (LIBERO HDF5, RLDS), and the record beside it.

``meta/tread_source.json`` records, for each copy episode in order, the source episode it comes from;
the skipped ones with their errors; the options; and the source files' sizes and mtimes, by which
`reused_copy` knows that an existing copy is complete and current. The record is written after the
dataset, so a copy without it counts as unfinished.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tread_local.atomic import check_replaceable, write_atomic
from tread_local.formats.lerobot_v3 import INFO_PATH, DatasetError
from tread_local.formats.lerobot_v3.layout import LEROBOT_DATASET

SOURCE_MAP_PATH = "meta/tread_source.json"


@dataclass(frozen=True)
class Conversion:
    root: Path  # the LeRobot v3.0 copy
    source_episodes: tuple[int, ...]  # for each copy episode, in order: its episode index in the source
    skipped: tuple[tuple[int, str], ...]  # (source episode index, why it was left out)
    frames: int
    reused: bool  # an existing complete copy was kept

    def __rich__(self) -> str:
        """What `tread convert libero` prints: console markup, one line each (print it with soft_wrap=True)."""
        return "\n".join(
            [
                *(f"[red]skipped[/red] {error}" for _, error in self.skipped),
                f"LeRobot v3.0 dataset: {self.root} ({len(self.source_episodes)} episodes, {self.frames} frames, "
                f"{len(self.skipped)} skipped; which demo each episode is: {self.root / SOURCE_MAP_PATH})",
            ]
        )

    def index_of(self, source_episode: int) -> int:
        """The copy's episode index of a source episode; DatasetError if it was skipped."""
        if source_episode not in self._positions:
            why = dict(self.skipped).get(source_episode, "not in the source")
            raise DatasetError(f"{self.root}: source episode {source_episode} is not in the LeRobot copy ({why})")
        return self._positions[source_episode]

    @functools.cached_property
    def _positions(self) -> dict[int, int]:
        return {s: i for i, s in enumerate(self.source_episodes)}


def fingerprint(files: tuple[Path, ...]) -> list[dict[str, Any]]:
    """Each file's absolute path, size and mtime: what tells that a source changed."""
    stats = [(f.resolve(), f.stat()) for f in files]
    return [{"path": str(p), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns} for p, st in stats]


def read_record(out: Path) -> dict[str, Any]:
    """The record of the copy at `out`, or {} when it has none (or it is not a JSON object)."""
    return _read_json(out / SOURCE_MAP_PATH)


def copy_numbering(root: Path) -> tuple[int, ...] | None:
    """For each episode of the copy at `root`, in order, the source episode it comes from (labels.jsonl's
    numbering); None when `root` is no copy (a LeRobot v3.0 source is numbered as it numbers itself)."""
    episodes = read_record(root).get("episodes")
    return None if episodes is None else tuple(e["source_episode"] for e in episodes)


def write_record(out: Path, record: dict[str, Any]) -> None:
    """Write the record, last: it marks the copy at `out` complete."""
    write_atomic(out / SOURCE_MAP_PATH, json.dumps(record, indent=2, ensure_ascii=False) + "\n")


def reused_copy(out: Path, wanted: dict[str, Any]) -> Conversion | None:
    """The copy at `out` if it is complete and its record's format, source, options and files (the
    source's fingerprint as it is now) are `wanted`'s; else None."""
    record, info = read_record(out), _read_json(out / INFO_PATH)
    if any(record.get(key) != wanted[key] for key in ("format", "source", "options", "files")) or info.get(
        "total_episodes"
    ) != len(record.get("episodes", [])):
        return None
    return conversion(out, record, int(info.get("total_frames", 0)), reused=True)


def conversion(out: Path, record: dict[str, Any], frames: int, reused: bool) -> Conversion:
    """The Conversion a record describes."""
    written = tuple(e["source_episode"] for e in record["episodes"])
    skipped = tuple((e["source_episode"], e["error"]) for e in record.get("skipped", []))
    return Conversion(out, written, skipped, frames, reused)


def check_output(source: Path, out: Path) -> None:
    """Refuse outputs whose replacement would delete the source or a folder that is not a dataset."""
    src, dst = source.resolve(), out.resolve()
    if dst == src or src.is_relative_to(dst):
        raise DatasetError(f"{out}: the output folder must not be the source {source} or contain it")
    check_replaceable(out, LEROBOT_DATASET, "choose another --output")


def _read_json(path: Path) -> dict[str, Any]:
    """A JSON object from `path`, or {} when it is missing or not one."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}
