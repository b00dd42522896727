"""lerobot 0.6's language columns: sub-tasks, plans and task rephrasings stored inside a v3.0 dataset.

lerobot 0.6 (``src/lerobot/datasets/language.py``, ``language_render.py``) keeps an episode's language in two list
columns of the data parquet, declared in ``meta/info.json`` as ``{"dtype": "language", "shape": [1], "names":
null}``:

* ``language_persistent``: rows that become active at their own ``timestamp`` (seconds from the episode's first
  frame, float32 like the frame timestamps) and stay active until a row of the same style supersedes them
  (styles subtask, plan, memory, motion, task_aug). Every frame of an episode carries the episode's whole list.
  lerobot's ``active_at(t, style=...)`` takes the latest row of the style at or before ``t`` and fails when two
  rows of one style share that timestamp; its task resolver draws the task among the ``task_aug`` rows
  (role user) where there are any.
* ``language_events``: rows that fire at the frame carrying them (styles interjection, vqa, trace, or no style
  with tool calls); no timestamp of their own.

This module is the one place that knows that schema: its Arrow types (field order and nullability as
lerobot's), the rules a row must keep (``check_persistent``, ``check_event``: a bad row cannot be written),
how a sub-episode carries the rows of its own time range (``for_subepisode``) and the writer of a dataset with
both columns (``write_language_dataset``: D's rows, videos linked, the two columns added or updated).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tread_local.atomic import staged_dir
from tread_local.episodes import EpisodeError
from tread_local.errors import DatasetError
from tread_local.formats.lerobot_v3.layout import INFO_PATH, LEROBOT_DATASET, _parent_made, _place_file, _write_json
from tread_local.formats.lerobot_v3.reader import LeRobotV3Dataset

LANGUAGE_PERSISTENT = "language_persistent"
LANGUAGE_EVENTS = "language_events"
LANGUAGE_COLUMNS = (LANGUAGE_PERSISTENT, LANGUAGE_EVENTS)
LANGUAGE_FEATURES: dict[str, dict[str, Any]] = {
    column: {"dtype": "language", "shape": [1], "names": None} for column in LANGUAGE_COLUMNS
}
PERSISTENT_FIELDS = ("role", "content", "style", "timestamp", "camera", "tool_calls")
EVENT_FIELDS = ("role", "content", "style", "camera", "tool_calls")
PERSISTENT_STYLES = frozenset({"subtask", "plan", "memory", "motion", "task_aug"})
EVENT_STYLES = frozenset({"interjection", "vqa", "trace"})
VIEW_DEPENDENT_STYLES = frozenset({"vqa", "trace"})  # rows of these name the camera they describe; others none
# The one persistent style of which several rows may share a timestamp: the task resolver draws among them.
_DRAWN_STYLE = "task_aug"


def _json_type() -> pa.DataType:
    """Arrow's JSON type where pyarrow has it (as lerobot's schema), else a string."""
    return pa.json_() if hasattr(pa, "json_") else pa.string()


def persistent_row_type() -> pa.StructType:
    return pa.struct(
        [
            pa.field("role", pa.string(), nullable=False),
            pa.field("content", pa.string()),
            pa.field("style", pa.string()),
            pa.field("timestamp", pa.float32(), nullable=False),
            pa.field("camera", pa.string()),
            pa.field("tool_calls", pa.list_(_json_type())),
        ]
    )


def event_row_type() -> pa.StructType:
    return pa.struct([f for f in persistent_row_type() if f.name != "timestamp"])


COLUMN_TYPES = {LANGUAGE_PERSISTENT: pa.list_(persistent_row_type()), LANGUAGE_EVENTS: pa.list_(event_row_type())}


@dataclass(frozen=True)
class FrameRow:
    """A persistent row placed at a frame of its episode: the writer stamps it with that frame's timestamp, so
    lerobot's active_at at that frame finds it to the bit."""

    frame: int  # 0-based, within the episode
    style: Literal["subtask", "plan", "memory", "motion", "task_aug"]
    role: str  # lerobot's: "assistant" for what the robot says or plans, "user" for tasks (task_aug)
    content: str


# --------------------------------------------------------------------------------------------
# The rules a row keeps (lerobot's writer and resolver rules, stated once)
# --------------------------------------------------------------------------------------------


