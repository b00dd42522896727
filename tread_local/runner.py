"""Runs the stages over a dataset: batches requests per stage, stores labels after every batch,
skips what a previous run on the same output folder finished, then exports the datasets."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tread_local import __version__
from tread_local.backends.base import Backend, Request, SamplingSettings
from tread_local.backends.registry import create_backend
from tread_local.cache import CACHE_FILE, CachedBackend, RequestCache
from tread_local.cards import ModelCard, load_card
from tread_local.config import RunConfig
from tread_local.episodes import Episode, EpisodeError
from tread_local.export.datasets import ExportResult, export_datasets
from tread_local.labels import STAGES, EpisodeLabels, Provenance, Stage, Usage, dump_json, read_labels, write_labels
from tread_local.lock import output_lock
from tread_local.sources import open_source
from tread_local.stages.base import AnswerRejected, StageContext, StageError, StageRunner
from tread_local.stages.decompose import DecomposeStage
from tread_local.stages.diversify import DiversifyStage
from tread_local.stages.segment import SegmentStage

STAGE_CLASSES: dict[Stage, type[StageRunner]] = {
    "decompose": DecomposeStage,
    "segment": SegmentStage,
    "diversify": DiversifyStage,
}


@dataclass
class Throughput:
    """What one worker (this process, or one Ray actor) did this run, its engine's start excluded."""

    worker: str
    episodes: int = 0  # episodes it had work for (some requested stage unfinished)
    seconds: float = 0.0  # wall time spent on them
    tokens: int = 0  # prompt + completion tokens its engine produced answers for (cache hits excluded)
    busy_seconds: float = 0.0  # of `seconds`, the time spent waiting for the backend's answers
    slots: int = 1  # workers whose time `seconds` covers (the total: all of them, side by side)

    def to_dict(self) -> dict[str, object]:
        per_s = (lambda n: n / self.seconds) if self.seconds > 0 else (lambda n: 0.0)
        return {"worker": self.worker, "episodes": self.episodes, "seconds": self.seconds, "tokens": self.tokens,
                "busy_seconds": self.busy_seconds, "episodes_per_s": per_s(self.episodes), "tokens_per_s": per_s(self.tokens),
                "utilisation": self.utilisation}

    @property
    def utilisation(self) -> float:
        """Share of the workers' time spent answering (the engine busy, or requests in flight), not
        reading data, building prompts, repairing or writing: low values mean the engine waits."""
        return min(self.busy_seconds / (self.seconds * self.slots), 1.0) if self.seconds > 0 else 0.0


@dataclass
class WorkersReport:
    """What an executor's workers did this run (the Ray executor's actors), reported by the pass that
    merges their outputs instead of its own numbers (it asks nothing)."""

    workers: list[Throughput]
    total: Throughput  # all workers, wall time of their run
    load_seconds: float  # engine starts, summed over the workers
    cache_hits: int
    cache_misses: int


@dataclass
class RunSummary:
    episodes: int = 0
    done: int = 0
    failed: int = 0
    segments: int = 0
    repairs: Counter[str] = field(default_factory=Counter)
    retried: Counter[str] = field(default_factory=Counter)  # episodes asked once more, per stage
    failures: list[tuple[int, str, str]] = field(default_factory=list)  # (episode, stage, error)
    backend_load_seconds: float = 0.0  # starting the engine (model, processor, grammar), this run
    cache_hits: int = 0  # requests answered from the output folder's request cache, this run
    cache_misses: int = 0  # requests sent to the backend, this run
    stage_seconds: dict[str, float] = field(default_factory=dict)  # wall time this run, per stage, load excluded
    vlm_seconds: dict[str, float] = field(default_factory=dict)  # backend time this run, per stage
    tokens: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # (prompt, cached, completion), all runs
    exports: list[ExportResult] = field(default_factory=list)
    workers: list[Throughput] = field(default_factory=list)  # per worker, this run
    total: Throughput = field(default_factory=lambda: Throughput("total"))  # all workers, wall time of the run

    def to_dict(self) -> dict[str, object]:
        return {
            "episodes": self.episodes,
            "done": self.done,
            "failed": self.failed,
            "segments": self.segments,
            "repairs": dict(self.repairs),
            "retried": dict(self.retried),
            "failures": [{"episode": e, "stage": s, "error": m} for e, s, m in self.failures],
            "backend_load_seconds": self.backend_load_seconds,
            "cache": {"hits": self.cache_hits, "misses": self.cache_misses},
            "stage_seconds": self.stage_seconds,
            "vlm_seconds": self.vlm_seconds,
            "tokens": {k: {"prompt": p, "cached": h, "completion": c} for k, (p, h, c) in self.tokens.items()},
            "exports": [x.to_dict() for x in self.exports],
            "throughput": {"workers": [w.to_dict() for w in self.workers], "total": self.total.to_dict()},
        }


