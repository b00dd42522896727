"""The Ray executor: the run's episodes cut into shards, each run by a Ray actor that holds one
engine and calls the ordinary Runner on it, then merged and exported by the ordinary Runner.

    driver (this process, holds <output>/.tread.lock)
      plan shards -> skip those with done.json -> actors (one engine each) pull shards until none
      are left -> merge shard labels + caches into <output> -> Runner over <output>: every stage is
      finished, so it asks nothing, marks episodes done, exports D_A/D_H, writes summary.json

A shard whose worker dies (SIGKILL, preemption, node lost) goes back to the front of the queue and
is retried ELSEWHERE: the next free worker that has not lost it takes it (the worker that lost it
only when every live worker has), up to `executor.max_retries` times per shard. Ray restarts the
dead actor (`max_restarts`, never retrying the call in place: `max_task_retries=0`) and it takes
another shard; an actor whose restarts are used up is dropped. The retried shard's Runner resumes
from the shard's labels.jsonl and request cache like a local rerun, so nothing stored is asked
again, and a finished shard (done.json) is never redone. Labels depend only on the answers, so with
greedy decoding the merged labels.jsonl is byte-identical to a local run's.

With the openai backend, `backend.options.url` may list several servers: worker n talks to
url[n % len(url)] (a single URL: every worker the same server).
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rich.console import Console

from tread_local.backends.base import Answer, AnswerCallback, Backend, BackendError, BackendStopped, Request
from tread_local.backends.registry import create_backend
from tread_local.config import RunConfig
from tread_local.executors.shards import Shard, finished, mark_finished, merge_caches, merge_labels, plan_shards, seed_shard
from tread_local.labels import STAGES, Stage, dump_json, read_labels
from tread_local.lock import output_lock
from tread_local.runner import Runner, RunSummary, Throughput, WorkersReport, effective_card, load_episodes

# Environment a worker needs to find the same weights and stay offline, wherever it runs.
PASSED_ENV = ("TREAD_HOME", "HF_HOME", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "VLLM_CPU_KVCACHE_SPACE")

BackendFactory = Callable[[RunConfig], Backend]


def registry_backend(config: RunConfig) -> Backend:
    """The engine the config names, built by the backend registry (what a local run builds)."""
    card = effective_card(config)
    return create_backend(config.backend.name or card.backend, card, config.backend.options)


class _SharedEngine(Backend):
    """The actor's one engine, lent to each shard's Runner: started at the first request any shard
    sends (a shard whose answers are all stored starts nothing); `close()` from a Runner keeps it."""

    name = "shared"

    def __init__(self, make: Callable[[], Backend]) -> None:
        self._make, self.engine, self.load_seconds = make, None, 0.0

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        if self.engine is None:
            t0 = time.perf_counter()
            self.engine = self._make()
            self.load_seconds = time.perf_counter() - t0
        return self.engine.generate(requests, on_answer=on_answer)

    def close(self) -> None:
        pass  # the actor's engine outlives a shard

    def shutdown(self) -> None:
        if self.engine is not None:
            self.engine.close()


@dataclass
class ShardResult:
    shard: str
    worker: str  # "worker-<n>"
    pid: int  # of the actor's process (a restarted actor has another)
    throughput: Throughput
    load_seconds: float  # engine start in this call (0 when the actor's engine was already up)
    cache_hits: int
    cache_misses: int


class ShardWorker:
    """A Ray actor's body: one engine, and the ordinary Runner for each shard it is handed."""

    def __init__(self, config: RunConfig, worker: int, make_backend: BackendFactory | None) -> None:
        self.config, self.worker = config, worker
        make = make_backend or registry_backend
        self.engine = _SharedEngine(lambda: make(config))

    def run_shard(self, shard: Shard, out: str, stages: Sequence[Stage], retry_failed: bool) -> ShardResult:
        folder = shard.folder(Path(out))
        config = self.config.model_copy(update={
            "episodes": list(shard.episodes),
            "output": folder,
            "batch_size": self.config.executor.in_flight or self.config.batch_size,
        })
        loaded = self.engine.load_seconds
        runner = Runner(config, Console(file=io.StringIO(), width=200), backend=self.engine)  # its table goes nowhere
        try:
            summary = runner.run(stages, export=False, retry_failed=retry_failed)
        finally:
            runner.close()  # the shard's cache; the engine stays
        mark_finished(shard, Path(out), stages)
        load = self.engine.load_seconds - loaded  # inside the Runner's stage time: taken out of it here
        name = f"worker-{self.worker}"  # the same name after Ray restarted the actor
        mine = replace(summary.total, worker=name, seconds=max(summary.total.seconds - load, 0.0))
        return ShardResult(shard.id, name, os.getpid(), mine, load, summary.cache_hits, summary.cache_misses)

    def pid(self) -> int:
        return os.getpid()

    def shutdown(self) -> None:
        self.engine.shutdown()


