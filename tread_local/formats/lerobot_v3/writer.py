"""The LeRobot v3.0 writers: a new dataset from frames, or a derived dataset of sub-episodes of another.

What the writers produce (lerobot's ``LeRobotDataset`` reads both; see tests/formats/test_lerobot_compat.py):

* ``write_dataset`` encodes one mp4 per episode and camera, ``videos/<key>/chunk-{e // 1000}/
  file-{e % 1000}.mp4`` (so every ``from_timestamp`` is 0), with lerobot's encoder settings
  (yuv420p, GOP 2, CRF 30).
* ``write_subepisodes`` links (or copies) the source's mp4 files under the same relative paths and
  points each new episode into them with a shifted ``from_timestamp``; video is never decoded.
* A source with lerobot 0.6's language columns gives each sub-episode the rows of its own time range
  (``formats.lerobot_v3.language.for_subepisode``).
* Both put the rows of 1000 episodes in each data parquet file (``data/chunk-{f // 1000}/file-{f % 1000}
  .parquet`` for the f-th), one row group per episode.

Stats: numeric features get exact min/max/mean/std (population)/count and q01/q10/q50/q90/q99
(``numpy.quantile``, linear), per episode and over the whole dataset; lerobot's own writer estimates
the quantiles from histograms, so its values differ slightly. Video stats are per channel in [0, 1]
with shape (3, 1, 1): ``write_dataset`` computes them exactly over every pixel of the episode (lerobot
samples frames and pixels; its ``count`` is the number of frames used, ours the episode length);
``write_subepisodes`` copies the source episode's. Dataset-level video stats are the count-weighted
combination of the episodes' (as lerobot aggregates). Datasets with ``observation.state`` and
``action`` also get openpi's ``norm_stats.json`` at their root, from the same exact dataset-level
stats (``tread_local.formats.openpi_norm``).

Cost: O(1) time and memory per episode. The writers hold one episode and a few hundred meta/episodes
rows; the dataset-level stats come from passes over the data files at the end
(``tread_local.formats.stats``), the same computation as ``tread stats``, to the bit.
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tread_local.atomic import FolderKind, check_replaceable, staged_dir
from tread_local.episodes import EpisodeError
from tread_local.errors import DatasetError
from tread_local.formats.lerobot_v3.language import LANGUAGE_PERSISTENT, for_subepisode
from tread_local.formats.lerobot_v3.layout import (
    BOOKKEEPING_FEATURES,
    CHUNK_SIZE,
    CODEBASE_VERSION,
    DEFAULT_DATA_PATH,
    DEFAULT_VIDEO_PATH,
    EPISODES_FILE,
    INFO_PATH,
    LEROBOT_DATASET,
    STATS_PATH,
    TASKS_PATH,
    _parent_made,
    _place_file,
    _write_json,
)
from tread_local.formats.lerobot_v3.reader import (
    LeRobotV3Dataset,
    VideoRef,
    _column_to_numpy,
    _feature_batches,
    _is_numeric,
)
from tread_local.formats.lerobot_v3.video import _VIDEO_ENCODERS, _VIDEO_PIX_FMT, _encode_video
from tread_local.formats.openpi_norm import NORM_STATS_FILE, openpi_norm_stats, serialize
from tread_local.formats.stats import Moments, Stats, _image_stats, _WeightedStats, moments_of, quantiles

_EPISODE_ROWS_PER_WRITE = 256  # meta/episodes rows a writer buffers (about 30 KB each as Python objects)
# Episodes per data file the writers write. A ParquetWriter keeps about 5 KB of metadata per row group until it
# closes, so a new file every so many episodes keeps the writer's memory bounded.
_EPISODES_PER_DATA_FILE = 1000
# Rows of a data file's row groups: episodes are buffered until this many rows (or the file's end), as one
# write per short sub-episode costs more than its rows and makes row groups of a few dozen rows.
_ROWS_PER_GROUP = 1 << 12


T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# Writers: shared parts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WriteReport:
    """What a writer produced. output_bytes: disk the new dataset adds (linked videos count 0)."""

    root: Path
    episodes: int
    frames: int
    output_bytes: int
    source_bytes: int  # all files of the source dataset

    @property
    def ratio(self) -> float:
        """output_bytes / source_bytes."""
        return self.output_bytes / self.source_bytes


class _DatasetBuilder:
    """Collects episodes of a dataset being written under `root` and writes its metadata at the end.

    Memory does not grow with the episodes: rows go to the data files as they come, meta/episodes rows in
    batches, and the dataset-level stats come from passes over the data files at the end.
    """

    def __init__(self, root: Path, fps: float, features: dict[str, dict[str, Any]]) -> None:
        self.root, self.fps, self.features = root, fps, features
        self.video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
        self.numeric_keys = [k for k, ft in features.items() if _is_numeric(ft)]
        self.episodes = 0
        self.frames = 0
        self._tasks: dict[str, int] = {}
        self._episode_rows: list[dict[str, Any]] = []  # not yet written to meta/episodes
        self._video_stats: dict[str, _WeightedStats] = {}
        self._data_paths: list[Path] = []  # one per _EPISODES_PER_DATA_FILE episodes
        self._writer: pq.ParquetWriter | None = None
        self._rows: list[pa.Table] = []  # episodes' rows not yet written to the data file
        self._episodes_writer: pq.ParquetWriter | None = None

    def add_episode(
        self, data: pa.Table, length: int, task: str, videos: Mapping[str, VideoRef], video_stats: Mapping[str, Stats]
    ) -> None:
        """Append one episode: `data` holds its non-bookkeeping columns (any bookkeeping ones are renumbered)."""
        episode = self.episodes
        task_index = self._tasks.setdefault(task, len(self._tasks))
        bookkeeping = {
            "timestamp": pa.array(np.arange(length) / self.fps, pa.float32()),
            "frame_index": pa.array(np.arange(length), pa.int64()),
            "episode_index": pa.array(np.full(length, episode), pa.int64()),
            "index": pa.array(np.arange(self.frames, self.frames + length), pa.int64()),
            "task_index": pa.array(np.full(length, task_index), pa.int64()),
        }
        names = data.column_names + [n for n in bookkeeping if n not in data.column_names]
        columns = [
            (bookkeeping[n].cast(data.schema.field(n).type) if n in data.column_names else bookkeeping[n])
            if n in bookkeeping
            else data[n]
            for n in names
        ]
        table = pa.Table.from_arrays(columns, names=names)
        data_chunk, data_file = divmod(episode // _EPISODES_PER_DATA_FILE, CHUNK_SIZE)
        if episode % _EPISODES_PER_DATA_FILE == 0:
            self._open_data_file(data_chunk, data_file, table.schema.remove_metadata())
        self._rows.append(table.select(self._writer.schema.names).cast(self._writer.schema))
        if sum(t.num_rows for t in self._rows) >= _ROWS_PER_GROUP:
            self._write_rows()

        row: dict[str, Any] = {
            "episode_index": episode,
            "tasks": [task],
            "length": length,
            "data/chunk_index": data_chunk,
            "data/file_index": data_file,
            "dataset_from_index": self.frames,
            "dataset_to_index": self.frames + length,
        }
        for key in self.video_keys:
            ref = videos[key]
            row[f"videos/{key}/chunk_index"] = ref.chunk_index
            row[f"videos/{key}/file_index"] = ref.file_index
            row[f"videos/{key}/from_timestamp"] = ref.from_timestamp
            row[f"videos/{key}/to_timestamp"] = ref.to_timestamp
        episode_stats: dict[str, Stats] = {}
        for key in self.video_keys:
            if key in video_stats:
                episode_stats[key] = dict(video_stats[key])
                if key in self._video_stats:
                    self._video_stats[key].add(episode_stats[key])
                elif episode == 0:  # dataset-level video stats only where every episode has them
                    self._video_stats[key] = _WeightedStats.of(episode_stats[key])
            else:
                self._video_stats.pop(key, None)
        arrays = {key: _column_to_numpy(table[key], tuple(self.features[key]["shape"])) for key in self.numeric_keys}
        moments = {key: Moments.of(values) for key, values in arrays.items()}
        episode_quantiles = quantiles(lambda: (arrays,), moments)
        for key, part in moments.items():
            episode_stats[key] = part.stats() | episode_quantiles[key]
        for key, stats in episode_stats.items():
            for name, value in stats.items():
                row[f"stats/{key}/{name}"] = value.tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        self._episode_rows.append(row)
        if len(self._episode_rows) == _EPISODE_ROWS_PER_WRITE:
            self._write_episode_rows()
        self.episodes += 1
        self.frames += length

    def _open_data_file(self, chunk_index: int, file_index: int, schema: pa.Schema) -> None:
        """Close the data file being written, if any, and start the next one (with the first one's schema)."""
        if self._writer is not None:
            self._write_rows()
            schema = self._writer.schema
            self._writer.close()
        self._data_paths.append(self.root / DEFAULT_DATA_PATH.format(chunk_index=chunk_index, file_index=file_index))
        self._writer = pq.ParquetWriter(_parent_made(self._data_paths[-1]), schema)

    def _write_rows(self) -> None:
        """The buffered episodes' rows, as one row group of the data file being written."""
        if self._rows:
            self._writer.write_table(pa.concat_tables(self._rows))
            self._rows = []

    def _write_episode_rows(self) -> None:
        """Append the buffered rows to meta/episodes; the first batch's column types are the file's."""
        if self._episodes_writer is None:
            table = pa.Table.from_pylist(self._episode_rows)
            self._episodes_writer = pq.ParquetWriter(_parent_made(self.root / EPISODES_FILE), table.schema)
        else:
            table = pa.Table.from_pylist(self._episode_rows, schema=self._episodes_writer.schema)
        self._episodes_writer.write_table(table)
        self._episode_rows = []

    def finish(self, info: Mapping[str, Any]) -> None:
        """Write meta/ from `info` (fps, features, robot_type, video_path, ...) plus the totals."""
        if self._writer is None:
            raise DatasetError(f"{self.root}: no episodes to write")
        self._write_rows()
        self._writer.close()
        if self._episode_rows:
            self._write_episode_rows()
        self._episodes_writer.close()
        _write_tasks(self.root / TASKS_PATH, list(self._tasks))
        stats = {key: aggregate.stats() for key, aggregate in self._video_stats.items()}
        # From the data files, batch by batch as `tread stats` reads them, so that both give the same bits.
        shapes = {key: tuple(self.features[key]["shape"]) for key in self.numeric_keys}
        moments = moments_of(_feature_batches(self._data_paths, shapes))
        exact = quantiles(lambda: _feature_batches(self._data_paths, shapes), moments)
        for key in self.numeric_keys:
            stats[key] = moments[key].stats() | exact[key]
        _write_json(self.root / STATS_PATH, {k: {n: v.tolist() for n, v in s.items()} for k, s in stats.items()})
        if (norm := openpi_norm_stats(stats)) is not None:
            (self.root / NORM_STATS_FILE).write_text(serialize(norm))
        full_info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": None,
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100,  # lerobot's file size limits, kept for its own later appends
            "video_files_size_in_mb": 200,
            **info,
            "total_episodes": self.episodes,
            "total_frames": self.frames,
            "total_tasks": len(self._tasks),
            "fps": self.fps,
            "splits": {"train": f"0:{self.episodes}"},
            "data_path": DEFAULT_DATA_PATH,
            "features": self.features,
        }
        _write_json(self.root / INFO_PATH, full_info)

    def close(self) -> None:
        """Release the data and meta/episodes files after a failure (finish closes them on success)."""
        for writer in (self._writer, self._episodes_writer):
            if writer is not None and writer.is_open:
                writer.close()


