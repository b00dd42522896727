"""A LeRobot v2.1 copy of a LeRobot v3.0 dataset, for readers pinned to v2.1 (openpi).

The layout (``layout``) is the one lerobot 0.3.3 reads; every mp4 written here starts at pts 0 with time
base 1 / fps, so frame i is found at its row's ``timestamp`` i / fps.

Video. Every episode's frames are decoded from the v3.0 source (``LeRobotV3Dataset.decode_frames``,
PyAV, RGB) and encoded into one mp4 per episode and camera. Two settings:

* ``"h264"`` (default): libx264, yuv420p, CRF 18, a keyframe every 2 frames. Any H.264 decoder reads
  it (torchcodec, torchvision's pyav backend, hardware decoders); it is lossy: on the sample dataset
  (128x128 synthetic scenes, an h264 yuv420p CRF 30 source) the largest pixel difference to the
  source frames was 36-38 of 255, at sharp colour edges (the chroma is subsampled a second time),
  99% of pixels within 7 and the mean absolute difference 1.4 (tests/hooks/test_openpi_v21.py bounds it at
  48 / 2.5); about 0.75 MB per 1000 frames and camera at 128x128.
* ``"lossless"``: libx264rgb, rgb24, CRF 0 (H.264 High 4:4:4 Predictive). Decoded to RGB, it gives
  exactly the frames the v3.0 reader returns (max difference 0 with lerobot 0.3.3 + torchcodec here),
  at about 6 times the size of "h264" on the sample data. Software decoders (FFmpeg's h264, so torchcodec
  and pyav on CPU) read it; hardware decoders usually do not support 4:4:4.

Episodes showing the same source frames (the materialised mixture repeats sub-episodes; D and a
whole-episode D_A segment show the same range) share one encoded mp4 per camera by hard link (a
copy where the filesystem cannot link); nothing is encoded twice.

Stats: per-episode stats are the v3.0 source's ``stats/<feature>/{min,max,mean,std,count}`` (exact
for numeric features; for video, the source episode's per-channel stats of the source pixels, not
re-measured on the re-encoded frames); ``meta/stats.json`` is the source's ``meta/stats.json`` with
the same five keys. The whole dataset is built in a staging folder beside the target and renamed
into place, so a failure leaves nothing behind and an existing copy stays until the new one is whole.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tread_local.atomic import staged_dir
from tread_local.episodes import EpisodeError
from tread_local.formats.lerobot_v3 import CHUNK_SIZE, DatasetError, LeRobotV3Dataset
from tread_local.formats.lerobot_v3.layout import LEROBOT_DATASET, _parent_made, _place_file, _write_json
from tread_local.formats.lerobot_v21.layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    EPISODES_STATS_PATH,
    INFO_PATH,
    STAT_NAMES,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
)

VideoMode = Literal["h264", "lossless"]


@dataclass(frozen=True)
class _Encoding:
    encoder: str  # PyAV / FFmpeg encoder name
    pix_fmt: str
    options: Mapping[str, str]


ENCODINGS: dict[str, _Encoding] = {
    "h264": _Encoding("libx264", "yuv420p", {"crf": "18", "g": "2", "preset": "medium"}),
    "lossless": _Encoding("libx264rgb", "rgb24", {"crf": "0", "g": "2", "preset": "medium"}),
}
_DECODE_BATCH = 256  # frames decoded at once per episode and camera (bounds memory on long episodes)


@dataclass(frozen=True)
class V21Report:
    """What write_v21 produced."""

    root: Path
    episodes: int
    frames: int
    videos_encoded: int  # mp4 files encoded (one per distinct source frame range and camera)
    videos_linked: int  # mp4 files that are hard links (or copies) of an encoded one
    bytes: int  # disk the dataset takes (each hard-linked file counted once)
    seconds: float


def write_v21(source_root: str | Path, out_root: str | Path, *, video: VideoMode = "h264") -> V21Report:
    """Write the LeRobot v3.0 dataset at `source_root` as a LeRobot v2.1 dataset at `out_root` (atomically).

    Episode e of the output is the source's e-th row of meta/episodes; its tasks, per-frame
    task_index and numeric columns are copied, timestamp / frame_index / episode_index / index are
    renumbered. `video`: "h264" (default, lossy) or "lossless"; see the module doc.
    """
    started = time.monotonic()
    if video not in ENCODINGS:
        raise DatasetError(f"{out_root}: field 'video': {video!r} is not one of {', '.join(ENCODINGS)}")
    encoding = ENCODINGS[video]
    source = LeRobotV3Dataset(source_root)  # DatasetError naming the file and field when not v3.0
    out_root = Path(out_root).parent.resolve() / Path(out_root).name
    if out_root == source.root.resolve() or source.root.resolve().is_relative_to(out_root):
        raise DatasetError(f"{out_root}: output folder must not be the source {source.root} or contain it")
    if not source.episodes:
        raise DatasetError(f"{source.root / 'meta/episodes'}: no episodes to write")
    for meta in source.episodes:  # every check that needs no decoding, before anything is written
        if meta.length < 1:
            raise EpisodeError(
                f"{meta.meta_file}: episode {meta.index}: field 'length' is {meta.length}; need >= 1 frame"
            )
        for key in source.video_keys:
            source.video_file(meta.index, key)  # EpisodeError naming the missing mp4 and its fields
    for key in source.video_keys:
        height, width = source.features[key]["shape"][:2]
        if encoding.pix_fmt == "yuv420p" and (height % 2 or width % 2):
            raise DatasetError(
                f"{source.root / 'meta/info.json'}: field 'features.{key}.shape': {height}x{width} is odd, which "
                f"yuv420p cannot hold; use video='lossless'"
            )
    features = _features(source, encoding)
    task_of = dict(enumerate(source.tasks))

    with staged_dir(out_root, LEROBOT_DATASET) as stage:
        encoded: dict[tuple[str, str, int, int], Path] = {}  # (camera, source mp4, first frame, length) -> staged mp4
        episodes_lines, stats_lines = [], []
        frames = linked = 0
        for e, meta in enumerate(source.episodes):
            chunk = e // CHUNK_SIZE
            table = source.episode_table(meta.index)
            _write_data(stage / DATA_PATH.format(episode_chunk=chunk, episode_index=e), table, e, frames, source.fps)
            for key in source.video_keys:
                path = stage / VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=e)
                span = (key, source.video_relpath(meta.index, key),
                        round(meta.videos[key].from_timestamp * source.fps), meta.length)  # fmt: skip
                if span in encoded:
                    _place_file(encoded[span], path, path, "hardlink")
                    linked += 1
                else:
                    _encode_episode(source, meta.index, key, path, encoding)
                    encoded[span] = path
            tasks = list(meta.tasks) or sorted({task_of[i] for i in table["task_index"].to_pylist()})
            episodes_lines.append({"episode_index": e, "tasks": tasks, "length": meta.length})
            stats = source.episode_stats(meta.index) | _numbering_stats(meta.length, e, frames, source.fps)
            stats_lines.append({"episode_index": e, "stats": _v21_stats(stats, features)})
            frames += meta.length
        _write_jsonl(stage / EPISODES_PATH, episodes_lines)
        _write_jsonl(stage / TASKS_PATH, [{"task_index": i, "task": t} for i, t in task_of.items()])
        _write_jsonl(stage / EPISODES_STATS_PATH, stats_lines)
        _write_json(stage / STATS_PATH, _v21_stats(_load_json(source.root / STATS_PATH), features))
        episodes = len(source.episodes)
        _write_json(stage / INFO_PATH, {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": source.info.get("robot_type"),
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": len(task_of),
            "total_videos": episodes * len(source.video_keys),
            "total_chunks": (episodes - 1) // CHUNK_SIZE + 1,
            "chunks_size": CHUNK_SIZE,
            "fps": source.fps,
            "splits": {"train": f"0:{episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if source.video_keys else None,
            "features": features,
        })  # fmt: skip
        inodes = {(p.stat().st_dev, p.stat().st_ino): p.stat().st_size for p in stage.rglob("*") if p.is_file()}
    return V21Report(out_root, episodes, frames, len(encoded), linked, sum(inodes.values()), time.monotonic() - started)


def _features(source: LeRobotV3Dataset, encoding: _Encoding) -> dict[str, dict[str, Any]]:
    """The source's features; video ones say the codec and pixel format written here."""
    features = json.loads(json.dumps(source.features))
    for key in source.video_keys:
        ft = features[key]
        height, width = ft["shape"][:2]
        ft["info"] = {
            **(ft.get("info") or {}),
            "video.height": height,
            "video.width": width,
            "video.codec": "h264",
            "video.pix_fmt": encoding.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": source.fps,
            "video.channels": 3,
            "has_audio": False,
        }
    return features


