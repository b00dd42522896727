"""The LeRobot v3.0 reader: LeRobotV3Dataset, lazy, with pyarrow (rows) and PyAV (frames).

Cost: O(1) time and memory per episode. The reader holds each episode's metadata (about 1 KB) and
reads its rows and stats on demand: it indexes a data or meta/episodes file once, from its
episode_index column (an episode's rows are contiguous), then reads only the row groups holding the
episode asked for.
"""

from __future__ import annotations

import functools
import itertools
import json
import threading
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tread_local.episodes import EpisodeError
from tread_local.errors import DatasetError
from tread_local.formats.lerobot_v3.layout import (
    BOOKKEEPING_FEATURES,
    CHUNK_SIZE,
    CODEBASE_VERSION,
    EPISODES_DIR,
    INFO_PATH,
    TASKS_PATH,
)
from tread_local.formats.lerobot_v3.video import _BadStream, decode_nearest
from tread_local.formats.stats import Stats

_BATCH_ROWS = 1 << 16  # rows per batch when streaming a data file (0.5 MiB per float64 dimension)


@dataclass(frozen=True)
class VideoRef:
    """Where one episode's frames of one camera lie: a file and a time span in it (seconds)."""

    chunk_index: int
    file_index: int
    from_timestamp: float
    to_timestamp: float | None  # lerobot never reads it; None when the dataset leaves it out


@dataclass(frozen=True)
class EpisodeMeta:
    """One row of meta/episodes, the fields the reader and writers use."""

    index: int  # episode_index
    tasks: tuple[str, ...]  # may be empty in a broken dataset; the source adapter rejects that
    length: int  # frames
    dataset_from_index: int
    dataset_to_index: int
    data_chunk_index: int
    data_file_index: int
    videos: Mapping[str, VideoRef] = field(repr=False)
    meta_file: Path = field(repr=False)  # the meta/episodes parquet file holding this row


