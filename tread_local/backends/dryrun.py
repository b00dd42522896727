"""The dry run: every request answered with a simple answer its JSON schema allows, without a model.

It shows what the pipeline itself costs on a dataset (reading, decoding, encoding, hashing, the
labels and exports) and checks a config end to end: `--set backend.name=dryrun`. With
`latency_s > 0` it simulates an engine of `slots` request slots, each request holding one for
`latency_s` seconds (queued while all are taken), and counts how busy it was: benchmarks compare
that count with the utilisation the run reports.

Answers depend only on the request (tread_local.schemas.simplest_answer, salted with the request's
text, so that two episodes with different instructions get different plans and their later
requests differ too).
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections import deque
from concurrent.futures import Future

from tread_local.backends.base import Backend, BackendStopped, answered
from tread_local.backends.options import DryRunOptions
from tread_local.cards import ModelCard
from tread_local.query import Answer, Request
from tread_local.schemas import simplest_answer


def answer_text(request: Request) -> str:
    """The dry run's answer to a request: its schema filled, salted with the request's text."""
    return simplest_answer(
        request.schema, [part for message in request.chat for part in message.content if isinstance(part, str)]
    )


class DryRunBackend(Backend):
    def __init__(self, card: ModelCard, options: DryRunOptions) -> None:
        self.card, self.options = card, options
        self.capacity = options.slots if options.latency_s > 0 else None
        # The simulated engine's own count: slot-seconds spent answering, and when it first and last worked.
        self.busy_seconds = 0.0
        self.first_start: float | None = None
        self.last_end: float | None = None
        self._queue: deque[tuple[Request, Future[Answer]]] = deque()
        self._changed = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if options.latency_s > 0:
            self._thread = threading.Thread(target=self._serve, name="dryrun-engine", daemon=True)
            self._thread.start()

    def _answer(self, request: Request, seconds: float) -> Answer:
        text = answer_text(request)
        return Answer(request.id, text, prompt_tokens=len(request.chat), completion_tokens=len(text), seconds=seconds)

    def submit(self, request: Request) -> Future[Answer]:
        if self._thread is None:
            return answered(self._answer(request, 0.0))
        future: Future[Answer] = Future()
        with self._changed:
            self._queue.append((request, future))
            self._changed.notify()
        return future

    def _serve(self) -> None:
        """The simulated engine: at most `slots` requests at once, each for latency_s seconds."""
        running: list[tuple[float, int, float, Request, Future[Answer]]] = []  # (due, order, started, ...)
        order = itertools.count()
        while True:
            with self._changed:
                now = time.monotonic()
                while self._queue and len(running) < self.options.slots:
                    request, future = self._queue.popleft()
                    if future.set_running_or_notify_cancel():
                        heapq.heappush(running, (now + self.options.latency_s, next(order), now, request, future))
                        self.first_start = now if self.first_start is None else self.first_start
                if self._closed:
                    for *_, future in running:
                        future.set_exception(BackendStopped("the dry run was closed with this request unanswered"))
                    return
                if not running or running[0][0] > now:
                    self._changed.wait(running[0][0] - now if running else None)
                    continue
            while running and running[0][0] <= time.monotonic():
                _, _, started, request, future = heapq.heappop(running)
                end = time.monotonic()
                self.busy_seconds += end - started
                self.last_end = end
                future.set_result(self._answer(request, end - started))

    def close(self) -> None:
        with self._changed:
            self._closed = True
            for _, future in self._queue:
                future.cancel()
            self._queue.clear()
            self._changed.notify()
        if self._thread is not None:
            self._thread.join()
