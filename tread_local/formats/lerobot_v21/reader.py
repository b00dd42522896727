"""The LeRobot v2.1 (and v2.0) reader: LeRobotV21Dataset, a v2.x dataset read as the LeRobot v3.0 dataset it
maps onto, without converting anything.

A v2.x episode has a data parquet and, per camera, an mp4 of its own, whose frame i is at its row's
``timestamp``, i / fps (lerobot checks that within ``tolerance_s``, 1e-4 s; so does this reader). In v3.0
terms that mp4 is one video file holding one episode from ``from_timestamp`` 0, so the view gives
episode e's video of every camera the v3.0 file indices (chunk, file) = divmod(e, 1000), i.e. the path
``videos/<key>/chunk-{e // 1000:03d}/file-{e % 1000:03d}.mp4`` (``video_relpath``), while ``video_file``
is the v2.x file itself. ``write_subepisodes`` links that file under the v3.0 path and points its
episodes into it: a v3.0 dataset derived from a v2.x one shares the source's mp4 files, never decodes or
re-encodes them. Everything else the v3.0 reader does (rows, frames, arrays, stats batches) reads the
v2.x files through the same code, one data file per episode.

Cameras stored as ``image`` features (PNG or JPEG bytes in each row, as openpi's LIBERO copy keeps them) are
read from the episode's rows (``image_keys``; ``camera_keys`` holds both kinds); no v3.0 episode can point
into them, so a dataset derived from such a source has to encode them (sources.lerobot_v21).

``info`` is the info.json of that v3.0 view (the v2.x one less ``total_chunks`` / ``total_videos``,
with v3.0's version and path patterns: what a derived dataset copies); ``source_info`` the file's own.
Per-episode stats are v2.1's ``meta/episodes_stats.jsonl`` lines, read when asked for; v2.0 has none
(its ``meta/stats.json`` is dataset-level), so a dataset derived from v2.0 has no video stats.

Bad input fails its episode with an EpisodeError naming the file, the episode and the field: a data
parquet missing, unreadable or holding other rows than ``length`` says, timestamps that are not
frame_index / fps, an mp4 missing, an image that does not decode. A broken metadata file (info.json,
episodes.jsonl, tasks.jsonl) is a DatasetError naming the file, its line and the field.
"""

from __future__ import annotations

import functools
import io
import json
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import PIL.Image
import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError

from tread_local.episodes import EpisodeError
from tread_local.errors import DatasetError, first_problem
from tread_local.formats.lerobot_v3.layout import CHUNK_SIZE, DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH
from tread_local.formats.lerobot_v3.layout import CODEBASE_VERSION as V3_VERSION
from tread_local.formats.lerobot_v3.reader import (
    EpisodeMeta,
    LeRobotV3Dataset,
    VideoRef,
    check_info,
    file_identity,
    read_json_object,
)
from tread_local.formats.lerobot_v21.layout import (
    EPISODES_PATH,
    EPISODES_STATS_PATH,
    INFO_PATH,
    READ_VERSIONS,
    TASKS_PATH,
    TOLERANCE_S,
)
from tread_local.formats.stats import Stats

_V2_ONLY_INFO = ("total_chunks", "total_videos")  # info.json fields that v3.0 does not have


class _Line(BaseModel):
    model_config = ConfigDict(extra="ignore")


class _EpisodeLine(_Line):
    episode_index: StrictInt = Field(ge=0)
    tasks: list[StrictStr] = []  # an episode without a task fails alone (its instruction is "")
    length: StrictInt = Field(ge=0)  # 0 frames is representable; such an episode fails alone (Episode.check)


class _TaskLine(_Line):
    task_index: StrictInt = Field(ge=0)
    task: StrictStr