class _NoEngine(Backend):
    """The merge pass's backend: every stage is finished there, so a request reaching it is a bug."""

    name = "none"

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        raise BackendError(f"ray executor: {len(requests)} requests unanswered after the shards were merged (first: {requests[0].id})")


def _gpus(config: RunConfig, ray: Any) -> int:
    if config.executor.gpus_per_worker is not None:
        return config.executor.gpus_per_worker
    card = effective_card(config)
    if (config.backend.name or card.backend) == "openai":  # a client of a server pool computes nothing itself
        return 0
    return card.tensor_parallel if ray.cluster_resources().get("GPU", 0) > 0 else 0


def _with_options(config: RunConfig, **options: Any) -> RunConfig:
    backend = config.backend.model_copy(update={"options": {**config.backend.options, **options}})
    return config.model_copy(update={"backend": backend})


def worker_config(config: RunConfig, worker: int) -> RunConfig:
    """The config worker n builds its engine from: of a list of servers in backend.options.url (the
    openai backend's pool) the n-th, round robin; a single URL is every worker's."""
    urls = config.backend.options.get("url")
    if not isinstance(urls, list):
        return config
    if not urls or not all(isinstance(url, str) for url in urls):
        raise ValueError(f"field 'backend.options.url': a server URL or a non-empty list of them, got {urls!r}")
    return _with_options(config, url=urls[worker % len(urls)])


def _init_ray(config: RunConfig) -> tuple[Any, bool]:
    """Ray, joined or started; True when this call started it (and so shuts it down)."""
    import ray

    if ray.is_initialized():
        return ray, False
    if config.executor.address is None:
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    else:
        ray.init(address=config.executor.address, log_to_driver=False, configure_logging=False)
    return ray, True


@dataclass
class LostShard:
    """A shard call that died with its worker's process."""

    shard: str
    worker: str
    pid: int  # of the process that died
    error: str  # the Ray error's class, e.g. ActorDiedError


_TO_RESUME = "the finished shards are kept, run the same command again to resume"