def check_persistent(rows: Sequence[Mapping[str, Any]], timestamps: np.ndarray, where: str) -> None:
    """Raise EpisodeError (naming `where`, the row and the field) unless `rows` are one episode's valid
    persistent rows: known persistent style, a role, content (or tool calls), no camera, a timestamp within the
    episode's frames (`timestamps`: its frame timestamps), no two rows of one style but task_aug at one
    timestamp, and sub-task rows (if any) starting at the episode's first frame."""
    first, last = float(timestamps[0]), float(timestamps[-1])
    seen: dict[tuple[str, float], int] = {}
    for i, row in enumerate(rows):
        at = f"{where}: field '{LANGUAGE_PERSISTENT}[{i}]"
        _check_row(row, PERSISTENT_FIELDS, at)
        style, ts = row["style"], row["timestamp"]
        if style not in PERSISTENT_STYLES:
            raise EpisodeError(
                f"{at}.style': {style!r} is not a persistent style ({', '.join(sorted(PERSISTENT_STYLES))})"
            )
        if not isinstance(ts, float | int) or not math.isfinite(ts) or not first <= ts <= last:
            raise EpisodeError(f"{at}.timestamp': {ts!r} is not within the episode's frames [{first}, {last}] s")
        if style != _DRAWN_STYLE:
            other = seen.setdefault((style, float(ts)), i)
            if other != i:
                raise EpisodeError(
                    f"{at}.timestamp': rows {other} and {i} are both {style!r} rows at {ts} s "
                    "(lerobot's active_at cannot choose between them)"
                )
    starts = [row["timestamp"] for row in rows if row["style"] == "subtask"]
    if starts and min(starts) != first:
        raise EpisodeError(
            f"{where}: field '{LANGUAGE_PERSISTENT}': the first subtask row is at {min(starts)} s, not at the "
            f"episode's first frame ({first} s): frames before it would have no active sub-task"
        )


def check_event(row: Mapping[str, Any], where: str) -> None:
    """Raise EpisodeError unless `row` is a valid language_events row (an event style, or none with tool calls)."""
    _check_row(row, EVENT_FIELDS, where)
    if row["style"] is None:
        if not row["tool_calls"]:
            raise EpisodeError(f"{where}.tool_calls': a row without a style must carry tool calls")
    elif row["style"] not in EVENT_STYLES:
        raise EpisodeError(
            f"{where}.style': {row['style']!r} is not an event style ({', '.join(sorted(EVENT_STYLES))})"
        )


def _check_row(row: Mapping[str, Any], fields: Sequence[str], at: str) -> None:
    if set(row) != set(fields):
        raise EpisodeError(f"{at}': fields {sorted(row)}, need exactly {list(fields)}")
    if not isinstance(row["role"], str) or not row["role"].strip():
        raise EpisodeError(f"{at}.role': empty role")
    content = row["content"]
    if content is None:
        if not row["tool_calls"]:
            raise EpisodeError(f"{at}.content': a row without content must carry tool calls")
    elif not isinstance(content, str) or not content.strip():
        raise EpisodeError(f"{at}.content': empty content")
    camera, view_dependent = row["camera"], row["style"] in VIEW_DEPENDENT_STYLES
    if view_dependent and not camera:
        raise EpisodeError(f"{at}.camera': a {row['style']!r} row must name the camera it describes")
    if not view_dependent and camera is not None:
        raise EpisodeError(f"{at}.camera': a {row['style']!r} row has no camera, got {camera!r}")
    if row["tool_calls"] is not None and not isinstance(row["tool_calls"], list):
        raise EpisodeError(f"{at}.tool_calls': need a list or null, got {type(row['tool_calls']).__name__}")


# --------------------------------------------------------------------------------------------
# Columns
# --------------------------------------------------------------------------------------------


def _persistent_sort_key(row: Mapping[str, Any]) -> tuple[float, str, str]:
    return (float(row["timestamp"]), row["style"] or "", row["role"] or "")  # lerobot's writer's order


def _tool_calls_array(rows: Sequence[Mapping[str, Any]]) -> pa.Array:
    """The rows' tool_calls as list<json>: each call as its JSON text (lerobot reads them back as objects)."""
    texts = [None if r["tool_calls"] is None else [_json_text(c) for c in r["tool_calls"]] for r in rows]
    storage = pa.array(texts, pa.list_(pa.string()))
    json_type = _json_type()
    if json_type == pa.string():
        return storage
    values = pa.ExtensionArray.from_storage(json_type, storage.values)
    return pa.ListArray.from_arrays(storage.offsets, values, mask=storage.is_null())


def _json_text(call: Any) -> str:
    return call if isinstance(call, str) else json.dumps(call, ensure_ascii=False, sort_keys=True)


def _rows_array(rows: Sequence[Mapping[str, Any]], row_type: pa.StructType) -> pa.StructArray:
    arrays = [
        _tool_calls_array(rows) if f.name == "tool_calls" else pa.array([r[f.name] for r in rows], f.type)
        for f in row_type
    ]
    return pa.StructArray.from_arrays(arrays, fields=list(row_type))


