"""Finishing a run, once its stages have run (here or in an executor's workers): labels.jsonl
compacted, D_A and D_H exported from it, summary.json written and the run table printed. It never
calls the model. Records are streamed from labels.jsonl: memory does not grow with the episodes."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from rich.console import Console, ConsoleOptions, RenderResult
from rich.table import Table

from tread_local.atomic import dump_json
from tread_local.config import RunConfig
from tread_local.episodes import Episode
from tread_local.export.datasets import ExportResult, export_datasets
from tread_local.labels import LABELS_FILE, STAGES, EpisodeLabels, LabelStore
from tread_local.runner import StageCounts, StagesReport
from tread_local.show import unwrapped
from tread_local.sources import SUMMARY_FILE, selection_record
from tread_local.sources.base import Source


@dataclass
class RunSummary:
    episodes: int = 0
    done: int = 0
    failed: int = 0
    segments: int = 0
    repairs: Counter[str] = field(default_factory=Counter)
    retried: Counter[str] = field(default_factory=Counter)  # episodes asked once more, per stage
    failures: list[tuple[int, str, str]] = field(default_factory=list)  # (episode, stage, error)
    tokens: dict[str, tuple[int, int, int]] = field(
        default_factory=dict
    )  # (prompt, cached, completion) per stage, all runs
    exports: list[ExportResult] = field(default_factory=list)
    export_seconds: float = 0.0
    workers: list[StagesReport] = field(default_factory=list)  # this run, per worker (one for a local run)
    total: StagesReport = field(default_factory=lambda: StagesReport("total"))  # all workers, wall time of the run

    @property
    def cache_hits(self) -> int:  # requests answered from the output folder's request cache, this run
        return self.total.hits

    @property
    def cache_misses(self) -> int:  # requests sent to the engine, this run
        return self.total.misses

    @property
    def load_seconds(self) -> float:  # engine starts, summed over the workers
        return self.total.load_seconds

    def to_dict(self) -> dict[str, object]:
        return {
            "episodes": self.episodes,
            "done": self.done,
            "failed": self.failed,
            "segments": self.segments,
            "repairs": dict(self.repairs),
            "retried": dict(self.retried),
            "failures": [{"episode": e, "stage": s, "error": m} for e, s, m in self.failures],
            "engine_load_seconds": self.load_seconds,
            "cache": {"hits": self.cache_hits, "misses": self.cache_misses},
            "tokens": {k: {"prompt": p, "cached": h, "completion": c} for k, (p, h, c) in self.tokens.items()},
            "exports": [x.to_dict() for x in self.exports],
            "export_seconds": self.export_seconds,
            "throughput": {"workers": [w.to_dict() for w in self.workers], "total": self.total.to_dict()},
        }

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        """What `tread relabel` prints: the run table, then a line per failed episode."""
        yield self._table()
        for ep, stage, err in self.failures:
            yield unwrapped(f"[red]failed[/red] episode {ep} ({stage}): {err}")

    def _table(self) -> Table:
        table = Table(title="tread relabel", show_header=False)
        table.add_row("episodes", f"{self.episodes} ({self.done} done, {self.failed} failed)")
        if self.total.waiting:
            table.add_row(
                "not run",
                f"{self.total.waiting} episodes lack an earlier stage the requested ones need "
                "(decompose before segment, segment before diversify): run it first, or tread relabel",
            )
        if self.total.changed:
            table.add_row(
                "source changed",
                f"{self.total.changed} episodes differ from their labels (instruction, length, fps or frames' files): "
                "relabelled, unchanged requests answered from the request cache",
            )
        table.add_row("segments", str(self.segments))
        table.add_row("repairs", ", ".join(f"{k} {v}" for k, v in sorted(self.repairs.items())) or "none")
        table.add_row("asked again", ", ".join(f"{k} {v}" for k, v in sorted(self.retried.items())) or "none")
        started = [w.load_seconds for w in self.workers if w.load_seconds > 0]
        side_by_side = f" (the slowest of {len(started)} engines, started side by side)" if len(started) > 1 else ""
        table.add_row("engine start", f"{max(started, default=0.0):.1f} s{side_by_side}")
        table.add_row("request cache", f"{self.cache_hits} answered from cache, {self.cache_misses} sent")
        total = self.total
        for name in STAGES:
            c: StageCounts = total.stages[name]
            p, h, o = self.tokens.get(name, (0, 0, 0))
            cached = f" ({h} cached)" if h else ""
            redone = f"redone for {c.redone} episodes whose labels had other settings; " if c.redone else ""
            table.add_row(
                name,
                f"{redone}{c.requests} requests ({c.hits} from cache, {c.sent} sent; answering "
                f"{c.engine_seconds:.1f} s, summed over requests), "
                f"tokens {p} in{cached} / {o} out (all runs)",
            )
        rows = self.workers if len(self.workers) > 1 else []  # one worker: the total says it all
        for w in [*rows, total] if total.episodes else []:
            name = "throughput" if w is total else f"throughput {w.worker}"
            rates = w.to_dict()
            table.add_row(
                name,
                f"{w.episodes} episodes in {w.seconds:.1f} s: {rates['episodes_per_s']:.2f} episodes/s, "
                f"{rates['tokens_per_s']:.0f} tokens/s, engine busy {w.utilisation:.0%} of {w.slots} slots",
            )
        for x in self.exports:
            table.add_row(
                x.name, f"{x.path}: {x.episodes} episodes, {x.frames} frames, {x.size_ratio:.1%} of source size"
            )
        if self.exports:
            table.add_row("export", f"{self.export_seconds:.1f} s")
        return table


def total_of(workers: Sequence[StagesReport], wall: float) -> StagesReport:
    """All workers side by side over the run's wall time: their counts added, their slots summed, the
    engine window from the first request any of them sent to the last answer any got."""
    total = StagesReport("total")
    for w in workers:
        total.add(w)
    total.seconds, total.slots = wall, sum(w.slots for w in workers) or 1
    return total


def finish_run(
    config: RunConfig,
    source: Source,
    episodes: Sequence[Episode],
    workers: Sequence[StagesReport],
    wall: float,
    *,
    export: bool = True,
    console: Console | None = None,
    extra: dict[str, object] | None = None,
) -> RunSummary:
    """Compact the labels, export D_A/D_H for the run's `episodes` (of `source`), write summary.json (with
    `extra`, e.g. the Ray executor's shards) and print the run table. `wall`: the stages' wall time."""
    out = config.output_dir
    store = LabelStore(out / LABELS_FILE)
    store.compact()
    wanted = {ep.index for ep in episodes}

    def records() -> Iterator[EpisodeLabels]:
        return (rec for rec in store.records() if rec.episode_index in wanted)

    summary = RunSummary(workers=list(workers), total=total_of(workers, wall))
    _count(summary, records())
    if export:
        t0 = time.perf_counter()
        summary.exports = export_datasets(config, source, records())
        summary.export_seconds = time.perf_counter() - t0
    # how the run's episodes were chosen (`episodes`, `select`): labels.jsonl may hold others, from earlier runs
    selection = selection_record(config, len(wanted))
    dump_json(out / SUMMARY_FILE, summary.to_dict() | {"selection": selection} | (extra or {}))
    console = console or Console(stderr=True)
    console.print(summary, crop=False)
    return summary


def _count(summary: RunSummary, records: Iterator[EpisodeLabels]) -> None:
    tokens = {name: [0, 0, 0] for name in STAGES}
    for rec in records:
        summary.episodes += 1
        summary.done += rec.status == "done"
        if rec.status == "failed":
            summary.failed += 1
            summary.failures.append((rec.episode_index, rec.failed_stage or "", rec.error or ""))
        summary.segments += len(rec.segments or []) if rec.status == "done" else 0
        summary.repairs.update(r.rule for r in rec.repairs)
        summary.retried.update(rec.retried.keys())
        for name, used in rec.usage.items():
            tokens[name][0] += used.prompt_tokens
            tokens[name][1] += used.cached_tokens
            tokens[name][2] += used.completion_tokens
    summary.tokens = {name: (p, h, c) for name, (p, h, c) in tokens.items()}
