"""D when relabelling LeRobot v2.1 / v2.0 input: the source's episodes whole as a LeRobot v3.0 dataset that links
its mp4 files (nothing decoded or re-encoded), for D_A, D_H and the mixtures to point into.

``write_subepisodes`` writes it from ``formats.lerobot_v21.LeRobotV21Dataset``: each episode's rows are copied
into v3.0 data files (bookkeeping renumbered), its mp4 of each camera is linked (``export.video_mode``) as
``videos/<key>/chunk-XXX/file-YYY.mp4`` at from_timestamp 0, its task is its first one. D_A and D_H, written
from this D, link the same files again, so all of them share the source's mp4 bytes. An episode that
cannot be in a v3.0 dataset (no task, no frames, a data file or mp4 missing or unreadable) is left out and
listed, so D's episode numbers can differ from the source's; ``meta/tread_source.json`` maps them back (as
for LIBERO HDF5, ``export.convert``) and records the source's files (sizes and mtimes, as one digest), by
which an existing complete D is kept while the source is unchanged.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Literal

from tread_local.atomic import write_atomic
from tread_local.episodes import EpisodeError
from tread_local.errors import DatasetError
from tread_local.export.convert import SOURCE_MAP_PATH, Conversion, _check_output, _read_json
from tread_local.formats.lerobot_v3 import INFO_PATH, EpisodeMeta, SubEpisode, write_subepisodes
from tread_local.formats.lerobot_v21 import LeRobotV21Dataset

FORMAT = "lerobot_v21"


def ensure_lerobot_view(
    source: str | Path, out: str | Path, *, video_mode: Literal["hardlink", "symlink", "copy"] = "hardlink"
) -> Conversion:
    """The v3.0 view of the LeRobot v2.x dataset `source` at `out`: kept if complete and made from the same
    files with the same `video_mode`, else (re)written (see the module doc)."""
    dataset, out = LeRobotV21Dataset(source), Path(out)
    files = _files_digest(dataset.root)
    options = {"video_mode": video_mode}
    record, info = _read_json(out / SOURCE_MAP_PATH), _read_json(out / INFO_PATH)
    if (
        record.get("format") == FORMAT
        and record.get("source") == str(dataset.root.resolve())
        and record.get("options") == options
        and record.get("files") == files
        and info.get("total_episodes") == len(record.get("episodes", []))
    ):
        written = tuple(e["source_episode"] for e in record["episodes"])
        skipped = tuple((e["source_episode"], e["error"]) for e in record.get("skipped", []))
        return Conversion(out, written, skipped, int(info.get("total_frames", 0)), reused=True)
    _check_output(dataset.root, out)
    items, skipped = [], []
    for meta in dataset.episodes:
        try:
            items.append(_whole_episode(dataset, meta))
        except EpisodeError as e:
            skipped.append((meta.index, str(e)))
    if not items:
        first = f"; first: {skipped[0][1]}" if skipped else ""
        raise DatasetError(f"{dataset.root}: no episode can be in D ({len(skipped)} left out{first})")
    (out / SOURCE_MAP_PATH).unlink(missing_ok=True)  # an old D stays marked unfinished until the new one is done
    report = write_subepisodes(dataset, out, items, video_mode=video_mode)
    written = tuple(item.source_episode for item in items)
    record = {
        "format": FORMAT,
        "source": str(dataset.root.resolve()),
        "codebase_version": dataset.version,
        "options": options,
        "files": files,
        "episodes": [{"source_episode": i} for i in written],
        "skipped": [{"source_episode": i, "error": why} for i, why in skipped],
    }
    write_atomic(out / SOURCE_MAP_PATH, json.dumps(record, indent=2, ensure_ascii=False) + "\n")
    return Conversion(out, written, tuple(skipped), report.frames, reused=False)


def _whole_episode(dataset: LeRobotV21Dataset, meta: EpisodeMeta) -> SubEpisode:
    """The episode as one sub-episode of D, once everything D needs of it is there; else EpisodeError."""
    if not meta.tasks:
        raise EpisodeError(f"{meta.meta_file}: episode {meta.index}: field 'tasks': no task, so it cannot be in D")
    if meta.length < 1:
        raise EpisodeError(f"{meta.meta_file}: episode {meta.index}: field 'length': 0 frames, so it cannot be in D")
    for key in dataset.video_keys:
        dataset.video_file(meta.index, key)
    dataset.episode_table(meta.index)  # the data file: readable, `length` rows, timestamps i / fps
    return SubEpisode(meta.index, 0, meta.length, meta.tasks[0])


def _files_digest(root: Path) -> str:
    """One digest of every file's path, size and mtime under the dataset's folder."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        st = path.stat()
        digest.update(f"{path.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()
