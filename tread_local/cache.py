"""The request cache: every answer a model gave, by a stable key of what it was asked, in
`<output>/cache.sqlite`. A rerun, or a later run on the same output folder with some settings
changed, never sends a request whose answer is stored.

The key hashes the model's identity (the card's settings and the weights' files, not the
backend: an answer does not depend on which engine computed it), the prompt (text parts, digests
of the pixels of every image and frame, the frames' positions and rates), the JSON schema and the
sampling settings. Changing a prompt template, a few-shot example, a card or the weights changes
the keys of exactly the requests they enter.

The runner's preparation workers compute the keys and look answers up (read-only connections);
the runner's own process stores answers and counts each run's hits and misses. The file is in WAL
mode with synchronous=NORMAL: a committed answer survives the process being killed at any point
(SIGKILL), and commits do not wait for the disk.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console, ConsoleOptions, RenderResult
from rich.table import Table

from tread_local.backends.qwen_inputs import conversation
from tread_local.cards import ModelCard
from tread_local.query import Answer, Image, Message, Request, Video
from tread_local.show import unwrapped

CACHE_FILE = "cache.sqlite"


def model_identity(card: ModelCard) -> dict[str, Any]:
    """What decides a model's answers: the card's settings (minus its name, description, default
    backend and the engine's sizes: tensor parallel, KV cache, media per prompt) and, for local weights, each weight
    and config file's name, size and mtime."""
    # `adapter` only when set, so that the keys of runs without one stay as they were.
    identity: dict[str, Any] = card.model_dump(
        mode="json",
        exclude={"name", "description", "backend", "tensor_parallel", "cpu_kv_cache_gib", "media_per_prompt"}
        | ({"adapter"} if card.adapter is None else set()),
    )
    for field, folder in (("files", Path(card.weights_path())), ("adapter_files", card.adapter_path())):
        if folder is not None and folder.is_dir():
            identity[field] = sorted(
                (p.name, p.stat().st_size, p.stat().st_mtime_ns)
                for p in folder.iterdir()
                if p.suffix in (".json", ".safetensors", ".bin")
            )
    return identity


def _digest(pixels: np.ndarray, memo: dict[int, str]) -> str:
    if id(pixels) not in memo:
        memo[id(pixels)] = f"{hashlib.sha256(np.ascontiguousarray(pixels).data).hexdigest()}:{pixels.shape}"
    return memo[id(pixels)]


def digests_of(messages: Sequence[Message]) -> dict[int, str]:
    """The pixel digests of every image and clip in the messages, by id() of their arrays: a memo
    for `request_key` (e.g. of a stage's prefix, which every request of the stage holds)."""
    memo: dict[int, str] = {}
    for message in messages:
        for part in message.content:
            if isinstance(part, Image):
                _digest(part.pixels, memo)
            elif isinstance(part, Video):
                _digest(part.frames, memo)
    return memo


def request_key(request: Request, identity: dict[str, Any], digests: dict[int, str] | None = None) -> str:
    """A stable sha256 of everything that decides the answer (not the request id). `digests`:
    pixel digests already made, by id() of the array, for requests that share images or clips."""
    chat = conversation(request)  # the messages with image/video placeholders, media in prompt order
    digests = {} if digests is None else digests
    payload = {
        "model": identity,
        "messages": chat.messages,
        "images": [_digest(pixels, digests) for pixels in chat.images],
        "videos": [
            [_digest(v.frames, digests), v.frame_indices, v.fps, v.source_fps, v.total_frames] for v in chat.videos
        ],
        "schema": request.schema,
        "sampling": request.sampling.model_dump(mode="json"),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


@dataclass
class CacheStats:
    path: Path  # the cache file
    entries: int
    resent: int  # answers whose request reached a backend more than once
    runs: list[tuple[str, int, int]]  # (started, hits, misses) per run, oldest first

    @property
    def bytes(self) -> int:  # the file's size now (once the cache is closed: with its write-ahead log merged)
        return self.path.stat().st_size

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """What `tread cache stats` prints (with crop=False: a path stays one line, whatever the terminal's width)."""
        yield unwrapped(
            f"{self.path}: {self.entries} stored answers ({self.resent} sent more than once), {self.bytes} B"
        )
        table = Table("run started", "hits", "misses")
        for started, hits, misses in self.runs:
            table.add_row(started, str(hits), str(misses))
        yield table


class RequestCache:
    """Stored answers in one sqlite file; each answer is committed as soon as it is put.
    `readonly`: a connection that only looks answers up (a preparation worker's)."""

    def __init__(self, path: Path, readonly: bool = False) -> None:
        self.path = path
        if readonly:
            self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)
            self._counts = [0, 0]
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(path, isolation_level=None)  # autocommit: a kill loses nothing stored
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute(
            "CREATE TABLE IF NOT EXISTS answers (key TEXT PRIMARY KEY, text TEXT NOT NULL, prompt_tokens INTEGER, "
            "cached_tokens INTEGER, completion_tokens INTEGER, seconds REAL, stored_at TEXT, sent INTEGER NOT NULL "
            "DEFAULT 1)"
        )
        self._db.execute("CREATE TABLE IF NOT EXISTS runs (started TEXT PRIMARY KEY, hits INTEGER, misses INTEGER)")
        self._run: str | None = None  # this run's row in `runs`, made when its first counts are written
        self._counts = [0, 0]  # this run's hits and misses so far

    def get(self, key: str, request_id: str) -> Answer | None:
        """The stored answer (with seconds 0: it cost no engine time now), or None."""
        row = self._db.execute(
            "SELECT text, prompt_tokens, cached_tokens, completion_tokens FROM answers WHERE key = ?", (key,)
        ).fetchone()
        if row is None:
            return None
        text, prompt, cached, completion = row
        return Answer(request_id, text, prompt, completion, 0.0, cached_tokens=cached)

    def count(self, *, hit: bool) -> None:
        """One request of this run answered from the cache (hit) or sent to the engine (miss). Counted
        here and written with the next answer stored (one commit for both) and at close: a kill loses
        at most the counts since the last answer stored, never an answer."""
        self._counts[0 if hit else 1] += 1

    def put(self, key: str, answer: Answer) -> None:
        if answer.error is not None:  # refusals are not answers: asked again next time
            return
        # `sent` counts how often the request reached a backend: more than 1 means an answer was paid twice.
        with self._db:  # one transaction: the answer and this run's counts
            self._db.execute("BEGIN")
            self._db.execute(
                "INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?, ?, 1) ON CONFLICT(key) DO UPDATE SET text = "
                "excluded.text, prompt_tokens = excluded.prompt_tokens, cached_tokens = excluded.cached_tokens, "
                "completion_tokens = excluded.completion_tokens, seconds = excluded.seconds, stored_at = "
                "excluded.stored_at, sent = sent + 1",
                (
                    key,
                    answer.text,
                    answer.prompt_tokens,
                    answer.cached_tokens,
                    answer.completion_tokens,
                    answer.seconds,
                    datetime.now(UTC).isoformat(timespec="seconds"),
                ),
            )
            self._write_counts()

    def _write_counts(self) -> None:
        if any(self._counts):
            self._run = self._run or datetime.now(UTC).isoformat(timespec="microseconds")
            self._db.execute(
                "INSERT INTO runs VALUES (?, ?, ?) ON CONFLICT(started) DO UPDATE SET hits = excluded.hits, "
                "misses = excluded.misses",
                (self._run, *self._counts),
            )

    def stats(self) -> CacheStats:
        entries, resent = self._db.execute("SELECT COUNT(*), COUNT(*) FILTER (WHERE sent > 1) FROM answers").fetchone()
        runs = self._db.execute("SELECT started, hits, misses FROM runs ORDER BY started").fetchall()
        return CacheStats(self.path, entries, resent, [tuple(r) for r in runs])

    def close(self) -> None:
        if any(self._counts):
            self._write_counts()
        self._db.close()