def _write_data(path: Path, table: pa.Table, episode: int, first_index: int, fps: float) -> None:
    """One episode's rows with v2.1's numbering: timestamp i / fps, frame_index i, index from first_index."""
    n = table.num_rows
    numbering = {
        "timestamp": pa.array(np.arange(n) / fps, pa.float32()),
        "frame_index": pa.array(np.arange(n), pa.int64()),
        "episode_index": pa.array(np.full(n, episode), pa.int64()),
        "index": pa.array(np.arange(first_index, first_index + n), pa.int64()),
    }
    for name, column in numbering.items():
        column = column.cast(table.schema.field(name).type) if name in table.column_names else column
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), name, column)
        else:
            table = table.append_column(name, column)
    pq.write_table(table.replace_schema_metadata(None), _parent_made(path))


def _numbering_stats(n: int, episode: int, first_index: int, fps: float) -> dict[str, dict[str, np.ndarray]]:
    """Exact stats of the renumbered columns of one episode (the source's describe its own numbering)."""
    columns = {
        "timestamp": (np.arange(n) / fps).astype(np.float32),
        "frame_index": np.arange(n),
        "episode_index": np.full(n, episode),
        "index": np.arange(first_index, first_index + n),
    }
    return {
        name: {
            "min": v.min(keepdims=True),
            "max": v.max(keepdims=True),
            "mean": v.mean(keepdims=True, dtype=np.float64),
            "std": v.std(keepdims=True, dtype=np.float64),
            "count": np.array([n]),
        }
        for name, v in columns.items()
    }


