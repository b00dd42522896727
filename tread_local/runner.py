"""Runs the stages over a run's episodes, streaming, in one function (`run_stages`) that every
executor calls: the local one in its process, the Ray one in each actor on its shard.

Episodes flow through the stages independently. Worker processes prepare requests (decode frames,
encode, hash, look the answer up in the request cache: tread_local/prepare.py) while the engine
answers earlier ones; the runner keeps up to `in_flight` requests at the engine and about as many
prepared behind them, whatever episode or stage they belong to, so the engine never waits for the
CPU work unless the CPUs are slower than it. When all answers of an episode's stage are in, the
stage's rules apply them in this process, the episode's record is appended to the labels journal,
and its next stage is prepared at once (episodes in progress go before new ones, which bounds how
many are open: memory does not grow with the dataset). Every fresh answer is stored in the request
cache as it arrives, so a kill loses only what is in flight. Labels depend only on the answers, so
the order answers arrive in changes nothing written.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import os
import queue
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from tread_local import __version__
from tread_local.backends.base import BackendError
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.config import RunConfig
from tread_local.engine import Engine, EngineSpec
from tread_local.episodes import Episode, EpisodeError
from tread_local.labels import (
    LABELS_FILE,
    STAGES,
    EpisodeLabels,
    LabelStore,
    Provenance,
    Stage,
    Usage,
)
from tread_local.prepare import Item, Prepared, Setup, Task, prepare, start
from tread_local.query import Answer, SamplingSettings
from tread_local.sources import run_camera
from tread_local.sources.base import Source
from tread_local.stages import make_stages, run_settings
from tread_local.stages.base import (
    AnswerRejected,
    StageContext,
    StageError,
    StageRunner,
)


@dataclass
class StageCounts:
    requests: int = 0  # asked this run: answered from the cache or sent
    hits: int = 0  # of which answered from the request cache
    sent: int = 0  # of which sent to the engine
    engine_seconds: float = 0.0  # engine time of the fresh answers (Answer.seconds)
    redone: int = 0  # episodes that had finished the stage with other settings (it ran again)


@dataclass
class StagesReport:
    """What one `run_stages` call did (under Ray: one per shard, summed per worker)."""

    worker: str
    episodes: int = 0  # episodes it had work for (some requested stage unfinished)
    # Episodes a requested stage could not run for: an earlier stage it needs has not (stage 1 before
    # stage 2, stage 2 before stage 3), and was not requested.
    waiting: int = 0
    # episodes whose labels describe another episode (instruction, length, fps or the frames' files differ): redone
    changed: int = 0
    seconds: float = 0.0  # wall time of the streaming, the engine's start excluded
    load_seconds: float = 0.0  # the engine's start, when this call started it
    slots: int = 1  # engine slots the utilisation is over: min(in_flight, the backend's capacity)
    # When the engine had work: the first request sent and the last answer back (time.time(), so
    # that workers on other machines compare), the window its utilisation is measured over.
    busy_from: float | None = None
    busy_to: float | None = None
    tokens: int = 0  # prompt + completion tokens of the fresh answers
    stages: dict[str, StageCounts] = field(default_factory=lambda: {s: StageCounts() for s in STAGES})

    @property
    def engine_seconds(self) -> float:
        return sum(c.engine_seconds for c in self.stages.values())

    @property
    def hits(self) -> int:
        return sum(c.hits for c in self.stages.values())

    @property
    def misses(self) -> int:
        return sum(c.sent for c in self.stages.values())

    @property
    def engine_window(self) -> float:
        """Seconds from the first request sent to the last answer back."""
        return self.busy_to - self.busy_from if self.busy_from is not None and self.busy_to is not None else 0.0

    @property
    def utilisation(self) -> float:
        """The share of the engine's slots its answers kept busy from its first request to its last
        answer: near 1, the engine never waited for the pipeline; low, it starved."""
        window = self.engine_window
        return min(self.engine_seconds / (self.slots * window), 1.0) if window > 0 else 0.0

    def add(self, other: StagesReport) -> None:
        """Another call's counts added to these (one worker's shards)."""
        self.episodes += other.episodes
        self.waiting += other.waiting
        self.changed += other.changed
        self.seconds += other.seconds
        self.load_seconds += other.load_seconds
        self.tokens += other.tokens
        self.slots = max(self.slots, other.slots)
        self.busy_from = min((t for t in (self.busy_from, other.busy_from) if t is not None), default=None)
        self.busy_to = max((t for t in (self.busy_to, other.busy_to) if t is not None), default=None)
        for name, c in other.stages.items():
            mine = self.stages[name]
            mine.requests, mine.hits, mine.sent = mine.requests + c.requests, mine.hits + c.hits, mine.sent + c.sent
            mine.redone += c.redone
            mine.engine_seconds += c.engine_seconds

    def to_dict(self) -> dict[str, object]:
        def per_s(n: float) -> float:
            return n / self.seconds if self.seconds > 0 else 0.0

        return {
            "worker": self.worker,
            "episodes": self.episodes,
            "waiting": self.waiting,
            "changed": self.changed,
            "seconds": self.seconds,
            "load_seconds": self.load_seconds,
            "episodes_per_s": per_s(self.episodes),
            "tokens": self.tokens,
            "tokens_per_s": per_s(self.tokens),
            "slots": self.slots,
            "engine_seconds": self.engine_seconds,
            "engine_window": self.engine_window,
            "utilisation": self.utilisation,
            "stages": {name: vars(c) for name, c in self.stages.items()},
        }


def default_prepare_workers() -> int:
    """One preparation process per CPU core this process may run on."""
    return len(os.sched_getaffinity(0))


def run_fingerprints(
    config: RunConfig, spec: EngineSpec, episodes: Sequence[Episode], stages: Sequence[Stage]
) -> dict[Stage, str]:
    """The fingerprint of each stage's settings in a run of `config` (StageSettings)."""
    ctx = StageContext(config, spec.card, run_camera(config, episodes), spec.sampling)
    return {name: s.fingerprint for name, s in run_settings(ctx, stages, spec.identity()).items()}