def broadcast_column(rows: Sequence[Mapping[str, Any]], length: int) -> pa.Array:
    """language_persistent for one episode of `length` frames: the same `rows` on every frame."""
    values = _rows_array(rows, persistent_row_type())
    offsets = pa.array(np.arange(length + 1, dtype=np.int32) * len(rows), pa.int32())
    repeated = values.take(pa.array(np.tile(np.arange(len(rows), dtype=np.int64), length)))
    return pa.ListArray.from_arrays(offsets, repeated, type=COLUMN_TYPES[LANGUAGE_PERSISTENT])


def events_column(per_frame: Sequence[Sequence[Mapping[str, Any]]]) -> pa.Array:
    """language_events: each frame's event rows (mostly none)."""
    flat = [row for rows in per_frame for row in rows]
    offsets = pa.array(np.concatenate([[0], np.cumsum([len(rows) for rows in per_frame])]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, _rows_array(flat, event_row_type()), type=COLUMN_TYPES[LANGUAGE_EVENTS])


def episode_rows(table: pa.Table) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
    """One episode's persistent rows (its first frame's list: every frame carries the same) and each frame's
    event rows, from its data rows; none where the table has no such column."""
    persistent = table[LANGUAGE_PERSISTENT][0].as_py() or [] if LANGUAGE_PERSISTENT in table.column_names else []
    if LANGUAGE_EVENTS in table.column_names:
        events = [rows or [] for rows in table[LANGUAGE_EVENTS].to_pylist()]
    else:
        events = [[] for _ in range(table.num_rows)]
    return [_plain(r) for r in persistent], [[_plain(r) for r in rows] for rows in events]


def _plain(row: Mapping[str, Any]) -> dict[str, Any]:
    """A row read back: tool calls as the objects their JSON text holds."""
    calls = row.get("tool_calls")
    if calls is not None:
        calls = [json.loads(c) if isinstance(c, str) else c for c in calls]
    return {**row, "tool_calls": calls}


def with_columns(table: pa.Table, persistent: pa.Array, events: pa.Array) -> pa.Table:
    """`table` with its language columns replaced by these, or these added at its end."""
    for name, column in ((LANGUAGE_PERSISTENT, persistent), (LANGUAGE_EVENTS, events)):
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), name, column)
        else:
            table = table.append_column(name, column)
    return table


def for_subepisode(rows: pa.Table, fps: float, where: str) -> pa.Table:
    """The language columns of a sub-episode whose data rows (frames start..end-1 of a source episode, its own
    timestamps still the source's) are `rows`: the persistent rows of its own time range, each moved to the
    sub-episode's frame at or after it, and for each style the row active at its first frame moved to that frame;
    task_aug rows are left out (a sub-episode's task is another text: lerobot would draw a rephrasing of the whole
    episode's instruction instead of it). Events stay on their frames."""
    persistent, events = episode_rows(rows)
    old = rows["timestamp"].to_numpy()
    new = (np.arange(len(old)) / fps).astype(np.float32)
    # (style, new frame) -> the row active there: of rows that land on one frame (those before the first, or two
    # between the same frames), the latest, as active_at would take it
    placed: dict[tuple[str, int], dict[str, Any]] = {}
    for row in sorted(persistent, key=_persistent_sort_key):
        if row["style"] == _DRAWN_STYLE or row["timestamp"] > old[-1]:
            continue
        frame = int(np.searchsorted(old, row["timestamp"], side="left"))
        placed[(row["style"], frame)] = {**row, "timestamp": float(new[frame])}
    persistent = sorted(placed.values(), key=_persistent_sort_key)
    check_persistent(persistent, new, where)
    return with_columns(rows, broadcast_column(persistent, len(old)), events_column(events))


# --------------------------------------------------------------------------------------------
# A dataset with the language columns
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LanguageReport:
    root: Path
    episodes: int  # all of the source's
    annotated: int  # those given new rows
    frames: int
    output_bytes: int  # what the dataset adds on disk (linked videos count 0)
    source_bytes: int  # all files of the source dataset