class ShardPool:
    """Hands shards to the actors as they free up. A shard whose actor died goes back to the front of
    the queue for a worker that has not lost it (one that has, only when every live worker has). The
    actor is asked its pid again: Ray answers once it has restarted the actor, which then takes the
    next shard; it raises when the actor's restarts are used up, and the actor is dropped."""

    def __init__(self, ray: Any, actors: list[Any], run: Callable[[Any, Shard], Any], max_retries: int) -> None:
        from ray.exceptions import RayActorError

        self.ray, self.actors, self.run, self.max_retries, self.died = ray, actors, run, max_retries, RayActorError
        self.queue: list[Shard] = []
        self.idle: list[int] = []  # worker numbers
        self.pids: dict[int, int] = {}
        self.running: dict[Any, tuple[int, Shard]] = {}  # shard call -> worker, shard
        self.probes: dict[Any, int] = {}  # pid call -> worker
        self.dropped: dict[int, str] = {}  # worker -> the error that ended it for good
        self.results: list[ShardResult] = []
        self.lost: list[LostShard] = []

    def drain(self, todo: list[Shard]) -> tuple[list[ShardResult], list[LostShard]]:
        """Runs every shard of `todo` once to the end; raises BackendStopped when a shard was lost
        more than max_retries times or no worker is left."""
        self.queue = list(todo)
        self.probes = {actor.pid.remote(): n for n, actor in enumerate(self.actors)}  # each takes a shard once up
        while self.running or self.probes:
            [ref], _ = self.ray.wait([*self.running, *self.probes], num_returns=1)
            if ref in self.probes:
                self._probed(ref, self.probes.pop(ref))
            else:
                self._finished(ref, *self.running.pop(ref))
            self._dispatch()
        if self.queue:
            gone = "; ".join(f"worker-{n}: {why}" for n, why in sorted(self.dropped.items()))
            raise BackendStopped(f"ray executor: no worker is left ({gone}; executor.max_retries = {self.max_retries} restarts "
                                 f"each); {len(self.queue)} shards not run (first: {self.queue[0].id}); {_TO_RESUME}")
        return self.results, self.lost

    def _probed(self, ref: Any, n: int) -> None:
        try:
            self.pids[n] = self.ray.get(ref)
        except self.died as e:  # dead for good: restarts used up, or it could not start
            self.dropped[n] = type(e).__name__
            return
        self.idle.append(n)

    def _finished(self, ref: Any, n: int, shard: Shard) -> None:
        try:
            self.results.append(self.ray.get(ref))  # a shard's own error (not its worker's death) raises here
        except self.died as e:
            self._lose(shard, LostShard(shard.id, f"worker-{n}", self.pids.pop(n), type(e).__name__))
            self.probes[self.actors[n].pid.remote()] = n
            return
        self.idle.append(n)

    def _lose(self, shard: Shard, lost: LostShard) -> None:
        self.lost.append(lost)
        times = sum(x.shard == shard.id for x in self.lost)
        if times > self.max_retries:
            raise BackendStopped(f"ray executor: shard {shard.id} lost its worker {times} times, more than executor.max_retries = "
                                 f"{self.max_retries} (last: {lost.worker}, pid {lost.pid}: {lost.error}); {_TO_RESUME}")
        self.queue.insert(0, shard)

    def _dispatch(self) -> None:
        for n in list(self.idle):
            shard = self._next_for(n)
            if shard is not None:
                self.idle.remove(n)
                self.queue.remove(shard)
                self.running[self.run(self.actors[n], shard)] = (n, shard)

    def _next_for(self, n: int) -> Shard | None:
        """The first queued shard worker n may take: one it has not lost, or one every live worker has lost."""
        live = {f"worker-{m}" for m in range(len(self.actors)) if m not in self.dropped}
        for shard in self.queue:
            losers = {x.worker for x in self.lost if x.shard == shard.id}
            if f"worker-{n}" not in losers or live <= losers:
                return shard
        return None