class LeRobotV3Dataset:
    """A local LeRobot v3.0 dataset, read lazily: metadata at construction, rows and frames on demand."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder does not exist")
        self.info = self._read_info()
        self.fps: float = self.info["fps"]  # an int in every lerobot dataset
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.video_keys: tuple[str, ...] = tuple(k for k, ft in self.features.items() if ft["dtype"] == "video")
        self.numeric_keys: tuple[str, ...] = tuple(
            k for k, ft in self.features.items() if _is_numeric(ft) and k not in BOOKKEEPING_FEATURES
        )
        self.tasks: tuple[str, ...] = self._read_tasks()
        self.episodes = self._read_episodes()
        self._row_of = {meta.index: row for row, meta in enumerate(self.episodes)}
        # Episodes are usually visited in order and share data (and meta/episodes) files and row groups: keep the
        # last few indexed / read.
        self._data_file = functools.lru_cache(maxsize=4)(_index_data_file)
        self._row_group = functools.lru_cache(maxsize=2)(_read_row_group)
        self._lock = threading.Lock()  # one ParquetFile per data file, shared by whoever reads episodes

    # The metadata, read once at construction; formats.lerobot_v21's reader reads its own files instead.
    def _read_info(self) -> dict[str, Any]:
        return _load_info(self.root)

    def _read_tasks(self) -> tuple[str, ...]:
        return _load_tasks(self.root / TASKS_PATH)

    def _read_episodes(self) -> list[EpisodeMeta]:
        return _load_episodes(self.root, self.video_keys)

    def episode(self, index: int) -> EpisodeMeta:
        row = self._row_of.get(index)
        if row is None:
            raise EpisodeError(
                f"{self.root / EPISODES_DIR}: episode {index}: field 'episode_index': no such episode "
                f"({len(self.episodes)} episodes)"
            )
        return self.episodes[row]

    @property
    def camera_keys(self) -> tuple[str, ...]:
        """The features frames can be read from: the video ones (a v2.x dataset adds its image ones)."""
        return self.video_keys

    def check_camera(self, camera: str) -> None:
        if camera not in self.video_keys:
            raise DatasetError(
                f"{self.root / INFO_PATH}: unknown camera key {camera!r} (field 'features'; "
                f"video keys: {', '.join(self.video_keys) or 'none'})"
            )

    def video_relpath(self, index: int, camera: str) -> str:
        """The path, relative to the root, of the mp4 holding episode `index` of `camera` (for a v2.x dataset's
        v3.0 view, formats.lerobot_v21: the path the file has in the view, where derived datasets link it)."""
        self.check_camera(camera)
        ref = self.episode(index).videos[camera]
        return self.info["video_path"].format(video_key=camera, chunk_index=ref.chunk_index, file_index=ref.file_index)

    def video_file(self, index: int, camera: str) -> Path:
        """The mp4 holding episode `index` of `camera`; EpisodeError if it is not on disk."""
        path = self.root / self.video_relpath(index, camera)
        meta = self.episode(index)
        ref = meta.videos[camera]
        if not path.is_file():
            raise EpisodeError(
                f"{path}: episode {index}: video file missing (fields 'videos/{camera}/chunk_index' = "
                f"{ref.chunk_index}, 'videos/{camera}/file_index' = {ref.file_index} in {meta.meta_file})"
            )
        return path

    def frames_identity(self, index: int, camera: str) -> str:
        """Episode.frames_identity of episode `index` of `camera`: its mp4's path inside the dataset, its size in
        bytes and the episode's span in it (seconds), e.g. "videos/<key>/chunk-000/file-000.mp4 81234 0.0-5.0"; a
        re-encoded file differs in size, an episode moved inside a shared file in its span. EpisodeError if the
        file is not on disk."""
        path = self.video_file(index, camera)
        ref = self.episode(index).videos[camera]
        return f"{file_identity(path, self.root)} {ref.from_timestamp!r}-{ref.to_timestamp!r}"

    def data_path(self, meta: EpisodeMeta) -> Path:
        """The data parquet file holding an episode's rows."""
        return self.root / self.info["data_path"].format(
            chunk_index=meta.data_chunk_index, file_index=meta.data_file_index
        )

    def episode_table(self, index: int) -> pa.Table:
        """All data-parquet rows of one episode, in frame order, with the file's own column types.

        Reads only the row groups holding the episode (the file is indexed once, from its episode_index column);
        DatasetError if the file does not keep each episode's rows together.
        """
        meta = self.episode(index)
        path = self.data_path(meta)
        rows = self._episode_rows(path, index).sort_by("frame_index")
        if rows.num_rows != meta.length:
            raise EpisodeError(
                f"{path}: episode {index}: field 'episode_index': {rows.num_rows} rows, "
                f"but field 'length' in {meta.meta_file} says {meta.length}"
            )
        return rows

    def _episode_rows(self, path: Path, index: int) -> pa.Table:
        """The rows of episode `index` in data (or meta/episodes) file `path`, in file order, reading only the row
        groups holding them."""
        with self._lock:
            data = self._data_file(path)
            start, stop = data.spans.get(index, (0, 0))
            if start == stop:
                return data.parquet.schema_arrow.empty_table()
            first, last = np.searchsorted(data.group_starts, [start, stop - 1], side="right") - 1
            groups = [self._row_group(data, int(g)) for g in range(first, last + 1)]
        return pa.concat_tables(groups).slice(start - int(data.group_starts[first]), stop - start)

    def feature_batches(self, keys: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        """Every frame's values of numeric features `keys`, data file by data file, in batches of at most
        _BATCH_ROWS rows ({key: (rows, *shape)}): dataset-level stats without reading episode by episode."""
        shapes = {key: tuple(self.features[key]["shape"]) for key in keys}
        return _feature_batches(list(dict.fromkeys(self.data_path(meta) for meta in self.episodes)), shapes)

    def read_arrays(self, index: int) -> dict[str, np.ndarray]:
        """Numeric non-video features of one episode, each (length, *feature shape), e.g. action (T, A)."""
        table = self.episode_table(index)
        return {key: self._column_values(table, key, index) for key in self.numeric_keys}

    def episode_stats(self, index: int, features: Collection[str] | None = None) -> dict[str, Stats]:
        """The episode's stats/<feature>/<stat> columns of meta/episodes, as arrays (of `features` only, if given:
        converting one row's hundred-odd columns to Python costs about a millisecond). Read from the file when
        asked for, like the data rows, rather than held for every episode."""
        table = self._episode_rows(self.episode(index).meta_file, index)
        columns = [
            name
            for name in table.column_names
            if name.startswith("stats/") and (features is None or name[len("stats/") :].rsplit("/", 1)[0] in features)
        ]
        row = table.select(columns).to_pylist()[0]
        stats: dict[str, Stats] = {}
        for name, value in row.items():
            if value is not None:
                feature, stat = name[len("stats/") :].rsplit("/", 1)
                stats.setdefault(feature, {})[stat] = np.asarray(value)
        return stats

    def decode_frames(self, index: int, camera: str, indices: Sequence[int]) -> np.ndarray:
        """RGB frames (N, H, W, 3) uint8 of one episode and camera, in the order of `indices`.

        Frame i is the frame whose pts time is nearest to from_timestamp + i / fps, within half a
        frame. One seek to the earliest needed frame, then one forward decode to the latest.
        """
        meta = self.episode(index)
        path = self.video_file(index, camera)
        bad = [i for i in indices if not 0 <= i < meta.length]
        if bad:
            raise EpisodeError(
                f"{path}: episode {index}: frame indices {bad[:5]} outside 0..{meta.length - 1} (field 'length')"
            )
        wanted = sorted(set(indices))
        if not wanted:
            raise EpisodeError(f"{path}: episode {index}: no frame indices asked for (camera {camera!r})")
        start = meta.videos[camera].from_timestamp
        times = [start + i / self.fps for i in wanted]
        try:
            frames = decode_nearest(path, times, self.fps)
        except (av.FFmpegError, _BadStream) as exc:
            raise EpisodeError(f"{path}: episode {index}: cannot decode camera {camera!r}: {exc}") from exc
        missing = [(i, t) for i, t, f in zip(wanted, times, frames, strict=True) if f is None]
        if missing:
            i, t = missing[0]
            raise EpisodeError(
                f"{path}: episode {index}: no frame within half a frame ({500 / self.fps:.1f} ms) of frame {i} "
                f"at {t:.4f} s ({len(missing)} such frames; field 'videos/{camera}/from_timestamp' = {start})"
            )
        by_index = dict(zip(wanted, frames, strict=True))
        return np.stack([by_index[i] for i in indices])

    def _column_values(self, table: pa.Table, key: str, index: int) -> np.ndarray:
        if key not in table.column_names:
            raise EpisodeError(f"{self.root}: episode {index}: field {key!r}: column missing from the data parquet")
        try:
            return _column_to_numpy(table[key], tuple(self.features[key]["shape"]))
        except (ValueError, pa.ArrowInvalid) as exc:
            raise EpisodeError(f"{self.root}: episode {index}: field {key!r}: {exc}") from exc


@dataclass(frozen=True, eq=False)  # hashed by identity: the row-group cache is keyed by it
class _DataFile:
    """One data parquet file, indexed once: the rows each episode occupies and where each row group starts."""

    parquet: pq.ParquetFile
    group_starts: np.ndarray  # (row groups + 1,): the first row of each row group, then the file's row count
    spans: Mapping[int, tuple[int, int]]  # episode_index -> its rows [start, stop)


def _index_data_file(path: Path) -> _DataFile:
    """Index a data file from its episode_index column alone, read in batches (bounded memory). LeRobot v3.0
    addresses an episode's rows as one range (dataset_from_index..dataset_to_index), so they must be contiguous."""
    if not path.is_file():
        raise DatasetError(f"{path}: data file missing")
    parquet = pq.ParquetFile(path)
    if "episode_index" not in parquet.schema_arrow.names:
        raise DatasetError(f"{path}: field 'episode_index': column missing from the data parquet")
    spans: dict[int, tuple[int, int]] = {}
    row = 0
    for batch in parquet.iter_batches(batch_size=_BATCH_ROWS, columns=["episode_index"]):
        column = batch.column(0)
        if column.null_count:
            raise DatasetError(f"{path}: field 'episode_index': {column.null_count} empty values")
        values = column.to_numpy()
        bounds = [0, *(np.flatnonzero(np.diff(values)) + 1).tolist(), len(values)]  # runs of one episode
        for start, stop in itertools.pairwise(bounds):
            episode = int(values[start])
            first, end = spans.get(episode, (row + start, row + start))
            if end != row + start:  # a run continues only across a batch boundary
                raise DatasetError(
                    f"{path}: episode {episode}: field 'episode_index': rows not contiguous (rows {first}-{end - 1}, "
                    f"then from row {row + start}); LeRobot v3.0 keeps each episode's rows together"
                )
            spans[episode] = (first, row + stop)
        row += len(values)
    sizes = [parquet.metadata.row_group(g).num_rows for g in range(parquet.metadata.num_row_groups)]
    return _DataFile(parquet, np.cumsum([0, *sizes]), spans)


def _read_row_group(data: _DataFile, group: int) -> pa.Table:
    return data.parquet.read_row_group(group)


def _feature_batches(paths: Sequence[Path], shapes: Mapping[str, tuple[int, ...]]) -> Iterator[dict[str, np.ndarray]]:
    """The numeric features `shapes` of data files `paths`, in order, at most _BATCH_ROWS rows at a time
    ({key: (rows, *shape)}): the same batches for the writers' dataset-level stats and `tread stats`."""
    for path in paths:
        if not path.is_file():
            raise DatasetError(f"{path}: data file missing")
        parquet = pq.ParquetFile(path)
        missing = [key for key in shapes if key not in parquet.schema_arrow.names]
        if missing:
            raise DatasetError(f"{path}: field {missing[0]!r}: column missing from the data parquet")
        for batch in parquet.iter_batches(batch_size=_BATCH_ROWS, columns=list(shapes)):
            values = {}
            for key, shape in shapes.items():
                try:
                    values[key] = _column_to_numpy(batch.column(key), shape)
                except (ValueError, pa.ArrowInvalid) as exc:
                    raise DatasetError(f"{path}: field {key!r}: {exc}") from exc
            yield values


def file_identity(path: Path, root: Path) -> str:
    """A file of the dataset at `root` as frames identities name it: its path inside the dataset ("/"-separated, the
    same wherever the dataset lies) and its size in bytes (no mtime: a copy keeps it)."""
    return f"{path.relative_to(root).as_posix()} {path.stat().st_size}"


def _load_info(root: Path) -> dict[str, Any]:
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root}: not a LeRobot v3.0 dataset (no {INFO_PATH})")
    info = read_json_object(path)
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetError(
            f"{path}: field 'codebase_version' is {version!r}; only LeRobot {CODEBASE_VERSION} datasets are supported"
        )
    check_info(path, info)
    return info


