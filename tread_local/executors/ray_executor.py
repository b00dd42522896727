"""The Ray executor: the run's episodes cut into shards, each run by a Ray actor that holds one
engine and calls the ordinary Runner on it, then merged and exported by the ordinary Runner.

    driver (this process, holds <output>/.tread.lock)
      plan shards -> skip those with done.json -> actors (one engine each) pull shards until none
      are left -> merge shard labels + caches into <output> -> Runner over <output>: every stage is
      finished, so it asks nothing, marks episodes done, exports D_A/D_H, writes summary.json

A worker that dies (SIGKILL, node lost) is restarted by Ray (`max_restarts`) and its shard call
retried there (`max_task_retries`); the shard's Runner resumes from the shard's labels.jsonl and
request cache like a local rerun, so nothing stored is asked again. Labels depend only on the
answers, so with greedy decoding the merged labels.jsonl is byte-identical to a local run's.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rich.console import Console

from tread_local.backends.base import Answer, AnswerCallback, Backend, BackendError, Request
from tread_local.backends.registry import create_backend
from tread_local.config import RunConfig
from tread_local.executors.shards import Shard, finished, mark_finished, merge_caches, merge_labels, plan_shards, seed_shard
from tread_local.labels import STAGES, Stage, dump_json, read_labels
from tread_local.lock import output_lock
from tread_local.runner import Runner, RunSummary, Throughput, effective_card, load_episodes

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


def _run_shards(config: RunConfig, todo: list[Shard], stages: Sequence[Stage], retry_failed: bool,
                make_backend: BackendFactory | None, console: Console) -> tuple[list[ShardResult], float]:
    ray, started = _init_ray(config)
    ex = config.executor
    gpus = _gpus(config, ray)
    if gpus > 1 and (config.backend.name or effective_card(config).backend) == "vllm":
        options = {"tensor_parallel_size": gpus, **config.backend.options}
        config = config.model_copy(update={"backend": config.backend.model_copy(update={"options": options})})
    env = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    actor_class = ray.remote(ShardWorker).options(
        num_cpus=ex.cpus_per_worker, num_gpus=gpus, max_restarts=ex.max_retries, max_task_retries=ex.max_retries,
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
    actors = [actor_class.remote(config, n, make_backend) for n in range(max(1, min(ex.workers, len(todo), fit)))]
    try:
        t0 = time.perf_counter()
        queue, running, results = list(todo), {}, []
        out = str(config.output_dir)
        for actor in actors:  # each actor pulls the next shard when it finishes one
            if queue:
                running[actor.run_shard.remote(queue.pop(0), out, tuple(stages), retry_failed)] = actor
        while running:
            [ref], _ = ray.wait(list(running), num_returns=1)
            actor = running.pop(ref)
            results.append(ray.get(ref))  # a shard that failed after every retry raises here
            if queue:
                running[actor.run_shard.remote(queue.pop(0), out, tuple(stages), retry_failed)] = actor
        return results, time.perf_counter() - t0
    finally:
        for actor in actors:
            with contextlib.suppress(Exception):  # a dead actor has nothing left to close
                ray.get(actor.shutdown.remote(), timeout=60)
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()


def _throughput(results: list[ShardResult], wall: float) -> tuple[list[Throughput], Throughput]:
    workers: dict[str, Throughput] = {}
    for r in results:
        w = workers.setdefault(r.worker, Throughput(r.worker))
        w.episodes, w.seconds, w.tokens = w.episodes + r.throughput.episodes, w.seconds + r.throughput.seconds, w.tokens + r.throughput.tokens
        w.busy_seconds += r.throughput.busy_seconds
    total = Throughput("total", sum(w.episodes for w in workers.values()), wall, sum(w.tokens for w in workers.values()),
                       sum(w.busy_seconds for w in workers.values()), max(len(workers), 1))
    return sorted(workers.values(), key=lambda w: w.worker), total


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
        results, wall = _run_shards(config, todo, stages, retry_failed, make_backend, console) if todo else ([], 0.0)
        merge_labels(shards, out)
        merge_caches(todo, out)
        # The merge pass: the ordinary Runner over the merged folder finds every stage finished, so it
        # asks nothing; it marks episodes done, exports and writes summary.json as a local run does.
        runner = Runner(config, console, backend=_NoEngine())
        runner.throughput = _throughput(results, wall)
        try:
            summary = runner.run(stages, export=export, retry_failed=False, lock=False)
        finally:
            runner.close()
        # The workers' engine starts and cache use, not the merge pass's (none): summary.json again.
        summary.backend_load_seconds = sum(r.load_seconds for r in results)
        summary.cache_hits, summary.cache_misses = sum(r.cache_hits for r in results), sum(r.cache_misses for r in results)
        dump_json(out / "summary.json", {**summary.to_dict(), "shards": {"planned": len(shards), "run": [r.shard for r in results]}})
    console.print(f"ray executor: {len(results)} of {len(shards)} shards run ({len(shards) - len(todo)} finished before); "
                  f"workers: engine start {summary.backend_load_seconds:.1f} s, {summary.cache_hits} answered from cache, "
                  f"{summary.cache_misses} sent (the table's backend and cache rows are the merge pass's)")
    return summary