def _run_shards(config: RunConfig, todo: list[Shard], stages: Sequence[Stage], retry_failed: bool,
                make_backend: BackendFactory | None, console: Console) -> tuple[list[ShardResult], list[LostShard], float]:
    ray, started = _init_ray(config)
    ex = config.executor
    gpus = _gpus(config, ray)
    if gpus > 1 and (config.backend.name or effective_card(config).backend) == "vllm" and "tensor_parallel_size" not in config.backend.options:
        config = _with_options(config, tensor_parallel_size=gpus)
    env = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    actor_class = ray.remote(ShardWorker).options(  # a dead actor is restarted, its call not retried in place
        num_cpus=ex.cpus_per_worker, num_gpus=gpus, max_restarts=ex.max_retries, max_task_retries=0,
        runtime_env={"env_vars": env} if env else None,
    )
    # Actors that the cluster cannot place would hold their first shard forever: no more than fit.
    resources = ray.cluster_resources()
    fit = int(resources.get("CPU", 0) // ex.cpus_per_worker)
    if gpus:
        fit = min(fit, int(resources.get("GPU", 0) // gpus))
    if fit < min(ex.workers, len(todo)):
        console.print(f"[yellow]ray executor:[/yellow] the cluster has room for {fit} of the {ex.workers} workers "
                      f"({resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs); running {max(fit, 1)}")
    count = max(1, min(ex.workers, len(todo), fit))
    configs = [worker_config(config, n) for n in range(count)]  # a bad server list fails here, before any actor starts
    actors = [actor_class.remote(c, n, make_backend) for n, c in enumerate(configs)]
    out = str(config.output_dir)
    try:
        t0 = time.perf_counter()
        pool = ShardPool(ray, actors, lambda actor, shard: actor.run_shard.remote(shard, out, tuple(stages), retry_failed), ex.max_retries)
        results, lost = pool.drain(todo)
        return results, lost, time.perf_counter() - t0
    finally:
        for actor in actors:
            with contextlib.suppress(Exception):  # a dead actor has nothing left to close
                ray.get(actor.shutdown.remote(), timeout=60)
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()


def _workers_report(results: list[ShardResult], wall: float) -> WorkersReport:
    workers: dict[str, Throughput] = {}
    for r in results:
        w = workers.setdefault(r.worker, Throughput(r.worker))
        w.episodes, w.seconds, w.tokens = w.episodes + r.throughput.episodes, w.seconds + r.throughput.seconds, w.tokens + r.throughput.tokens
        w.busy_seconds += r.throughput.busy_seconds
    total = Throughput("total", sum(w.episodes for w in workers.values()), wall, sum(w.tokens for w in workers.values()),
                       sum(w.busy_seconds for w in workers.values()), max(len(workers), 1))
    return WorkersReport(sorted(workers.values(), key=lambda w: w.worker), total, sum(r.load_seconds for r in results),
                         sum(r.cache_hits for r in results), sum(r.cache_misses for r in results))


def run_on_ray(
    config: RunConfig,
    console: Console | None = None,
    stages: Sequence[Stage] = STAGES,
    export: bool = True,
    retry_failed: bool = False,
    make_backend: BackendFactory | None = None,
) -> RunSummary:
    """Relabel on Ray (config.executor), then merge and export; returns the merged run's summary.
    `make_backend(config)` builds each worker's engine (default: the registry, like a local run;
    it is pickled to the workers)."""
    out, console = config.output_dir, console or Console(stderr=True)
    with output_lock(out):  # held to the end, the merge pass included
        episodes = [ep.index for ep in load_episodes(config)]
        shards = plan_shards(episodes, config.executor.shard_size)
        records = read_labels(out / "labels.jsonl")
        todo = [s for s in shards if not finished(s, out, stages, retry_failed)]
        for shard in todo:
            seed_shard(shard, out, records)
        results, lost, wall = _run_shards(config, todo, stages, retry_failed, make_backend, console) if todo else ([], [], 0.0)
        merge_labels(shards, out)
        merge_caches(todo, out)
        # The merge pass: the ordinary Runner over the merged folder finds every stage finished, so it
        # asks nothing; it marks episodes done, exports and writes summary.json as a local run does,
        # reporting the workers' throughput, engine starts and cache use instead of its own (none).
        runner = Runner(config, console, backend=_NoEngine())
        runner.elsewhere = _workers_report(results, wall)
        try:
            summary = runner.run(stages, export=export, retry_failed=False, lock=False)
        finally:
            runner.close()
        shards_run = {"planned": len(shards), "run": [{"shard": r.shard, "worker": r.worker, "pid": r.pid} for r in results],
                      "lost": [asdict(x) for x in lost]}
        dump_json(out / "summary.json", {**summary.to_dict(), "shards": shards_run})
    console.print(f"ray executor: {len(results)} of {len(shards)} shards run ({len(shards) - len(todo)} finished before)"
                  + (f"; {len(lost)} lost with their worker and run again elsewhere" if lost else ""))
    return summary