def read_json_object(path: Path) -> dict[str, Any]:
    """The JSON object in `path`; DatasetError naming the file where it is not one."""
    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise DatasetError(f"{path}: not a JSON object")
    return value


def check_info(path: Path, info: Mapping[str, Any]) -> None:
    """The fields of an info.json (v3.0's or v2.x's) that the readers rely on: fps, features, the path patterns."""
    for name, kind in (("fps", (int, float)), ("features", dict), ("data_path", str)):
        if not isinstance(info.get(name), kind) or isinstance(info.get(name), bool):
            raise DatasetError(f"{path}: field {name!r} missing or of the wrong type ({info.get(name)!r})")
    if info["fps"] <= 0:
        raise DatasetError(f"{path}: field 'fps' must be positive, not {info['fps']}")
    for key, ft in info["features"].items():
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            raise DatasetError(f"{path}: field 'features.{key}' needs 'dtype' and 'shape'")
    has_video = any(ft["dtype"] == "video" for ft in info["features"].values())
    if has_video and not isinstance(info.get("video_path"), str):
        raise DatasetError(f"{path}: field 'video_path' missing although there are video features")


def _load_tasks(path: Path) -> tuple[str, ...]:
    """Task strings ordered by task_index; the string is the pandas index (named or not)."""
    if not path.is_file():
        raise DatasetError(f"{path}: tasks file missing")
    table = pq.read_table(path)
    pandas_meta = table.schema.pandas_metadata or {}
    index_columns = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
    task_column = index_columns[0] if index_columns else "task"
    if task_column not in table.column_names or "task_index" not in table.column_names:
        raise DatasetError(f"{path}: needs a task string column and field 'task_index'")
    by_index = dict(zip(table["task_index"].to_pylist(), table[task_column].to_pylist(), strict=True))
    if sorted(by_index) != list(range(len(by_index))):
        raise DatasetError(f"{path}: field 'task_index' must run 0..{len(by_index) - 1}")
    return tuple(by_index[i] for i in range(len(by_index)))


