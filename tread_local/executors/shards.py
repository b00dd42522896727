"""Shards of a run: planning, the finished marker, and merging shard outputs into the run's folder.

A shard is a slice of the run's episode list with its own output folder `<output>/shards/<id>/`,
written by `run_stages` (labels.jsonl and its journal, cache.sqlite, its own lock). When that has
returned, `done.json` is written atomically: a shard with it is never run again for the stages it
names. Labels are seeded and merged by streaming the files (memory: an entry per shard, not per
record). Pure planning and file I/O; nothing here imports Ray.
"""

from __future__ import annotations

import heapq
import json
import sqlite3
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from tread_local.atomic import atomic_writer, dump_json
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.labels import (
    LABELS_FILE,
    LabelStore,
    episode_lines,
    journal_of,
    read_labels,
)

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


def finished(
    shard: Shard, out: Path, fingerprints: Mapping[str, str], retry_failed: bool = False, source: str = ""
) -> bool:
    """The shard's done marker exists for these episodes and stages, run with these settings (the
    stages' fingerprints, runner.run_fingerprints) on these episodes (`source`: a digest of what the
    labels describe of them, their instructions, lengths, fps and frames' files; a marker without one
    is run again), and, with retry_failed, none of its episodes failed."""
    try:
        done = json.loads((shard.folder(out) / DONE_FILE).read_text())
    except (OSError, ValueError):
        return False
    ran = done.get("fingerprints", {})
    if tuple(done.get("episodes", ())) != shard.episodes or any(ran.get(s) != f for s, f in fingerprints.items()):
        return False
    if done.get("source", "") != source:  # the source changed under the shard's labels
        return False
    return not (retry_failed and done.get("failed", 0))


def mark_finished(shard: Shard, out: Path, fingerprints: Mapping[str, str], source: str = "") -> None:
    records = read_labels(shard.folder(out) / "labels.jsonl")
    failed = sum(records[i].status == "failed" for i in shard.episodes if i in records)
    dump_json(
        shard.folder(out) / DONE_FILE,
        {"episodes": list(shard.episodes), "fingerprints": dict(fingerprints), "source": source, "failed": failed},
    )


def seed_shards(shards: Sequence[Shard], out: Path) -> None:
    """Before a shard's first run, give it what the run's labels.jsonl already holds for its
    episodes (an earlier local run, or shards of another size), so nothing finished is redone: one
    pass over the run's labels, each record appended to its shard's labels journal."""
    new = {i: shard for shard in shards if not (shard.folder(out) / LABELS_FILE).exists() for i in shard.episodes}
    if not new:
        return
    for shard in {id(s): s for s in new.values()}.values():
        journal_of(shard.folder(out) / LABELS_FILE).unlink(missing_ok=True)  # a seeding cut short: start it again
    for episode, line in episode_lines(out / LABELS_FILE):
        if episode in new:
            journal = journal_of(new[episode].folder(out) / LABELS_FILE)
            journal.parent.mkdir(parents=True, exist_ok=True)
            with journal.open("ab") as f:
                f.write(line)


def merge_labels(shards: Sequence[Shard], out: Path) -> None:
    """The run's labels.jsonl with each shard's records for its episodes put in, in episode order
    (as a local run writes it), written atomically: a streaming merge of the sorted files."""
    mine = {i for shard in shards for i in shard.episodes}

    def tagged(
        lines: Iterator[tuple[int, bytes]], rank: int, keep: set[int] | None
    ) -> Iterator[tuple[int, int, bytes]]:
        return ((episode, rank, line) for episode, line in lines if keep is None or episode in keep)

    sources = [tagged(episode_lines(out / LABELS_FILE), 1, None)]
    for shard in shards:
        labels = shard.folder(out) / LABELS_FILE
        LabelStore(labels).compact()  # a shard whose worker was killed after its last journal line
        sources.append(tagged(episode_lines(labels), 0, set(shard.episodes) & mine))
    with atomic_writer(out / LABELS_FILE, "wb") as f:
        last = None
        for episode, _, line in heapq.merge(*sources):  # a shard's record (rank 0) before the run's
            if episode != last:
                f.write(line)
                last = episode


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
