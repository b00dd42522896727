"""The Ray executor: the run's episodes cut into shards, each run by a Ray actor that holds one
engine and calls the same `run_stages` as a local run on it; the driver merges the shards, and the
run's life cycle (tread_local.executors.relabel) finishes the run as it finishes a local one.

    driver (this process; the life cycle holds <output>/.tread.lock)
      plan shards -> skip those with done.json -> actors (one engine each) pull shards until none
      are left, each streaming its shard into <output>/shards/<id>/ (labels, request cache) ->
      merge shard labels + caches into <output> -> (the life cycle) export D_A/D_H, summary.json

A shard whose worker dies (SIGKILL, preemption, node lost) goes back to the front of the queue and
is retried ELSEWHERE: the next free worker that has not lost it takes it (the worker that lost it
only when every live worker has), up to `executor.max_retries` times per shard. Ray restarts the
dead actor (`max_restarts`, never retrying the call in place: `max_task_retries=0`) and it takes
another shard; an actor whose restarts are used up is dropped. The retried shard resumes from the
shard's labels and request cache like a local rerun, so nothing stored is asked again, and a
finished shard (done.json) is not redone while its settings and its episodes (what their labels
describe: instruction, length, fps, frames' files) are unchanged. Labels depend only on the answers, so with greedy
decoding the merged labels.jsonl is byte-identical to a local run's.

With the openai backend, `backend.options.url` may list several servers: worker n talks to
url[n % len(url)] (a single URL: every worker the same server).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, astuple, dataclass, replace
from pathlib import Path
from typing import Any

from rich.console import Console

from tread_local.backends.base import BackendStopped
from tread_local.config import RunConfig
from tread_local.engine import Engine, EngineSpec
from tread_local.episodes import Episode
from tread_local.errors import ConfigError
from tread_local.executors.plan import BackendFactory, Executed, Executor, RunPlan
from tread_local.executors.shards import (
    Shard,
    finished,
    mark_finished,
    merge_caches,
    merge_labels,
    plan_shards,
    seed_shards,
)
from tread_local.labels import LABELS_FILE, LabelStore, Stage
from tread_local.lock import output_lock
from tread_local.runner import Described, StagesReport, run_fingerprints, run_stages
from tread_local.sources import run_camera
from tread_local.sources.base import Source

# Environment a worker needs to find the same weights and stay offline, wherever it runs.
PASSED_ENV = ("TREAD_HOME", "HF_HOME", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "VLLM_CPU_KVCACHE_SPACE")


@dataclass
class ShardResult:
    shard: str
    worker: str  # "worker-<n>"
    pid: int  # of the actor's process (a restarted actor has another)
    report: StagesReport  # what run_stages did on the shard (engine start included when it started the engine)


class ShardWorker:
    """A Ray actor's body: one engine, started at the first request any shard sends (a shard whose
    answers are all stored starts nothing), and `run_stages` for each shard it is handed. `config`
    is the run's, read only; the shard's episodes and folders come with each call."""

    def __init__(
        self, config: RunConfig, source: Source, spec: EngineSpec, worker: int, make_backend: BackendFactory | None
    ) -> None:
        self.config, self.source, self.worker = config, source, worker
        self.engine = Engine(spec, make_backend)
        # Preparation processes: the actor's share of its node's CPUs, not every core of the node.
        self.prepare_workers = max(1, int(config.executor.cpus_per_worker))
        self._episodes: dict[int, Episode] | None = None  # the source's, read at the first shard

    def run_shard(
        self, shard: Shard, out: str, fingerprints: dict[Stage, str], retry_failed: bool, source: str = ""
    ) -> ShardResult:
        """Run the stages (fingerprints' keys, in order) over the shard's episodes into its folder
        under the run's `out`; its done marker records the fingerprints and `source` (shard_sources)."""
        stages, run_out = tuple(fingerprints), Path(out)
        folder = shard.folder(run_out)
        name = f"worker-{self.worker}"  # the same name after Ray restarted the actor
        if self._episodes is None:
            self._episodes = {ep.index: ep for ep in self.source.episodes(self.config.camera, run_out)}
        with output_lock(folder):
            report = run_stages(
                self.config,
                self.source,
                [self._episodes[i] for i in shard.episodes],
                stages,
                engine=self.engine,
                out=folder,
                run_out=run_out,
                prepare_workers=self.prepare_workers,
                retry_failed=retry_failed,
                console=Console(file=io.StringIO(), width=200),
                worker=name,
            )  # its progress goes nowhere
            LabelStore(folder / LABELS_FILE).compact()
        mark_finished(shard, run_out, fingerprints, source)
        return ShardResult(shard.id, name, os.getpid(), report)

    def pid(self) -> int:
        return os.getpid()

    def shutdown(self) -> None:
        self.engine.close()


def _gpus(config: RunConfig, spec: EngineSpec, ray: Any) -> int:
    if config.executor.gpus_per_worker is not None:
        return config.executor.gpus_per_worker
    if not type(spec.options).runs_model:  # a client of a server pool computes nothing itself
        return 0
    return spec.card.tensor_parallel if ray.cluster_resources().get("GPU", 0) > 0 else 0


def _with_options(spec: EngineSpec, **options: Any) -> EngineSpec:
    return replace(spec, options=spec.options.model_copy(update=options))


def worker_spec(spec: EngineSpec, worker: int) -> EngineSpec:
    """The engine worker n builds: of a list of servers in backend.options.url (the openai backend's
    pool, checked non-empty where the spec was resolved) the n-th, round robin; a single URL is every
    worker's."""
    urls = getattr(spec.options, "url", None)
    return _with_options(spec, url=urls[worker % len(urls)]) if isinstance(urls, list) else spec


def _init_ray(config: RunConfig) -> tuple[Any, bool]:
    """Ray, joined or started; True when this call started it (and so shuts it down)."""
    import ray

    if ray.is_initialized():
        return ray, False
    if config.executor.address is None:
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
        return ray, True
    try:
        ray.init(address=config.executor.address, log_to_driver=False, configure_logging=False)
    except (OSError, ValueError) as e:  # ConnectionError for "auto" with no cluster, or an address Ray cannot read
        raise _no_cluster(config.executor.address, e) from None
    return ray, True


def _no_cluster(address: str, error: Exception) -> ConfigError:
    return ConfigError(
        f"field 'executor.address': no Ray cluster at {address!r} ({str(error).splitlines()[0]}); "
        "start one (`ray start --head`), or leave the field out to run on a cluster started for the run"
    )


def _listening(address: str, timeout_s: float = 10.0) -> None:
    """Raises OSError when nothing accepts a connection at a "host:port" or "ray://host:port" address."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if host and port.isdigit():
        socket.create_connection((host, int(port)), timeout=timeout_s).close()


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
            raise BackendStopped(
                f"ray executor: no worker is left ({gone}; executor.max_retries = {self.max_retries} restarts "
                f"each); {len(self.queue)} shards not run (first: {self.queue[0].id}); {_TO_RESUME}"
            )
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
            raise BackendStopped(
                f"ray executor: shard {shard.id} lost its worker {times} times, more than executor.max_retries = "
                f"{self.max_retries} (last: {lost.worker}, pid {lost.pid}: {lost.error}); {_TO_RESUME}"
            )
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


def shard_sources(plan: RunPlan, shards: list[Shard]) -> dict[str, str]:
    """Each shard's digest of what labels describe of its episodes (runner.Described: instruction, fps, length, the
    run camera's frames identity), which its done marker records: a finished shard whose source changed runs again,
    and its run relabels the episodes that changed."""
    camera = run_camera(plan.config, plan.episodes)
    described = {ep.index: astuple(Described.of_episode(ep, camera)) for ep in plan.episodes}
    return {
        shard.id: hashlib.sha256(json.dumps([[i, *described[i]] for i in shard.episodes]).encode()).hexdigest()
        for shard in shards
    }


def _run_shards(
    plan: RunPlan,
    todo: list[Shard],
    fingerprints: dict[Stage, str],
    sources: dict[str, str],
    make_backend: BackendFactory | None,
) -> tuple[list[ShardResult], list[LostShard], float]:
    config, spec, console = plan.config, plan.spec, plan.console
    ray, started = _init_ray(config)
    ex = config.executor
    gpus = _gpus(config, spec, ray)
    if gpus > 1 and getattr(spec.options, "tensor_parallel_size", 0) is None:  # vLLM's, when not set
        spec = _with_options(spec, tensor_parallel_size=gpus)
    env = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    actor_class = ray.remote(ShardWorker).options(  # a dead actor is restarted, its call not retried in place
        num_cpus=ex.cpus_per_worker,
        num_gpus=gpus,
        max_restarts=ex.max_retries,
        max_task_retries=0,
        runtime_env={"env_vars": env} if env else None,
    )
    # Actors that the cluster cannot place would hold their first shard forever: no more than fit.
    resources = ray.cluster_resources()
    fit = int(resources.get("CPU", 0) // ex.cpus_per_worker)
    if gpus:
        fit = min(fit, int(resources.get("GPU", 0) // gpus))
    if fit < min(ex.workers, len(todo)):
        console.print(
            f"[yellow]ray executor:[/yellow] the cluster has room for {fit} of the {ex.workers} workers "
            f"({resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs); running {max(fit, 1)}"
        )
    count = max(1, min(ex.workers, len(todo), fit))
    actors = [actor_class.remote(config, plan.source, worker_spec(spec, n), n, make_backend) for n in range(count)]
    out = str(plan.out)
    try:
        t0 = time.perf_counter()
        pool = ShardPool(
            ray,
            actors,
            lambda actor, shard: actor.run_shard.remote(shard, out, fingerprints, plan.retry_failed, sources[shard.id]),
            ex.max_retries,
        )
        results, lost = pool.drain(todo)
        return results, lost, time.perf_counter() - t0
    finally:
        for actor in actors:
            with contextlib.suppress(Exception):  # a dead actor has nothing left to close
                ray.get(actor.shutdown.remote(), timeout=60)
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()


def _per_worker(results: list[ShardResult]) -> list[StagesReport]:
    """Each worker's shards added up (a restarted actor keeps its worker name)."""
    workers: dict[str, StagesReport] = {}
    for r in results:
        workers.setdefault(r.worker, StagesReport(r.worker)).add(r.report)
    return [workers[name] for name in sorted(workers)]


class RayExecutor(Executor):
    """Shards of the plan's episodes on Ray actors, then merged into the run's folder; the actors'
    engines are built by `make_backend(spec)` (pickled to them), or by the registry like a local
    run's."""

    elsewhere = True  # the workers' working folder is not this one

    def check(self, config: RunConfig) -> None:
        """A cluster address where nothing answers (Ray itself would wait minutes for it)."""
        address = config.executor.address
        if address is not None:
            try:
                _listening(address)
            except OSError as e:
                raise _no_cluster(address, e) from None

    def execute(self, plan: RunPlan, make_backend: BackendFactory | None) -> Executed:
        out, config = plan.out, plan.config
        fingerprints = run_fingerprints(config, plan.spec, plan.episodes, plan.stages)
        shards = plan_shards([ep.index for ep in plan.episodes], config.executor.shard_size)
        sources = shard_sources(plan, shards)
        todo = [s for s in shards if not finished(s, out, fingerprints, plan.retry_failed, sources[s.id])]
        seed_shards(todo, out)
        results, lost, wall = _run_shards(plan, todo, fingerprints, sources, make_backend) if todo else ([], [], 0.0)
        merge_labels(shards, out)
        merge_caches(todo, out)
        shards_run = {
            "planned": len(shards),
            "run": [{"shard": r.shard, "worker": r.worker, "pid": r.pid} for r in results],
            "lost": [asdict(x) for x in lost],
        }
        workers = _per_worker(results)
        wall -= max((w.load_seconds for w in workers), default=0.0)  # the engines start side by side
        note = f"ray executor: {len(results)} of {len(shards)} shards run ({len(shards) - len(todo)} finished before)"
        if lost:
            note += f"; {len(lost)} lost with their worker and run again elsewhere"
        return Executed(workers, max(wall, 0.0), {"shards": shards_run}, note)