def _write_tasks(path: Path, tasks: Sequence[str]) -> None:
    """tasks.parquet with the task string as the (pandas) index, so lerobot's tasks.iloc[i].name is it."""
    columns = [("task_index", "int64", "int64"), ("task", "unicode", "object")]  # name, pandas type, numpy type
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": name, "field_name": name, "pandas_type": kind, "numpy_type": dtype, "metadata": None}
            for name, kind, dtype in columns
        ],
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), _parent_made(path))


# --------------------------------------------------------------------------------------------
# Writer (a): a new dataset from frames
# --------------------------------------------------------------------------------------------


@dataclass
class NewEpisode:
    task: str
    frames: dict[str, np.ndarray]  # camera key -> uint8 (T, H, W, 3) RGB
    arrays: dict[str, np.ndarray]  # e.g. "observation.state": float32 (T, S), "action": float32 (T, A)


def write_dataset(
    root: Path,
    *,
    fps: int,
    episodes: Iterable[NewEpisode],
    robot_type: str = "unknown",
    vcodec: str = "h264",
) -> None:
    """Write a new v3.0 dataset at `root` (replacing a previous dataset only once complete; a folder of other
    files is refused before the first episode is read: tread_local.atomic.check_replaceable).

    Features come from the first episode: each camera becomes a "video" feature, each array a
    numeric feature of shape (S,) for (T, S) input or (1,) for (T,) input, with names
    "<last dotted part>_<i>" (e.g. state_0) for vectors. Later episodes must match it.
    `vcodec`: "h264" (libx264), "hevc", "libsvtav1" or "av1" (both libsvtav1).
    """
    root = Path(root)
    check_replaceable(root, LEROBOT_DATASET)
    encoder = _VIDEO_ENCODERS.get(vcodec)
    if encoder is None:
        raise DatasetError(f"{root}: unsupported vcodec {vcodec!r} (use one of {', '.join(_VIDEO_ENCODERS)})")
    if not isinstance(fps, int) or fps <= 0:
        raise DatasetError(f"{root}: fps must be a positive int, not {fps!r}")
    first, stream = first_and_all(episodes)
    if first is None:
        raise DatasetError(f"{root}: no episodes to write")
    features = _new_features(root, first, fps, encoder)
    video_path = DEFAULT_VIDEO_PATH if first.frames else None
    del first  # `stream` yields it again and then lets it go
    with staged_dir(root, LEROBOT_DATASET) as stage:
        builder = _DatasetBuilder(stage, fps, features)
        try:
            for e, episode in enumerate(stream):
                length = _check_new_episode(root, e, episode, features)
                videos, video_stats = {}, {}
                for key, frames in episode.frames.items():
                    chunk_index, file_index = divmod(e, CHUNK_SIZE)
                    relpath = DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk_index, file_index=file_index)
                    _encode_video(frames, stage / relpath, fps, encoder)
                    videos[key] = VideoRef(chunk_index, file_index, 0.0, length / fps)
                    video_stats[key] = _image_stats(frames)
                data = pa.Table.from_arrays(
                    [_numpy_to_column(values) for values in episode.arrays.values()], names=list(episode.arrays)
                )
                builder.add_episode(data, length, episode.task, videos, video_stats)
            builder.finish({"robot_type": robot_type, "video_path": video_path})
        finally:
            builder.close()


