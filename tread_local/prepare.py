"""Request preparation, the CPU half of a run, in the runner's worker processes.

For one episode and stage a worker builds the stage's requests (frames decoded, clips sampled),
computes each one's cache key, looks the answer up in the request cache, and encodes what must be
sent the way the engine sends it (e.g. data URLs for a server). What goes back to the runner is
small: stored answers, or the episode's own part of each request (the stage's fixed prefix, with
its few-shot clips, stays behind: every process builds it once and the runner puts its own back).
Frames are decoded per request and released with it.
"""

from __future__ import annotations

import os
import select
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tread_local.backends.options import BackendName
from tread_local.backends.registry import request_encoder
from tread_local.cache import RequestCache, digests_of, request_key
from tread_local.cards import ModelCard
from tread_local.config import RunConfig
from tread_local.episodes import EpisodeError
from tread_local.labels import EpisodeLabels, Stage
from tread_local.query import Answer, Request, SamplingSettings
from tread_local.sources.base import Source
from tread_local.stages import make_stages
from tread_local.stages.base import StageContext


@dataclass(frozen=True)
class Setup:
    """What every worker is started with (pickled once per worker)."""

    config: RunConfig
    source: Source  # the run's, opened once where the run started
    run_out: Path  # the run's output folder (where the source's D lies)
    stages: tuple[Stage, ...]
    camera: str
    card: ModelCard  # with the config's overrides
    sampling: SamplingSettings
    identity: dict[str, Any]  # the model's identity in cache keys, made once by the runner
    cache: Path  # the run's cache.sqlite (it exists: the runner made it)
    backend: BackendName  # whose encoder prepares what is sent
    env: dict[str, str]  # the runner's environment (TREAD_HOME, HF_HOME...)
    runner_pid: int  # a worker ends when this process does, however it ends (SIGKILL included)


@dataclass(frozen=True)
class Task:
    episode: int
    stage: Stage
    labels: EpisodeLabels  # the episode's record before this stage
    retry: bool = False  # asked once more: seed + 1, at least the retry temperature


@dataclass(frozen=True)
class Item:
    """One request of a task: its stored answer, or what to send (its prefix left out)."""

    request_id: str
    key: str
    answer: Answer | None
    request: Request | None


@dataclass(frozen=True)
class Prepared:
    task: Task
    sampling: SamplingSettings  # of the task's requests
    items: tuple[Item, ...] = ()
    error: str | None = None  # bad input in the episode: it fails at this stage


def retried(request: Request, temperature: float) -> Request:
    """The request asked once more: seed + 1, sampled at least at `temperature` (greedy decoding would
    repeat the rejected answer)."""
    sampling = request.sampling.model_copy(
        update={"seed": request.sampling.seed + 1, "temperature": max(request.sampling.temperature, temperature)}
    )
    return replace(request, id=f"{request.id}/retry", sampling=sampling)


class Preparer:
    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.episodes = {ep.index: ep for ep in setup.source.episodes(setup.config.camera, setup.run_out)}
        ctx = StageContext(setup.config, setup.card, setup.camera, setup.sampling)
        self.stages = make_stages(ctx, setup.stages)
        # The prefixes' pixel digests, made once: every key of a stage starts from a copy.
        self.prefix_digests = {name: digests_of(stage.prefix) for name, stage in self.stages.items()}
        self.cache = RequestCache(setup.cache, readonly=True)
        self.encode = request_encoder(setup.backend) or (lambda request: request)

    def __call__(self, task: Task) -> Prepared:
        stage = self.stages[task.stage]
        try:
            requests = stage.requests(self.episodes[task.episode], task.labels)
        except (EpisodeError, OSError) as e:
            return Prepared(task, self.setup.sampling, error=str(e))
        if task.retry:
            requests = [retried(r, self.setup.config.retry.temperature) for r in requests]
        items = []
        for request in requests:
            key = request_key(request, self.setup.identity, dict(self.prefix_digests[task.stage]))
            answer = self.cache.get(key, request.id)
            sent = None if answer is not None else replace(self.encode(request), prefix=())
            items.append(Item(request.id, key, answer, sent))
        sampling = requests[0].sampling if requests else self.setup.sampling
        return Prepared(task, sampling, tuple(items))


_preparer: Preparer | None = None  # this worker's, made by `start`


def start(setup: Setup) -> None:
    """A worker's initializer: the runner's environment, then the source and stages opened once."""
    global _preparer
    if os.getpid() != setup.runner_pid:  # a worker process (not a thread of the runner's)
        # A terminal's Ctrl-C reaches the whole process group: the runner stops the run, and its workers end with it.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        _end_with(setup.runner_pid)
        if dict(os.environ) != setup.env:  # forked from the forkserver: its environment is older
            os.environ.clear()
            os.environ.update(setup.env)
    _preparer = Preparer(setup)


def _end_with(pid: int) -> None:
    """Exit when process `pid` exits. A pool's workers wait on a queue that they hold both ends of,
    and the forkserver waits for them, so without this a killed runner would leave them forever."""

    def watch() -> None:
        try:
            fd = os.pidfd_open(pid)  # Linux: readable once the process has exited
        except (AttributeError, OSError):  # no pidfd: poll (a zombie still counts as alive here)
            while _alive(pid):
                time.sleep(1.0)
        else:
            select.select([fd], [], [])
        os._exit(0)

    threading.Thread(target=watch, name="runner-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def prepare(task: Task) -> Prepared:
    assert _preparer is not None, "prepare() runs in a worker started with start()"
    return _preparer(task)
