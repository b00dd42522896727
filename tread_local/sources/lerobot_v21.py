"""Episodes of a local LeRobot v2.1 or v2.0 dataset, read lazily through formats.lerobot_v21 (nothing converted),
and D when relabelling one: the source's episodes whole as one LeRobot v3.0 dataset at `<output>/D`, for D_A,
D_H and the mixtures to point into.

Linked, where every camera is an mp4 (the usual case): ``write_subepisodes`` writes it from
``formats.lerobot_v21.LeRobotV21Dataset``, copying each episode's rows into v3.0 data files (bookkeeping
renumbered) and linking (``export.video_mode``) its mp4 of each camera as ``videos/<key>/chunk-XXX/file-YYY.mp4``
at from_timestamp 0. Nothing is decoded or re-encoded; D_A and D_H, written from this D, link the same files
again, so all of them share the source's mp4 bytes.

Converted, where a camera is an ``image`` feature (frames as PNG bytes in the parquet, as openpi's LIBERO
copy stores them), which no v3.0 episode can point into: every frame is decoded and encoded once with
``write_dataset`` (lerobot's settings: h264, yuv420p, CRF 30, a keyframe every 2 frames; the numeric
features renamed ``<name>_<i>`` as there), like LIBERO HDF5 input (``sources.libero_hdf5``).

Either way the task is the episode's first one. An episode that cannot be in D (no task, no frames, a data
parquet or mp4 missing or unreadable, an image that does not decode) is left out and listed, so D's episode
numbers can differ from the source's; ``meta/tread_source.json`` maps them back and records the source's
files (paths, sizes and mtimes, as one digest), by which an existing complete D is kept while the source
is unchanged.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tread_local.episodes import Episode, EpisodeError
from tread_local.errors import DatasetError
from tread_local.formats.lerobot_v3 import (
    EpisodeMeta,
    NewEpisode,
    SubEpisode,
    write_dataset,
    write_subepisodes,
)
from tread_local.formats.lerobot_v21 import READ_VERSIONS, LeRobotV21Dataset
from tread_local.sources.base import D_DIR, Source, VideoMode
from tread_local.sources.copy import SOURCE_MAP_PATH, Conversion, check_output, reused_copy, write_record
from tread_local.sources.lerobot_v3 import dataset_episodes, lerobot_version

FORMAT = "lerobot_v21"
Skipped = list[tuple[int, str]]  # (source episode, why it is not in D)


@dataclass(frozen=True)
class LeRobotV21Source(Source):
    format = FORMAT

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (lerobot_version(path) or "") in READ_VERSIONS

    def episodes(self, camera: str | None, out: Path) -> list[Episode]:
        """One Episode per dataset episode, in episode_index order, as a LeRobot v3.0 source gives them."""
        return dataset_episodes(LeRobotV21Dataset(self.path), camera)

    def d_copy(self, out: Path, video_mode: VideoMode) -> Conversion:
        """D at `<out>/D`: kept if complete and made from the same files (and, when linked, with the same
        `video_mode`), else (re)written, linked or converted (see the module doc)."""
        dataset, out = LeRobotV21Dataset(self.path), out / D_DIR
        video = "encoded" if dataset.image_keys else "linked"
        options = {"video": video} | ({"video_mode": video_mode} if video == "linked" else {})
        files = _files_digest(dataset.root)
        kept = reused_copy(
            out, {"format": FORMAT, "source": str(dataset.root.resolve()), "options": options, "files": files}
        )
        if kept is not None:
            return kept
        check_output(dataset.root, out)
        (out / SOURCE_MAP_PATH).unlink(missing_ok=True)  # an old D stays marked unfinished until the new one is done
        if video == "linked":
            written, skipped = _write_linked(dataset, out, video_mode)
        else:
            written, skipped = _write_encoded(dataset, out)
        record = {
            "format": FORMAT,
            "source": str(dataset.root.resolve()),
            "codebase_version": dataset.version,
            "options": options,
            "files": files,
            "episodes": [{"source_episode": i} for i in written],
            "skipped": [{"source_episode": i, "error": why} for i, why in skipped],
        }
        write_record(out, record)
        frames = sum(dataset.episode(i).length for i in written)
        return Conversion(out, tuple(written), tuple(skipped), frames, reused=False)


def _write_linked(dataset: LeRobotV21Dataset, out: Path, video_mode: VideoMode) -> tuple[list[int], Skipped]:
    items: list[SubEpisode] = []
    skipped: Skipped = []
    for meta in dataset.episodes:
        try:
            items.append(_whole_episode(dataset, meta))
        except EpisodeError as e:
            skipped.append((meta.index, str(e)))
    if not items:
        raise _nothing_in_d(dataset, skipped)
    write_subepisodes(dataset, out, items, video_mode=video_mode)
    return [item.source_episode for item in items], skipped


def _write_encoded(dataset: LeRobotV21Dataset, out: Path) -> tuple[list[int], Skipped]:
    written: list[int] = []
    skipped: Skipped = []

    def episodes() -> Iterator[NewEpisode]:
        for meta in dataset.episodes:
            try:
                item = _whole_episode(dataset, meta)
                frames = {
                    cam: dataset.decode_frames(meta.index, cam, range(meta.length)) for cam in dataset.camera_keys
                }
                episode = NewEpisode(item.task, frames, dataset.read_arrays(meta.index))
            except EpisodeError as e:
                skipped.append((meta.index, str(e)))
                continue
            written.append(meta.index)
            yield episode

    try:
        write_dataset(out, fps=dataset.fps, episodes=episodes(), robot_type=dataset.info.get("robot_type") or "unknown")
    except DatasetError:
        if skipped and not written:  # every episode was left out ("no episodes to write")
            raise _nothing_in_d(dataset, skipped) from None
        raise
    return written, skipped


def _whole_episode(dataset: LeRobotV21Dataset, meta: EpisodeMeta) -> SubEpisode:
    """The episode as one sub-episode of D, once its metadata, data file and mp4 files are there; else EpisodeError."""
    if not meta.tasks:
        raise EpisodeError(f"{meta.meta_file}: episode {meta.index}: field 'tasks': no task, so it cannot be in D")
    if meta.length < 1:
        raise EpisodeError(f"{meta.meta_file}: episode {meta.index}: field 'length': 0 frames, so it cannot be in D")
    for key in dataset.video_keys:
        dataset.video_file(meta.index, key)
    dataset.episode_table(meta.index)  # the data file: readable, `length` rows, timestamps i / fps
    return SubEpisode(meta.index, 0, meta.length, meta.tasks[0])


def _nothing_in_d(dataset: LeRobotV21Dataset, skipped: Skipped) -> DatasetError:
    first = f"; first: {skipped[0][1]}" if skipped else ""
    return DatasetError(f"{dataset.root}: no episode can be in D ({len(skipped)} left out{first})")


def _files_digest(root: Path) -> str:
    """One digest of every file's path, size and mtime under the dataset's folder."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        st = path.stat()
        digest.update(f"{path.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()