def first_and_all(items: Iterable[T]) -> tuple[T | None, Iterator[T]]:
    """The first of `items` (None if there is none) and an iterator over all of them that lets go of each once
    passed on, so that a stream of episodes stays one (itertools.chain would keep the first to the end)."""
    stream = iter(items)
    first = next(stream, None)
    return first, _then(first, stream)


def _then(first: T, rest: Iterator[T]) -> Iterator[T]:
    yield first
    del first
    yield from rest


def _new_features(root: Path, first: NewEpisode, fps: int, encoder: str) -> dict[str, dict[str, Any]]:
    features: dict[str, dict[str, Any]] = {}
    for key, frames in first.frames.items():
        _check_frames(root, 0, key, frames, None)
        height, width = frames.shape[1:3]
        features[key] = {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": av.Codec(encoder, "w").canonical_name,
                "video.pix_fmt": _VIDEO_PIX_FMT,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    for key, values in first.arrays.items():
        if key in BOOKKEEPING_FEATURES or key in features:
            raise EpisodeError(f"{root}: episode 0: field {key!r}: name is reserved or used twice")
        values = np.asarray(values)
        if values.ndim not in (1, 2) or values.dtype.kind not in "biuf":
            raise EpisodeError(
                f"{root}: episode 0: field {key!r}: need a numeric (T,) or (T, S) array, "
                f"got {values.dtype} {values.shape}"
            )
        vector = values.ndim == 2
        short = key.rsplit(".", 1)[-1]
        features[key] = {
            "dtype": str(values.dtype),
            "shape": [values.shape[1]] if vector else [1],
            "names": [f"{short}_{i}" for i in range(values.shape[1])] if vector else None,
        }
    return features | copy.deepcopy(BOOKKEEPING_FEATURES)


def _check_frames(root: Path, e: int, key: str, frames: np.ndarray, feature: Mapping[str, Any] | None) -> None:
    where = f"{root}: episode {e}: field 'frames[{key!r}]'"
    if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
        got = f"{frames.dtype} {frames.shape}" if isinstance(frames, np.ndarray) else type(frames).__name__
        raise EpisodeError(f"{where}: need uint8 (T, H, W, 3) RGB frames, got {got}")
    if frames.shape[1] % 2 or frames.shape[2] % 2:
        raise EpisodeError(f"{where}: height and width must be even for {_VIDEO_PIX_FMT}, got {frames.shape[1:3]}")
    if feature is not None and list(frames.shape[1:]) != feature["shape"]:
        raise EpisodeError(f"{where}: frame size {list(frames.shape[1:])} differs from episode 0's {feature['shape']}")


def _check_new_episode(root: Path, e: int, episode: NewEpisode, features: Mapping[str, Mapping[str, Any]]) -> int:
    """Validate one episode against the features of episode 0; returns its length in frames."""
    if not isinstance(episode.task, str) or not episode.task.strip():
        raise EpisodeError(f"{root}: episode {e}: field 'task': empty task")
    cameras = [k for k, ft in features.items() if ft["dtype"] == "video"]
    arrays = [k for k in features if k not in cameras and k not in BOOKKEEPING_FEATURES]
    if sorted(episode.frames) != sorted(cameras) or sorted(episode.arrays) != sorted(arrays):
        raise EpisodeError(
            f"{root}: episode {e}: fields 'frames'/'arrays': keys {sorted(episode.frames)}/{sorted(episode.arrays)} "
            f"differ from episode 0's {sorted(cameras)}/{sorted(arrays)}"
        )
    lengths = {}
    for key, frames in episode.frames.items():
        _check_frames(root, e, key, frames, features[key])
        lengths[f"frames[{key!r}]"] = len(frames)
    for key, values in episode.arrays.items():
        values = np.asarray(values)
        feature = features[key]
        if str(values.dtype) != feature["dtype"] or list(values.shape[1:] or [1]) != feature["shape"]:
            raise EpisodeError(
                f"{root}: episode {e}: field {key!r}: {values.dtype} {values.shape} differs from episode 0's "
                f"{feature['dtype']} (T, {', '.join(map(str, feature['shape']))})"
            )
        lengths[key] = len(values)
    if len(set(lengths.values())) != 1 or 0 in lengths.values():
        raise EpisodeError(f"{root}: episode {e}: fields 'frames'/'arrays': lengths differ or are 0: {lengths}")
    return next(iter(lengths.values()))


def _numpy_to_column(values: np.ndarray) -> pa.Array:
    """(T,) or (T, 1) -> a scalar column, (T, S) -> fixed-size lists: what lerobot's features map to."""
    values = np.ascontiguousarray(values)
    if values.ndim == 1 or values.shape[1] == 1:
        return pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


# --------------------------------------------------------------------------------------------
# Writer (b): a derived dataset of sub-episodes, video linked, never re-encoded
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SubEpisode:
    source_episode: int  # episode_index in the source
    start: int  # first frame (inclusive), within the source episode
    end: int  # end frame (exclusive)
    task: str  # the new task string for this sub-episode


def write_subepisodes(
    source_root: Path | LeRobotV3Dataset,
    out_root: Path,
    items: Sequence[SubEpisode],
    *,
    video_mode: Literal["hardlink", "symlink", "copy"] = "hardlink",
    kind: FolderKind = LEROBOT_DATASET,
) -> WriteReport:
    """Write a v3.0 dataset with one episode per item, in order, at out_root (atomically).

    Rows are the source's rows of [start, end) with timestamp/frame_index/episode_index/index/
    task_index renumbered; each video episode points into the source's mp4 (linked under the same
    relative path) at from_timestamp = source from_timestamp + start / fps. "hardlink" falls back to
    copying where the filesystem cannot link; "symlink" writes relative links. `source_root` may be an opened
    dataset: a formats.lerobot_v21 one (a v2.x dataset seen as v3.0) gets its per-episode mp4 files linked
    under the v3.0 paths its view gives them. An existing out_root is replaced only if it is a folder of `kind`
    (default: a LeRobot dataset) or empty (tread_local.atomic.check_replaceable).
    """
    if video_mode not in ("hardlink", "symlink", "copy"):
        raise DatasetError(f"{out_root}: video_mode must be 'hardlink', 'symlink' or 'copy', not {video_mode!r}")
    source = source_root if isinstance(source_root, LeRobotV3Dataset) else LeRobotV3Dataset(source_root)
    out_root = Path(out_root).parent.resolve() / Path(out_root).name
    src, out = source.root.resolve(), out_root
    if out == src or out.is_relative_to(src) or src.is_relative_to(out):
        raise DatasetError(f"{out_root}: output folder must be outside the source {src} and not contain it")
    if not items:
        raise DatasetError(f"{out_root}: no sub-episodes to write")
    for n, item in enumerate(items):
        _check_item(source, n, item)
    video_files: dict[str, Path] = {}  # checked before anything is written, each file once
    for item in items:
        for key in source.video_keys:
            relpath = source.video_relpath(item.source_episode, key)
            if relpath not in video_files:
                video_files[relpath] = source.video_file(item.source_episode, key).resolve()
    # Consecutive items are mostly parts of one source episode: read its rows and stats once for them.
    episode_table = functools.lru_cache(maxsize=1)(source.episode_table)
    video_stats_of = functools.lru_cache(maxsize=1)(functools.partial(source.episode_stats, features=source.video_keys))

    with staged_dir(out_root, kind) as stage:
        builder = _DatasetBuilder(stage, source.fps, source.features)
        placed: set[str] = set()  # video relpaths already in the stage
        linked: set[Path] = set()  # staged files that share their bytes with the source
        try:
            for item in items:
                meta = source.episode(item.source_episode)
                rows = episode_table(meta.index).slice(item.start, item.end - item.start)
                if LANGUAGE_PERSISTENT in rows.column_names:  # lerobot 0.6's rows, moved to the sub-episode's time
                    where = f"{source.root}: episode {meta.index}: sub-episode [{item.start}, {item.end})"
                    rows = for_subepisode(rows, source.fps, where)
                videos = {}
                for key in source.video_keys:
                    relpath = source.video_relpath(meta.index, key)
                    if relpath not in placed:
                        placed.add(relpath)
                        if not _place_file(video_files[relpath], stage / relpath, out_root / relpath, video_mode):
                            linked.add(stage / relpath)
                    ref = meta.videos[key]
                    videos[key] = VideoRef(
                        ref.chunk_index,
                        ref.file_index,
                        ref.from_timestamp + item.start / source.fps,
                        ref.from_timestamp + item.end / source.fps,
                    )
                video_stats = video_stats_of(meta.index)
                builder.add_episode(rows, item.end - item.start, item.task, videos, video_stats)
            builder.finish(source.info)
        finally:
            builder.close()
        output_bytes = sum(
            p.lstat().st_size for p in stage.rglob("*") if p not in linked and not p.is_symlink() and p.is_file()
        )
    source_bytes = sum(p.stat().st_size for p in source.root.rglob("*") if p.is_file())
    return WriteReport(out_root, len(items), builder.frames, output_bytes, source_bytes)


def _check_item(source: LeRobotV3Dataset, n: int, item: SubEpisode) -> None:
    where = f"{source.root}: episode {item.source_episode}: sub-episode {n}"
    try:
        length = source.episode(item.source_episode).length
    except EpisodeError:
        raise EpisodeError(
            f"{where}: field 'source_episode': no such episode in the source ({len(source.episodes)} episodes)"
        ) from None
    if not 0 <= item.start < item.end <= length:
        raise EpisodeError(
            f"{where}: fields 'start'/'end': need 0 <= start < end <= length ({length}), got [{item.start}, {item.end})"
        )
    if not isinstance(item.task, str) or not item.task.strip():
        raise EpisodeError(f"{where}: field 'task': empty task")