def _load_episodes(root: Path, video_keys: Sequence[str]) -> list[EpisodeMeta]:
    files = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{root / EPISODES_DIR}: no episode metadata (chunk-*/file-*.parquet)")
    required = [
        "episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
        "dataset_from_index", "dataset_to_index",
    ]  # fmt: skip
    for key in video_keys:
        required += [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
    metas = []
    for path in files:
        names = pq.read_schema(path).names
        missing = [c for c in required if c not in names]
        if missing:
            raise DatasetError(f"{path}: columns missing: {', '.join(missing)}")
        columns = required + [f"videos/{k}/to_timestamp" for k in video_keys if f"videos/{k}/to_timestamp" in names]
        for batch in pq.ParquetFile(path).iter_batches(batch_size=CHUNK_SIZE, columns=columns):
            metas += [_episode_meta(row, video_keys, path) for row in batch.to_pylist()]
    seen: set[int] = set()
    for meta in metas:
        if meta.index in seen:
            raise DatasetError(f"{meta.meta_file}: episode {meta.index}: field 'episode_index' appears twice")
        seen.add(meta.index)
    return metas


def _episode_meta(row: dict[str, Any], video_keys: Sequence[str], path: Path) -> EpisodeMeta:
    index = row["episode_index"]
    for name, value in row.items():
        if value is None and name != "tasks" and not name.endswith("/to_timestamp"):
            raise EpisodeError(f"{path}: episode {index}: field {name!r} is empty")
    if row["length"] < 0:  # 0 frames is representable; such an episode fails alone (Episode.check)
        raise EpisodeError(f"{path}: episode {index}: field 'length' must not be negative, not {row['length']}")
    videos = {
        key: VideoRef(
            chunk_index=row[f"videos/{key}/chunk_index"],
            file_index=row[f"videos/{key}/file_index"],
            from_timestamp=row[f"videos/{key}/from_timestamp"],
            to_timestamp=row.get(f"videos/{key}/to_timestamp"),
        )
        for key in video_keys
    }
    return EpisodeMeta(
        index=index,
        tasks=tuple(t for t in (row["tasks"] or []) if t),
        length=row["length"],
        dataset_from_index=row["dataset_from_index"],
        dataset_to_index=row["dataset_to_index"],
        data_chunk_index=row["data/chunk_index"],
        data_file_index=row["data/file_index"],
        videos=videos,
        meta_file=path,
    )


def _is_numeric(feature: Mapping[str, Any]) -> bool:
    try:
        return np.dtype(feature["dtype"]).kind in "biuf"
    except TypeError:  # "video", "image", "string"
        return False


def _column_to_numpy(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """A (nested) list or scalar column as an array (rows, *shape)."""
    values = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    rows = len(values)
    if values.null_count:
        raise ValueError(f"{values.null_count} empty values")
    while True:
        if isinstance(values.type, pa.ExtensionType):  # e.g. datasets' Array2D, when datasets is imported
            values = values.storage
        elif (
            pa.types.is_list(values.type)
            or pa.types.is_large_list(values.type)
            or pa.types.is_fixed_size_list(values.type)
        ):
            values = values.flatten()
        else:
            break
    flat = values.to_numpy(zero_copy_only=False)
    if flat.size != rows * int(np.prod(shape)):
        raise ValueError(f"{flat.size} values in {rows} rows do not fit the feature shape {list(shape)}")
    return flat.reshape((rows, *shape)).copy()  # writable, not a view of the (cached) Arrow buffers