def effective_card(config: RunConfig) -> ModelCard:
    card = load_card(config.model.card)
    update = {key: value for key, value in (("weights", config.model.weights), ("adapter", config.model.adapter)) if value}
    return card.model_copy(update=update) if update else card


def effective_sampling(card: ModelCard, config: RunConfig) -> SamplingSettings:
    overrides = config.sampling.model_dump(exclude_none=True)
    return card.sampling.model_copy(update=overrides)


def load_episodes(config: RunConfig) -> list[Episode]:
    episodes = open_source(config.dataset, config.camera)  # LeRobot v3.0 or LIBERO HDF5
    if config.episodes is not None:
        by_index = {ep.index: ep for ep in episodes}
        missing = [i for i in config.episodes if i not in by_index]
        if missing:
            raise EpisodeError(f"{config.dataset}: episodes {missing} not in the dataset (field 'episodes')")
        episodes = [by_index[i] for i in config.episodes]
    return episodes


def _chunks(items: Sequence[Episode], n: int) -> Iterator[Sequence[Episode]]:
    for i in range(0, len(items), n):
        yield items[i : i + n]


class Runner:
    def __init__(self, config: RunConfig, console: Console | None = None, backend: Backend | None = None) -> None:
        self.config = config
        self.console = console or Console(stderr=True)
        self.card = effective_card(config)
        self.backend_name = config.backend.name or self.card.backend
        self._backend = backend
        self._load_seconds = 0.0
        self.out = config.output_dir
        self.labels_path = self.out / "labels.jsonl"
        self._cache: RequestCache | None = None
        # Set by an executor that ran the stages elsewhere (Ray): its workers' throughput, engine
        # starts and cache use, reported (table and summary.json) instead of this process's own.
        self.elsewhere: WorkersReport | None = None

    @property
    def backend(self) -> Backend:
        if self._backend is None:  # started only when a stage has work, so resumes that are done cost nothing
            t0 = time.perf_counter()
            self._backend = create_backend(self.backend_name, self.card, self.config.backend.options)
            self._load_seconds = time.perf_counter() - t0
        return self._backend

    def close(self) -> None:
        if self._backend is not None:
            self._backend.close()
        if self._cache is not None:
            self._cache.close()

    def run(self, stages: Sequence[Stage] = STAGES, export: bool = True, retry_failed: bool = False, lock: bool = True) -> RunSummary:
        """Run the stages, holding the output folder's lock (a second run on it is refused);
        `lock=False` when the caller holds it already (the Ray executor's merge pass)."""
        if not lock:
            return self._run(stages, export, retry_failed)
        with output_lock(self.out):
            return self._run(stages, export, retry_failed)

    def _run(self, stages: Sequence[Stage], export: bool, retry_failed: bool) -> RunSummary:
        episodes = load_episodes(self.config)
        camera = self.config.camera or episodes[0].cameras[0] if episodes else ""
        ctx = StageContext(self.config, self.card, camera, effective_sampling(self.card, self.config))
        records = read_labels(self.labels_path)
        for ep in episodes:
            rec = records.get(ep.index)
            if rec is None or (retry_failed and rec.status == "failed"):
                records[ep.index] = EpisodeLabels(episode_index=ep.index, instruction=ep.instruction, fps=ep.fps, length=ep.length)
        self.out.mkdir(parents=True, exist_ok=True)
        if self._cache is None:
            self._cache = RequestCache(self.out / CACHE_FILE)
        # The backend starts only if some request has no stored answer.
        answerer = CachedBackend(lambda: self.backend, self._cache, self.card)
        hits, misses = self._cache.hits, self._cache.misses
        summary = RunSummary()
        worked = sum(records[ep.index].status == "pending" and not all(records[ep.index].finished(s) for s in stages) for ep in episodes)
        for name in stages:
            stage = STAGE_CLASSES[name](ctx)
            t0, loaded_before = time.perf_counter(), self._load_seconds
            summary.vlm_seconds[name] = self._run_stage(stage, episodes, records, answerer)
            summary.stage_seconds[name] = time.perf_counter() - t0 - (self._load_seconds - loaded_before)
        if self.elsewhere is None:
            mine = Throughput("local", worked, sum(summary.stage_seconds.values()), answerer.sent_tokens, sum(summary.vlm_seconds.values()))
            summary.workers, summary.total, summary.backend_load_seconds = [mine], replace(mine, worker="total"), self._load_seconds
            summary.cache_hits, summary.cache_misses = self._cache.hits - hits, self._cache.misses - misses
        else:
            e = self.elsewhere
            summary.workers, summary.total, summary.backend_load_seconds = e.workers, e.total, e.load_seconds
            summary.cache_hits, summary.cache_misses = e.cache_hits, e.cache_misses
        for rec in records.values():
            if rec.status == "pending" and all(rec.finished(s) for s in STAGES):
                rec.status = "done"
        write_labels(self.labels_path, records)
        if export:
            summary.exports = export_datasets(self.config, [records[ep.index] for ep in episodes])
        self._summarise(summary, [records[ep.index] for ep in episodes])
        dump_json(self.out / "summary.json", summary.to_dict())
        return summary

    def _run_stage(self, stage: StageRunner, episodes: list[Episode], records: dict[int, EpisodeLabels], answerer: Backend) -> float:
        todo = [
            ep
            for ep in episodes
            if records[ep.index].status == "pending" and not records[ep.index].finished(stage.name) and stage.ready(records[ep.index])
        ]
        vlm_seconds = 0.0
        columns = (TextColumn(f"[bold]{stage.name:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=self.console, transient=False) as progress:
            bar = progress.add_task(stage.name, total=len(todo))
            for batch in _chunks(todo, self.config.batch_size):
                planned: list[tuple[Episode, list[Request]]] = []
                for ep in batch:
                    try:
                        planned.append((ep, stage.requests(ep, records[ep.index])))
                    except (EpisodeError, OSError) as e:
                        records[ep.index].fail(stage.name, str(e))
                rejected, seconds = self._answer(stage, planned, records, answerer)
                if rejected:  # asked once more, sampled with another seed; a second rejection fails the episode
                    for ep, _, why in rejected:
                        records[ep.index].retried[stage.name] = why
                    again, more = self._answer(stage, [(ep, [self._retry(r) for r in reqs]) for ep, reqs, _ in rejected], records, answerer)
                    seconds += more
                    for ep, reqs, why in again:
                        records[ep.index].fail(stage.name, f"{why} (rejected again when asked once more with seed {reqs[0].sampling.seed})")
                vlm_seconds += seconds
                write_labels(self.labels_path, records)
                progress.advance(bar, len(batch))
        return vlm_seconds

    def _answer(
        self, stage: StageRunner, planned: list[tuple[Episode, list[Request]]], records: dict[int, EpisodeLabels], answerer: Backend
    ) -> tuple[list[tuple[Episode, list[Request], str]], float]:
        """Send the planned requests as one batch and store each episode's labels; returns the
        episodes whose answers a rule rejected (with their requests and why), and the VLM seconds."""
        answers = answerer.generate([r for _, reqs in planned for r in reqs]) if planned else []
        rejected = []
        position = 0
        for ep, reqs in planned:
            rec, mine = records[ep.index], answers[position : position + len(reqs)]
            position += len(reqs)
            refused = next((a for a in mine if a.error), None)
            if refused:
                rec.fail(stage.name, f"{ep.source}: episode {ep.index}: request {refused.request_id}: {refused.error}")
                continue
            try:
                stage.apply(ep, rec, mine)
            except AnswerRejected as e:
                rejected.append((ep, reqs, str(e)))
                continue
            except (StageError, EpisodeError) as e:
                rec.fail(stage.name, str(e))
                continue
            rec.usage[stage.name] = Usage(
                requests=len(reqs),
                prompt_tokens=sum(a.prompt_tokens for a in mine),
                cached_tokens=sum(a.cached_tokens for a in mine),
                completion_tokens=sum(a.completion_tokens for a in mine),
            )
            rec.provenance[stage.name] = self._provenance(stage, reqs[0].sampling)
        return rejected, sum(a.seconds for a in answers)

    def _retry(self, request: Request) -> Request:
        """The request asked once more: seed + 1, sampled at least at the retry temperature."""
        sampling = request.sampling.model_copy(
            update={"seed": request.sampling.seed + 1, "temperature": max(request.sampling.temperature, self.config.retry.temperature)}
        )
        return replace(request, id=f"{request.id}/retry", sampling=sampling)

    def _provenance(self, stage: StageRunner, sampling: SamplingSettings) -> Provenance:
        return Provenance(
            card=self.card.name,
            weights=self.card.weights_path(),
            adapter=None if self.card.adapter is None else str(self.card.adapter_path()),
            backend=self.backend_name,
            prompt_sha256=stage.prompt_sha256,
            sampling=sampling,
            tread_version=__version__,
        )

    def _summarise(self, summary: RunSummary, records: list[EpisodeLabels]) -> None:
        summary.episodes = len(records)
        for rec in records:
            summary.done += rec.status == "done"
            if rec.status == "failed":
                summary.failed += 1
                summary.failures.append((rec.episode_index, rec.failed_stage or "", rec.error or ""))
            summary.segments += len(rec.segments or []) if rec.status == "done" else 0
            summary.repairs.update(r.rule for r in rec.repairs)
            summary.retried.update(rec.retried.keys())
        for name in STAGES:
            used = [r.usage[name] for r in records if name in r.usage]
            summary.tokens[name] = (
                sum(u.prompt_tokens for u in used),
                sum(u.cached_tokens for u in used),
                sum(u.completion_tokens for u in used),
            )
        self.console.print(summary_table(summary))
        for ep, stage, err in summary.failures:
            self.console.print(f"[red]failed[/red] episode {ep} ({stage}): {err}")


def summary_table(summary: RunSummary) -> Table:
    table = Table(title="tread relabel", show_header=False)
    table.add_row("episodes", f"{summary.episodes} ({summary.done} done, {summary.failed} failed)")
    table.add_row("segments", str(summary.segments))
    table.add_row("repairs", ", ".join(f"{k} {v}" for k, v in sorted(summary.repairs.items())) or "none")
    table.add_row("asked again", ", ".join(f"{k} {v}" for k, v in sorted(summary.retried.items())) or "none")
    table.add_row("backend start", f"{summary.backend_load_seconds:.1f} s")
    table.add_row("request cache", f"{summary.cache_hits} answered from cache, {summary.cache_misses} sent")
    for name, secs in summary.stage_seconds.items():
        p, h, c = summary.tokens.get(name, (0, 0, 0))
        cached = f" ({h} cached)" if h else ""
        table.add_row(name, f"{secs:.1f} s (VLM {summary.vlm_seconds.get(name, 0):.1f} s), tokens {p} in{cached} / {c} out")
    for w in [*summary.workers, summary.total] if summary.total.episodes else []:
        rates = w.to_dict()
        table.add_row(f"throughput {w.worker}", f"{w.episodes} episodes in {w.seconds:.1f} s: {rates['episodes_per_s']:.2f} episodes/s, "
                      f"{rates['tokens_per_s']:.0f} tokens/s, engine busy {w.utilisation:.0%}")
    for x in summary.exports:
        table.add_row(x.name, f"{x.path}: {x.episodes} episodes, {x.frames} frames, {x.size_ratio:.1%} of source size")
    return table

