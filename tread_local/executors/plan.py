"""What the run's life cycle (tread_local.executors.relabel) hands an executor, and what it gets back.

The life cycle resolves the run once (engine spec, source, selected episodes) and holds the output
folder's lock; an executor only decides where `run_stages` runs on which episodes, and reports what
the stages did. Nothing is written into the user's config: the folders, episodes and engine travel
as these arguments.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from rich.console import Console

from tread_local.backends.base import Backend
from tread_local.config import RunConfig
from tread_local.engine import EngineSpec
from tread_local.episodes import Episode
from tread_local.labels import Stage
from tread_local.query import Answer, Request
from tread_local.runner import StagesReport
from tread_local.sources.base import Source

# Builds an engine for its spec. The one way tests and benchmarks bring their own engine, to either
# executor (pickled to the Ray workers); the engine that made a backend closes it at the run's end.
BackendFactory = Callable[[EngineSpec], Backend]


class _Lent(Backend):
    """A caller's backend as a run's engine sees it: the run closes this, never the backend."""

    def __init__(self, backend: Backend) -> None:
        self.backend, self.capacity = backend, backend.capacity

    def submit(self, request: Request) -> Future[Answer]:
        return self.backend.submit(request)

    def submit_all(self, requests: Sequence[Request]) -> list[Future[Answer]]:
        return self.backend.submit_all(requests)


def lend(backend: Backend) -> BackendFactory:
    """`make_backend` for a backend the caller started and goes on using after the run (an engine
    kept for several runs, a test's fake whose requests it reads): the run leaves it open. For the
    local executor (a Ray worker would get a pickled copy)."""
    return lambda spec: _Lent(backend)


@dataclass(frozen=True)
class RunPlan:
    """A run, resolved: its settings (the user's config, read only), its engine, its source and the
    episodes it relabels, in order, into `out` (whose lock the life cycle holds)."""

    config: RunConfig
    spec: EngineSpec
    source: Source
    episodes: tuple[Episode, ...]
    stages: tuple[Stage, ...]
    out: Path
    retry_failed: bool
    console: Console


@dataclass
class Executed:
    """What an executor did: each worker's report (one for a local run), the stages' wall time,
    what summary.json records of the executor (`extra`) and a line printed after the run table."""

    workers: list[StagesReport]
    wall: float
    extra: dict[str, object] = field(default_factory=dict)
    note: str | None = None


class Executor(ABC):
    """Where a run's stages run (`executor.kind` names one)."""

    # Its workers run in another working folder (another process, another machine): the life cycle
    # makes the config's paths absolute before it resolves the run.
    elsewhere: ClassVar[bool] = False

    def check(self, config: RunConfig) -> None:  # noqa: B027 - an executor with nothing of its own to check
        """Raise ConfigError for what is wrong with the config's executor settings, before the run
        creates anything."""

    @abstractmethod
    def execute(self, plan: RunPlan, make_backend: BackendFactory | None) -> Executed:
        """Run the plan's stages over its episodes into `plan.out` (labels, request cache); the life
        cycle finishes the run. `make_backend`: how each engine is built (None: the registry's)."""
