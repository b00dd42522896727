"""Shards of a run: planning, the finished marker, and merging shard outputs into the run's folder.

A shard is a slice of the run's episode list with its own output folder `<output>/shards/<id>/`,
written by an ordinary Runner (labels.jsonl, cache.sqlite, summary.json, its own lock). When that
Runner has returned, `done.json` is written atomically: a shard with it is never run again for the
stages it names. Pure planning and file I/O; nothing here imports Ray.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.labels import EpisodeLabels, dump_json, read_labels, write_labels

SHARDS_DIR = "shards"
DONE_FILE = "done.json"


@dataclass(frozen=True)
class Shard:
    id: str  # folder name: position in the plan and first/last episode, e.g. "00001-e000064-e000127"
    episodes: tuple[int, ...]  # episode indices, in the run's order

    def folder(self, out: Path) -> Path:
        return out / SHARDS_DIR / self.id


def plan_shards(episodes: Sequence[int], shard_size: int) -> list[Shard]:
    """Consecutive slices of `shard_size` episodes (the last may be shorter)."""
    slices = [tuple(episodes[i : i + shard_size]) for i in range(0, len(episodes), shard_size)]
    return [Shard(f"{k:05d}-e{s[0]:06d}-e{s[-1]:06d}", s) for k, s in enumerate(slices)]


def finished(shard: Shard, out: Path, stages: Sequence[str], retry_failed: bool = False) -> bool:
    """The shard's done marker exists for these episodes and stages (and, with retry_failed, none
    of its episodes failed)."""
    try:
        done = json.loads((shard.folder(out) / DONE_FILE).read_text())
    except (OSError, ValueError):
        return False
    if tuple(done.get("episodes", ())) != shard.episodes or not set(stages) <= set(done.get("stages", ())):
        return False
    return not (retry_failed and done.get("failed", 0))


def mark_finished(shard: Shard, out: Path, stages: Sequence[str]) -> None:
    records = read_labels(shard.folder(out) / "labels.jsonl")
    failed = sum(records[i].status == "failed" for i in shard.episodes if i in records)
    dump_json(shard.folder(out) / DONE_FILE, {"episodes": list(shard.episodes), "stages": list(stages), "failed": failed})


def seed_shard(shard: Shard, out: Path, records: dict[int, EpisodeLabels]) -> None:
    """Before a shard's first run, give it what the run's labels.jsonl already holds for its
    episodes (an earlier local run, or shards of another size), so nothing finished is redone."""
    path = shard.folder(out) / "labels.jsonl"
    mine = {i: records[i] for i in shard.episodes if i in records}
    if mine and not path.exists():
        write_labels(path, mine)


def merge_labels(shards: Sequence[Shard], out: Path) -> dict[int, EpisodeLabels]:
    """The run's records: `<output>/labels.jsonl` with each shard's records for its episodes put
    in; written atomically in episode order, as the local runner writes them."""
    records = read_labels(out / "labels.jsonl")
    for shard in shards:
        theirs = read_labels(shard.folder(out) / "labels.jsonl")
        records.update({i: theirs[i] for i in shard.episodes if i in theirs})
    write_labels(out / "labels.jsonl", records)
    return records


def merge_caches(shards: Sequence[Shard], out: Path) -> int:
    """Copy every shard's stored answers (and run counts) into `<output>/cache.sqlite`, so a later
    local run, `tread cache stats` or another shard plan reuses them; returns the answers added."""
    RequestCache(out / CACHE_FILE).close()  # creates the tables if this is the folder's first run
    db = sqlite3.connect(out / CACHE_FILE, isolation_level=None)
    try:
        before = db.execute("SELECT COUNT(*) FROM answers").fetchone()[0]
        for shard in shards:
            path = shard.folder(out) / CACHE_FILE
            if not path.exists():
                continue
            db.execute("ATTACH DATABASE ? AS shard", (str(path),))
            try:
                db.execute("BEGIN")  # one transaction per shard
                db.execute("INSERT OR IGNORE INTO answers SELECT * FROM shard.answers")
                db.execute("INSERT OR IGNORE INTO runs SELECT * FROM shard.runs")
                db.execute("COMMIT")
            finally:
                db.execute("DETACH DATABASE shard")
        return db.execute("SELECT COUNT(*) FROM answers").fetchone()[0] - before
    finally:
        db.close()