class LeRobotV21Dataset(LeRobotV3Dataset):
    """A local LeRobot v2.1 or v2.0 dataset, read lazily as the v3.0 dataset it maps onto (see the module doc)."""

    source_info: dict[str, Any]  # the dataset's own meta/info.json
    chunks_size: int  # episodes per chunk folder

    def _read_info(self) -> dict[str, Any]:
        path = self.root / INFO_PATH
        if not path.is_file():
            raise DatasetError(f"{self.root}: not a LeRobot v2.1 dataset (no {INFO_PATH})")
        info = read_json_object(path)
        version = info.get("codebase_version")
        if version not in READ_VERSIONS:
            raise DatasetError(
                f"{path}: field 'codebase_version' is {version!r}, not one of {', '.join(READ_VERSIONS)}"
            )
        check_info(path, info)
        chunks_size = info.get("chunks_size", CHUNK_SIZE)
        if not isinstance(chunks_size, int) or isinstance(chunks_size, bool) or chunks_size < 1:
            raise DatasetError(f"{path}: field 'chunks_size' must be a positive int, not {chunks_size!r}")
        self.source_info, self.chunks_size = info, chunks_size
        has_video = any(ft["dtype"] == "video" for ft in info["features"].values())
        return {k: v for k, v in info.items() if k not in _V2_ONLY_INFO} | {
            "codebase_version": V3_VERSION,
            "chunks_size": CHUNK_SIZE,
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH if has_video else None,
        }

    @property
    def version(self) -> str:
        return self.source_info["codebase_version"]

    @functools.cached_property
    def image_keys(self) -> tuple[str, ...]:
        """Cameras stored as images in the data parquet (PNG bytes per row), not as mp4 files."""
        return tuple(k for k, ft in self.features.items() if ft["dtype"] == "image")

    @property
    def camera_keys(self) -> tuple[str, ...]:
        return self.video_keys + self.image_keys

    def check_camera(self, camera: str) -> None:
        if camera not in self.camera_keys:
            raise DatasetError(
                f"{self.root / INFO_PATH}: unknown camera key {camera!r} (field 'features'; "
                f"cameras: {', '.join(self.camera_keys) or 'none'})"
            )

    def decode_frames(self, index: int, camera: str, indices: Sequence[int]) -> np.ndarray:
        """RGB frames (N, H, W, 3) uint8 of one episode and camera, in the order of `indices`: an mp4's as the
        v3.0 reader decodes them, an image feature's from its PNG (or JPEG) bytes in the episode's rows."""
        if camera not in self.image_keys:
            return super().decode_frames(index, camera, indices)
        meta = self.episode(index)
        path = self.data_path(meta)
        bad = [i for i in indices if not 0 <= i < meta.length]
        if bad:
            raise EpisodeError(
                f"{path}: episode {index}: frame indices {bad[:5]} outside 0..{meta.length - 1} (field 'length')"
            )
        column = self.episode_table(index)[camera]
        shape = tuple(self.features[camera]["shape"])
        return np.stack([_image(column[i].as_py(), shape, f"{path}: episode {index}: field {camera!r}: frame {i}")
                         for i in indices])  # fmt: skip

    def frames_identity(self, index: int, camera: str) -> str:
        """An mp4 camera's as the v3.0 reader gives it (the episode's own mp4); an image feature's: the episode's data
        parquet, which holds its frames, by path and size."""
        if camera not in self.image_keys:
            return super().frames_identity(index, camera)
        path = self.data_path(self.episode(index))
        if not path.is_file():
            raise EpisodeError(
                f"{path}: episode {index}: data file missing (field 'data_path' of {self.root / INFO_PATH})"
            )
        return file_identity(path, self.root)

    def _read_tasks(self) -> tuple[str, ...]:
        path = self.root / TASKS_PATH
        by_index: dict[int, str] = {}
        for where, line in _jsonl(path, _TaskLine):
            if line.task_index in by_index:
                raise DatasetError(f"{where}: field 'task_index': {line.task_index} appears twice")
            by_index[line.task_index] = line.task
        if sorted(by_index) != list(range(len(by_index))):
            raise DatasetError(f"{path}: field 'task_index' must run 0..{len(by_index) - 1}")
        return tuple(by_index[i] for i in range(len(by_index)))

    def _read_episodes(self) -> list[EpisodeMeta]:
        path = self.root / EPISODES_PATH
        lines: dict[int, _EpisodeLine] = {}
        for where, line in _jsonl(path, _EpisodeLine):
            if line.episode_index in lines:
                raise DatasetError(f"{where}: episode {line.episode_index}: field 'episode_index' appears twice")
            lines[line.episode_index] = line
        metas, first = [], 0
        for index in sorted(lines):  # lerobot orders them by episode_index, and so their rows
            line = lines[index]
            chunk_index, file_index = divmod(index, CHUNK_SIZE)  # the view's video file of the episode
            videos = {key: VideoRef(chunk_index, file_index, 0.0, line.length / self.fps) for key in self.video_keys}
            metas.append(
                EpisodeMeta(
                    index=index,
                    tasks=tuple(t for t in line.tasks if t),
                    length=line.length,
                    dataset_from_index=first,
                    dataset_to_index=first + line.length,
                    data_chunk_index=index // self.chunks_size,
                    data_file_index=index,  # one data file per episode, named by its index
                    videos=videos,
                    meta_file=path,
                )
            )
            first += line.length
        return metas

    def data_path(self, meta: EpisodeMeta) -> Path:
        """The episode's own data parquet file."""
        return self.root / self.source_info["data_path"].format(
            episode_chunk=meta.index // self.chunks_size, episode_index=meta.index
        )

    def video_file(self, index: int, camera: str) -> Path:
        """The episode's own mp4 of `camera`; EpisodeError if it is not on disk."""
        self.check_camera(camera)
        self.episode(index)  # EpisodeError if there is no such episode
        path = self.root / self.source_info["video_path"].format(
            episode_chunk=index // self.chunks_size, video_key=camera, episode_index=index
        )
        if not path.is_file():
            raise EpisodeError(
                f"{path}: episode {index}: video file missing (field 'video_path' of {self.root / INFO_PATH}, "
                f"camera {camera!r})"
            )
        return path

    def episode_table(self, index: int) -> pa.Table:
        """The rows of the episode's data file, in frame order, checked: as many as its length, and frame i at
        timestamp i / fps (within lerobot's tolerance_s), where the view shows it."""
        path = self.data_path(self.episode(index))
        if not path.is_file():
            raise EpisodeError(
                f"{path}: episode {index}: data file missing (field 'data_path' of {self.root / INFO_PATH})"
            )
        try:
            table = super().episode_table(index)
        except (OSError, pa.ArrowException) as exc:
            raise EpisodeError(f"{path}: episode {index}: cannot read the data file: {exc}") from exc
        except DatasetError as exc:  # the base reader's problem with the file, "<path>: <problem>"
            raise EpisodeError(f"{path}: episode {index}: {str(exc).removeprefix(f'{path}: ')}") from exc
        if "timestamp" not in table.column_names:
            raise EpisodeError(f"{path}: episode {index}: field 'timestamp': column missing from the data parquet")
        timestamps = table["timestamp"].to_numpy().astype(np.float64)
        late = np.flatnonzero(np.abs(timestamps - np.arange(len(timestamps)) / self.fps) > TOLERANCE_S)
        if len(late):
            i = int(late[0])
            raise EpisodeError(
                f"{path}: episode {index}: field 'timestamp': frame {i} at {timestamps[i]:.6f} s, not "
                f"frame_index / fps = {i / self.fps:.6f} s ({len(late)} such frames; tolerance {TOLERANCE_S} s)"
            )
        return table

    def episode_stats(self, index: int, features: Collection[str] | None = None) -> dict[str, Stats]:
        """The episode's line of meta/episodes_stats.jsonl (of `features` only, if given) as arrays; {} for a v2.0
        dataset, which has no per-episode stats."""
        raw = self._stats_lines.get(self.episode(index).index)
        if raw is None:
            return {}
        where = f"{self.root / EPISODES_STATS_PATH}: episode {index}"
        try:
            stats = json.loads(raw)["stats"]
            return {
                feature: {name: np.asarray(value) for name, value in values.items()}
                for feature, values in stats.items()
                if features is None or feature in features
            }
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise EpisodeError(f"{where}: field 'stats': not {{feature: {{stat: values}}}} ({exc!r})") from None

    @functools.cached_property
    def _stats_lines(self) -> dict[int, str]:
        """episode_index -> its episodes_stats line, unparsed (parsed when its episode's stats are asked for)."""
        path = self.root / EPISODES_STATS_PATH
        if self.version == "v2.0" or not path.is_file():
            return {}
        lines = {}
        for number, raw in enumerate(path.read_text().splitlines(), 1):
            if raw.strip():
                lines[_stats_index(raw, f"{path}: line {number}")] = raw
        return lines


