"""The one backend interface: a request in, a future answer out.

Stages build `Request`s; engines (transformers, vLLM, an OpenAI-compatible server, the dry run)
turn them into text. `submit` hands the engine one request and returns at once, so the runner keeps
many requests in flight across episodes and stages while it prepares the next ones. Each engine
lives in its own module and is found through `registry.create_backend`.
"""

from __future__ import annotations

import queue
from abc import ABC, abstractmethod
from collections.abc import Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, wait
from typing import Any

from tread_local.errors import TreadError
from tread_local.query import Answer, Request


class BackendError(TreadError, RuntimeError):
    """The engine cannot answer at all (load failure, server down, a malformed request...)."""


class BackendStopped(BackendError):
    """The engine stopped answering part-way (a server down for longer than it is waited for, an
    engine process that died): nothing is wrong with the run, the same command resumes it."""


class Backend(ABC):
    """An engine that answers requests. Subclasses take the model card and their typed options
    (tread_local/backends/options.py)."""

    # How many requests the engine works on at once (the openai backend: its concurrency; the
    # transformers engine: 1, its batches share the time); None: as many as it is handed. Engine
    # utilisation is the answers' `seconds` over this many slots for the run's time.
    capacity: int | None = None

    @abstractmethod
    def submit(self, request: Request) -> Future[Answer]:
        """Start answering one request and return at once. The future holds the answer (a refusal
        of this one request included, `Answer.error`), or the BackendError that stops the engine.
        A future cancelled before the request was sent is never sent."""

    def submit_all(self, requests: Sequence[Request]) -> list[Future[Answer]]:
        """`submit` for each request; engines that batch what they hold take them all at once."""
        return [self.submit(r) for r in requests]

    def generate(self, requests: Sequence[Request]) -> list[Answer]:
        """Every request answered, in order: all submitted at once. On the first failure the ones
        not yet sent are cancelled, the ones being answered are awaited, and the failure is raised."""
        futures = self.submit_all(requests)
        done, _ = wait(futures, return_when=FIRST_EXCEPTION)
        failed = next((f for f in futures if f in done and not f.cancelled() and f.exception() is not None), None)
        if failed is not None:
            for f in futures:
                f.cancel()
            wait(futures)
            raise failed.exception()  # type: ignore[misc]
        return [f.result() for f in futures]

    def close(self) -> None:  # noqa: B027 - engines without resources need nothing here
        """Release the engine's resources; requests not yet answered are given up."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def take_queued(q: queue.SimpleQueue, wait: bool) -> list[Any]:
    """Everything in an engine thread's queue now; with `wait` (the engine is idle), block for the first."""
    items = [q.get()] if wait else []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items


def answered(answer: Answer) -> Future[Answer]:
    """A future that already holds its answer (engines that answer in the calling thread)."""
    future: Future[Answer] = Future()
    future.set_result(answer)
    return future