def _encode_episode(source: LeRobotV3Dataset, index: int, camera: str, path: Path, encoding: _Encoding) -> None:
    """Decode every frame of one episode and camera from the source and encode them; frame i gets pts i."""
    length = source.episode(index).length
    fps = source.fps
    rate = Fraction(fps).limit_denominator(1001)
    _parent_made(path)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(encoding.encoder, rate=rate, options=dict(encoding.options))
        stream.pix_fmt = encoding.pix_fmt
        for start in range(0, length, _DECODE_BATCH):
            batch = source.decode_frames(index, camera, range(start, min(start + _DECODE_BATCH, length)))
            if start == 0:
                stream.height, stream.width = batch.shape[1:3]
            for i, image in enumerate(batch, start):
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts, frame.time_base = i, 1 / rate
                container.mux(stream.encode(frame))
        container.mux(stream.encode())


def _v21_stats(stats: Mapping[str, Mapping[str, Any]], features: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """{feature: {min, max, mean, std, count}} as JSON lists, for the features the output has."""
    out = {}
    for key, values in stats.items():
        if key in features and all(name in values for name in STAT_NAMES):
            out[key] = {name: np.asarray(values[name]).tolist() for name in STAT_NAMES}
    return out


def _load_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from exc


def _write_jsonl(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    _parent_made(path).write_text("".join(json.dumps(row, ensure_ascii=False) + "\n" for row in rows))


def video_files(
    root: str | Path, episode_index: int, video_keys: Sequence[str], chunks_size: int = CHUNK_SIZE
) -> dict[str, Path]:
    """{camera: path} of one episode's mp4 files in a v2.1 dataset written here."""
    root = Path(root)
    chunk = episode_index // chunks_size
    return {
        k: root / VIDEO_PATH.format(episode_chunk=chunk, video_key=k, episode_index=episode_index) for k in video_keys
    }