def write_language_dataset(
    source_root: Path,
    out_root: Path,
    rows: Mapping[int, Sequence[FrameRow]],
    *,
    video_mode: Literal["hardlink", "symlink", "copy"] = "hardlink",
) -> LanguageReport:
    """Write at `out_root` (atomically) the v3.0 dataset at `source_root` with lerobot's language columns: the same
    episodes, frames, tasks and meta/ files, the videos linked (video_mode as write_subepisodes), the data parquet
    rewritten with `language_persistent` / `language_events` (added, or updated where the source has them).

    `rows` maps episode_index to that episode's new persistent rows: they replace the source's rows of the styles
    they hold (the other styles and every event are kept); an episode not in `rows` keeps the rows it has (none
    where the source has no language columns). Every episode's rows are checked before they are written.
    """
    source = LeRobotV3Dataset(source_root)
    out_root = Path(out_root).parent.resolve() / Path(out_root).name
    src = source.root.resolve()
    if out_root == src or out_root.is_relative_to(src) or src.is_relative_to(out_root):
        raise DatasetError(f"{out_root}: output folder must be outside the source {src} and not contain it")
    unknown = sorted(set(rows) - {meta.index for meta in source.episodes})
    if unknown:
        raise EpisodeError(f"{source.root}: episodes {unknown[:5]}: field 'episode_index': no such episode in D")
    frames = 0
    linked: set[Path] = set()  # staged files that share their bytes with the source
    data_files = sorted((source.root / "data").rglob("*.parquet"))
    with staged_dir(out_root, LEROBOT_DATASET) as stage:
        for path in data_files:
            frames += _write_data_file(path, rows, stage / path.relative_to(source.root))
        for path in sorted(source.root.rglob("*")):
            rel = path.relative_to(source.root)
            if path.is_dir() or path in data_files or rel.as_posix() == INFO_PATH:
                continue
            if rel.parts[0] == "videos":
                if not _place_file(path.resolve(), stage / rel, out_root / rel, video_mode):
                    linked.add(stage / rel)
            else:  # meta/ (tasks, episodes, stats) and any file beside them, copied as they are
                shutil.copyfile(path, _parent_made(stage / rel))
        _write_json(stage / INFO_PATH, {**source.info, "features": {**source.features, **LANGUAGE_FEATURES}})
        output_bytes = sum(
            p.lstat().st_size for p in stage.rglob("*") if p not in linked and not p.is_symlink() and p.is_file()
        )
    source_bytes = sum(p.stat().st_size for p in source.root.rglob("*") if p.is_file())
    return LanguageReport(out_root, len(source.episodes), len(rows), frames, output_bytes, source_bytes)


def _write_data_file(source: Path, rows: Mapping[int, Sequence[FrameRow]], path: Path) -> int:
    """One data file of D with the language columns, its rows as they are and in their order, read in batches and
    handled episode by episode (an episode's rows are contiguous in a v3.0 data file); returns its rows."""
    parquet = pq.ParquetFile(source)
    writer: pq.ParquetWriter | None = None
    buffered: list[pa.Table] = []  # episodes with their columns, not yet written
    episode: list[pa.Table] = []  # the rows of the episode being read
    frames = 0

    def done_with_episode() -> None:
        nonlocal writer
        table = _with_language(pa.concat_tables(episode), rows, source)
        episode.clear()
        if writer is None:
            writer = pq.ParquetWriter(_parent_made(path), table.schema)
        buffered.append(table.cast(writer.schema))
        if sum(t.num_rows for t in buffered) >= 1 << 12:  # row groups as the writers make them
            writer.write_table(pa.concat_tables(buffered))
            buffered.clear()

    try:
        for batch in parquet.iter_batches(batch_size=1 << 12):
            table = pa.Table.from_batches([batch])
            index = table["episode_index"].to_numpy()
            starts = [0, *(np.flatnonzero(np.diff(index)) + 1)]
            for start, stop in zip(starts, [*starts[1:], len(index)], strict=True):
                if episode and episode[0]["episode_index"][0].as_py() != index[start]:
                    done_with_episode()
                episode.append(table.slice(start, stop - start))
            frames += table.num_rows
        if episode:
            done_with_episode()
        if buffered:
            writer.write_table(pa.concat_tables(buffered))
    finally:
        if writer is not None:
            writer.close()
    return frames


def _with_language(table: pa.Table, rows: Mapping[int, Sequence[FrameRow]], source: Path) -> pa.Table:
    """One episode's data rows with its language columns: its new rows in place of its rows of their styles."""
    index = table["episode_index"][0].as_py()
    where = f"{source}: episode {index}"
    persistent, events = episode_rows(table)
    timestamps = table["timestamp"].to_numpy()
    new = rows.get(index)
    if new is not None:
        styles = {row.style for row in new}
        persistent = [row for row in persistent if row["style"] not in styles] + [
            _stamped(row, timestamps, where) for row in new
        ]
    persistent.sort(key=_persistent_sort_key)
    check_persistent(persistent, timestamps, where)
    for frame, frame_events in enumerate(events):
        for j, row in enumerate(frame_events):
            check_event(row, f"{where}: frame {frame}: field '{LANGUAGE_EVENTS}[{j}]")
    return with_columns(table, broadcast_column(persistent, table.num_rows), events_column(events))


def _stamped(row: FrameRow, timestamps: np.ndarray, where: str) -> dict[str, Any]:
    if not 0 <= row.frame < len(timestamps):
        raise EpisodeError(
            f"{where}: field '{LANGUAGE_PERSISTENT}': a {row.style!r} row at frame {row.frame}, "
            f"outside the episode's {len(timestamps)} frames"
        )
    return {
        "role": row.role,
        "content": row.content,
        "style": row.style,
        "timestamp": float(timestamps[row.frame]),
        "camera": None,
        "tool_calls": None,
    }