@dataclass(frozen=True)
class Described:
    """What an episode's labels describe of it, compared by a rerun: labels of another episode at its index (the
    source changed since they were made) are redone."""

    instruction: str
    fps: float
    length: int
    frames: str  # the camera's Episode.frames_identity; "": unknown

    @classmethod
    def of_episode(cls, episode: Episode, camera: str) -> Described:
        try:
            frames = episode.frames_identity(camera)
        except EpisodeError:  # files missing or unreadable: unknown here, and the episode's first stage fails it
            frames = ""
        return cls(episode.instruction, episode.fps, episode.length, frames)

    @classmethod
    def of_labels(cls, record: EpisodeLabels, camera: str) -> Described:
        return cls(record.instruction, record.fps, record.length, record.frames_identity.get(camera, ""))

    def differs(self, now: Described) -> bool:
        """Whether labels describing `self` are of another episode than `now`. Unknown frames in the labels (written
        before tread recorded them, or made with another camera) count as unchanged; known ones that cannot be
        read now (a video gone) as changed, so the episode is redone and fails naming the file."""
        return (self.instruction, self.fps, self.length) != (now.instruction, now.fps, now.length) or (
            self.frames != "" and self.frames != now.frames
        )


def _forkserver() -> multiprocessing.context.BaseContext:
    """The context of the preparation workers: forked from a clean forkserver (never from this
    process, whose engine threads a fork would copy mid-flight) that has imported what they run.
    The server is started here, in the background, if it is not running yet: its imports (about a
    second) overlap the runner's own start instead of delaying the first request."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["tread_local.prepare"])
    multiprocessing.forkserver.ensure_running()
    return context


def _preparation_pool(workers: int, setup: Setup, context: multiprocessing.context.BaseContext | None) -> Executor:
    """`workers` processes of `context`, each started once with the setup; 0: one thread here."""
    if workers == 0:
        return ThreadPoolExecutor(1, thread_name_prefix="prepare", initializer=start, initargs=(setup,))
    return ProcessPoolExecutor(workers, mp_context=context, initializer=start, initargs=(setup,))


@dataclass
class _Open:
    """An episode being worked on: its record and the stage whose answers are awaited."""

    episode: Episode
    record: EpisodeLabels
    stage: int  # position in the run's stages
    retry: bool = False  # this stage's answers are the second asking
    rejected: str = ""  # why the first answers were rejected
    prepared: Prepared | None = None
    answers: dict[int, Answer] = field(default_factory=dict)  # item position -> answer


def run_stages(
    config: RunConfig,
    source: Source,
    episodes: Sequence[Episode],
    stages: Sequence[Stage] = STAGES,
    *,
    engine: Engine,
    out: Path,
    run_out: Path | None = None,
    prepare_workers: int | None = None,
    retry_failed: bool = False,
    console: Console | None = None,
    worker: str = "local",
) -> StagesReport:
    """Run the stages over `episodes` (of `source`, the run's selection) into `out` (labels journal,
    request cache); the caller holds the folder's lock and finishes the run (tread_local/finish.py).
    `run_out`: the run's output folder, where the source's D lies, when it is not `out` (a Ray
    shard's). `prepare_workers`: preparation processes when the config leaves them to the executor
    (None there and here: one per CPU core)."""
    out.mkdir(parents=True, exist_ok=True)
    store = LabelStore(out / LABELS_FILE).open()
    cache = RequestCache(out / CACHE_FILE)
    try:
        return _Scheduler(
            config,
            source,
            list(episodes),
            run_out or out,
            tuple(stages),
            engine,
            prepare_workers if config.prepare_workers is None else config.prepare_workers,
            store,
            cache,
            retry_failed,
            console or Console(stderr=True),
            worker,
        ).run()
    finally:
        store.close()
        cache.close()


class _Scheduler:
    def __init__(
        self,
        config: RunConfig,
        source: Source,
        episodes: list[Episode],
        run_out: Path,
        stages: tuple[Stage, ...],
        engine: Engine,
        workers: int | None,
        store: LabelStore,
        cache: RequestCache,
        retry_failed: bool,
        console: Console,
        worker: str,
    ) -> None:
        self.config, self.stages, self.engine, self.store, self.cache = config, stages, engine, store, cache
        self.retry_failed, self.console = retry_failed, console
        self.spec = engine.spec
        self.workers = default_prepare_workers() if workers is None else workers
        self.context = _forkserver() if self.workers else None
        self.episodes = episodes
        camera = run_camera(config, self.episodes)
        identity = self.spec.identity()
        self.setup = Setup(
            config,
            source,
            run_out,
            stages,
            camera,
            self.spec.card,
            self.spec.sampling,
            identity,
            cache.path,
            self.spec.backend,
            dict(os.environ),
            os.getpid(),
        )
        ctx = StageContext(config, self.spec.card, camera, self.spec.sampling)
        self.settings = run_settings(ctx, stages, identity)
        self.runners: dict[Stage, StageRunner] = make_stages(ctx, stages)
        self.report = StagesReport(worker)
        self.events: queue.SimpleQueue[tuple[str, object, Future]] = queue.SimpleQueue()  # completions, from any thread
        self.pool: Executor | None = None
        self.preparing = 0  # tasks handed to the pool, not yet handled
        self.continuing: deque[_Open] = deque()  # open episodes whose next stage (or retry) is to be prepared
        self.sendable: deque[tuple[_Open, int, Item]] = deque()  # prepared requests waiting for an engine slot
        self.waiting: dict[str, list[tuple[_Open, int]]] = {}  # key of a request at the engine -> who waits for it
        self.failure: BaseException | None = None  # the engine's: stop sending, drain, raise
        self.done = 0  # episodes with nothing more to do in this run

    # ---- the loop --------------------------------------------------------------------------

    def run(self) -> StagesReport:
        started, loaded = time.perf_counter(), self.engine.load_seconds
        todo = self._new_episodes()
        columns = (
            TextColumn("[bold]relabel"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[state]}"),
            TimeElapsedColumn(),
        )
        try:
            with Progress(*columns, console=self.console, transient=False) as progress:
                bar = progress.add_task("relabel", total=len(self.episodes), state="")
                while True:
                    self._admit(todo)
                    self._send()
                    if not self._busy():
                        break
                    self._handle(self._next_event())
                    while True:  # everything else that completed meanwhile
                        try:
                            self._handle(self.events.get_nowait())
                        except queue.Empty:
                            break
                    progress.update(bar, completed=self.done, state=self._state())
                progress.update(bar, completed=self.done, state=self._state())
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True, cancel_futures=True)
        if self.failure is not None:
            raise self.failure
        self.report.load_seconds = self.engine.load_seconds - loaded
        self.report.seconds = max(time.perf_counter() - started - self.report.load_seconds, 0.0)
        return self.report

    def _busy(self) -> bool:
        """Whether anything is left to wait for (after a failure: only what is under way)."""
        return bool(self.preparing or self.waiting or (self.failure is None and (self.sendable or self.continuing)))

    def _next_event(self) -> tuple[str, object, Future]:
        while True:
            try:
                return self.events.get(timeout=0.5)  # a timeout keeps Ctrl-C responsive
            except queue.Empty:
                continue

    def _state(self) -> str:
        counts = self.report.stages.values()
        return (
            f"{len(self.waiting)} at the engine, {sum(c.hits for c in counts)} from cache, "
            f"{sum(c.sent for c in counts)} sent"
        )

    def _new_episodes(self) -> Iterator[_Open]:
        """The run's episodes that have work, opened in order; the others are counted done."""
        camera = self.setup.camera
        for episode in self.episodes:
            record = self.store.get(episode.index)
            now = Described.of_episode(episode, camera)
            # Labels of another episode at this index (the source changed since they were made): redone whole,
            # the requests that did not change answered from the request cache.
            stale = record is not None and Described.of_labels(record, camera).differs(now)
            self.report.changed += stale
            fresh = record is None or stale or (self.retry_failed and record.status == "failed")
            if fresh:
                record = EpisodeLabels(
                    episode_index=episode.index, instruction=episode.instruction, fps=episode.fps, length=episode.length
                )
            assert record is not None
            # Unknown until now (labels written before tread recorded it, or with another camera): what is there now.
            recorded = bool(now.frames) and record.frames_identity != {camera: now.frames}
            if recorded:
                record.frames_identity = {camera: now.frames}
            changed = not fresh and self._reopen_changed(record)
            stage = self._next_stage(record, 0)
            if stage is None:
                if fresh or changed or recorded:
                    self.store.append(record)  # in the labels, even with no stage to run yet
                if record.status == "pending" and not all(record.finished(s) for s in self.stages):
                    self.report.waiting += 1
                self.done += 1
                continue
            self.report.episodes += 1
            yield _Open(episode, record, stage)

    def _reopen_changed(self, record: EpisodeLabels) -> bool:
        """Reopen the episode at the first requested stage it finished with other settings (another
        fingerprint): that stage and the ones after it run again, their unchanged requests answered
        from the request cache. Stages not requested are left as they are."""
        for name in self.stages:
            done = record.provenance.get(name)
            if done is not None and done.fingerprint != self.settings[name].fingerprint:
                record.reopen(name)
                self.report.stages[name].redone += 1
                return True
        return False

    def _next_stage(self, record: EpisodeLabels, first: int) -> int | None:
        """The position of the first requested stage from `first` on that the episode still needs and can run."""
        for i in range(first, len(self.stages)):
            name = self.stages[i]
            if record.status == "pending" and not record.finished(name) and self.runners[name].ready(record):
                return i
        return None

    def _admit(self, todo: Iterator[_Open]) -> None:
        """Hand the pool tasks while it and the queue of prepared requests have room: episodes in
        progress first, then new ones."""
        limit = 2 * max(self.workers, 1)  # tasks queued at the pool: every worker has the next one
        while (
            self.failure is None
            and self.preparing < limit
            and len(self.sendable) + self.preparing < self.config.in_flight
        ):
            if self.continuing:
                ep = self.continuing.popleft()
            else:
                ep = next(todo, None)
                if ep is None:
                    return
            if self.pool is None:
                self.pool = _preparation_pool(self.workers, self.setup, self.context)
            task = Task(ep.episode.index, self.stages[ep.stage], ep.record, ep.retry)
            future = self.pool.submit(prepare, task)
            self.preparing += 1
            future.add_done_callback(lambda f, ep=ep: self.events.put(("prepared", ep, f)))

    def _send(self) -> None:
        while self.failure is None and self.sendable and len(self.waiting) < self.config.in_flight:
            ep, position, item = self.sendable.popleft()
            if item.key in self.waiting:  # the same request (another episode's) is at the engine: one answer for both
                self.waiting[item.key].append((ep, position))
                continue
            stored = self.cache.get(item.key, item.request_id)  # answered since it was prepared, for another episode
            if stored is not None:
                self._hit(ep, position, stored)
                continue
            stage = self.stages[ep.stage]
            request = replace(item.request, prefix=self.runners[stage].prefix)  # type: ignore[arg-type]
            try:
                backend = self.engine.backend  # started here, at the first request that needs it
                future = backend.submit(request)
            except BackendError as e:  # it cannot start, or stopped: as if this request had failed
                self._stop(e)
                return
            self.report.slots = min(self.config.in_flight, backend.capacity or self.config.in_flight)
            if self.report.busy_from is None:
                self.report.busy_from = time.time()
            self.waiting[item.key] = [(ep, position)]
            self.cache.count(hit=False)
            counts = self.report.stages[stage]
            counts.requests, counts.sent = counts.requests + 1, counts.sent + 1
            future.add_done_callback(lambda f, key=item.key: self.events.put(("answered", key, f)))

    # ---- events ----------------------------------------------------------------------------

    def _handle(self, event: tuple[str, object, Future]) -> None:
        kind, ref, future = event
        if kind == "prepared":
            self.preparing -= 1
            if future.cancelled():
                return
            self._prepared(ref, future.result())  # type: ignore[arg-type]  # a bug in preparation raises here
        else:
            self._answered(ref, future)  # type: ignore[arg-type]

    def _prepared(self, ep: _Open, prepared: Prepared) -> None:
        if prepared.error is not None:
            self._fail(ep, prepared.error)
            return
        ep.prepared, ep.answers = prepared, {}
        if not prepared.items:
            self._apply(ep)
        for position, item in enumerate(prepared.items):
            if item.answer is not None:
                self._hit(ep, position, item.answer)
            elif self.failure is None:
                self.sendable.append((ep, position, item))

    def _hit(self, ep: _Open, position: int, answer: Answer) -> None:
        """An answer from the request cache."""
        self.cache.count(hit=True)
        counts = self.report.stages[self.stages[ep.stage]]
        counts.requests, counts.hits = counts.requests + 1, counts.hits + 1
        self._take(ep, position, answer)

    def _take(self, ep: _Open, position: int, answer: Answer) -> None:
        """One answer of the episode's stage; the last one applies the stage."""
        ep.answers[position] = answer
        if len(ep.answers) == len(ep.prepared.items):  # type: ignore[union-attr]
            self._apply(ep)

    def _answered(self, key: str, future: Future) -> None:
        waiters = self.waiting.pop(key, None)
        if waiters is None or future.cancelled():  # None: given up after a failure
            return
        error = future.exception()
        if error is not None:
            if self.failure is None:
                self._stop(error)
            return
        answer: Answer = future.result()
        self.report.busy_to = time.time()
        self.cache.put(key, answer)  # a refusal is not stored: asked again next time
        self.report.tokens += answer.prompt_tokens + answer.completion_tokens
        for ep, position in waiters:
            self.report.stages[self.stages[ep.stage]].engine_seconds += answer.seconds / len(waiters)
            own_id = ep.prepared.items[position].request_id  # type: ignore[union-attr]
            self._take(ep, position, answer if answer.request_id == own_id else replace(answer, request_id=own_id))

    def _stop(self, error: BaseException) -> None:
        """The engine stopped answering: nothing more is sent; what is at the engine is awaited
        (its answers are stored and applied), then `run` raises the error."""
        self.failure = error
        self.sendable.clear()
        self.continuing.clear()
        if not isinstance(error, BackendError):  # a bug, not the engine: do not wait for the rest
            self.waiting.clear()

    # ---- applying a stage's answers --------------------------------------------------------

    def _apply(self, ep: _Open) -> None:
        assert ep.prepared is not None
        name = self.stages[ep.stage]
        stage, record, episode = self.runners[name], ep.record, ep.episode
        answers = [ep.answers[i] for i in range(len(ep.prepared.items))]
        refused = next((a for a in answers if a.error), None)
        if refused is not None:
            self._fail(ep, f"{episode.source}: episode {episode.index}: request {refused.request_id}: {refused.error}")
            return
        try:
            stage.apply(episode, record, answers)
        except AnswerRejected as e:
            if not ep.retry:  # asked once more, sampled with another seed; a second rejection fails the episode
                record.retried[name] = str(e)
                ep.retry, ep.rejected = True, str(e)
                self.continuing.append(ep)
                return
            self._fail(ep, f"{e} (rejected again when asked once more with seed {ep.prepared.sampling.seed})")
            return
        except (StageError, EpisodeError) as e:
            self._fail(ep, str(e))
            return
        record.usage[name] = Usage(
            requests=len(answers),
            prompt_tokens=sum(a.prompt_tokens for a in answers),
            cached_tokens=sum(a.cached_tokens for a in answers),
            completion_tokens=sum(a.completion_tokens for a in answers),
        )
        record.provenance[name] = self._provenance(name, ep.prepared.sampling)
        if all(record.finished(s) for s in STAGES):
            record.status = "done"
        self.store.append(record)
        following = self._next_stage(record, ep.stage + 1)
        if following is None or self.failure is not None:
            self.done += 1
            return
        ep.stage, ep.retry, ep.rejected, ep.prepared, ep.answers = following, False, "", None, {}
        self.continuing.append(ep)

    def _fail(self, ep: _Open, error: str) -> None:
        ep.record.fail(self.stages[ep.stage], error)
        self.store.append(ep.record)
        self.done += 1

    def _provenance(self, stage: Stage, sampling: SamplingSettings) -> Provenance:
        card, settings = self.spec.card, self.settings[stage]
        return Provenance(
            card=card.name,
            weights=card.weights_path(),
            adapter=None if card.adapter is None else str(card.adapter_path()),
            backend=self.spec.backend,
            prompt_sha256=settings.prompt_sha256,
            sampling=sampling,
            tread_version=__version__,
            settings=settings.settings,
            fingerprint=settings.fingerprint,
        )