def _stats_index(raw: str, where: str) -> int:
    """The episode_index of one episodes_stats line."""
    try:
        value = json.loads(raw)["episode_index"]
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{where}: field 'episode_index': missing or not JSON ({exc!r})") from None
    if not isinstance(value, int) or isinstance(value, bool):
        raise DatasetError(f"{where}: field 'episode_index': {value!r} is not an int")
    return value


def _image(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """One image cell ({"bytes": PNG / JPEG, "path": ...}, as datasets' Image feature stores it) as RGB uint8."""
    data = value.get("bytes") if isinstance(value, dict) else value
    if not isinstance(data, bytes):
        raise EpisodeError(f"{where}: no image bytes in the parquet ({type(value).__name__})")
    try:
        with PIL.Image.open(io.BytesIO(data)) as image:
            frame = np.asarray(image.convert("RGB"))
    except (OSError, ValueError) as exc:  # PIL.UnidentifiedImageError is an OSError
        raise EpisodeError(f"{where}: cannot decode the image: {exc}") from None
    if frame.shape != shape:
        raise EpisodeError(f"{where}: image of shape {list(frame.shape)}, but meta/info.json says {list(shape)}")
    return frame


def _jsonl(path: Path, model: type[_Line]) -> Iterator[tuple[str, Any]]:
    """(where, parsed line) for each non-empty line of a JSON-lines file; DatasetError naming file, line and field."""
    if not path.is_file():
        raise DatasetError(f"{path}: file missing (a LeRobot v2.x dataset has one)")
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        if not raw.strip():
            continue
        where = f"{path}: line {number}"
        try:
            yield where, model.model_validate_json(raw)
        except ValidationError as exc:
            raise DatasetError(first_problem(exc, where, "(the line)")) from None
