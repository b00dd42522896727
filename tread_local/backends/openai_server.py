"""An OpenAI-compatible server (vLLM's first; `tread serve` starts one): requests go out
concurrently, at most `concurrency` in flight, and the server batches them.

Answers are constrained with `response_format` json_schema (the request's own schema). Images
travel as PNG data URLs and videos as lossless H.264 (libx264rgb, rate = the clip's fps) data
URLs, so the server decodes exactly the pixels and the time axis the other engines see. Pixel
budgets and frame sampling are the server's settings (vLLM refuses per-request ones unless
started with --trust-request-mm-kwargs): `tread serve` sets the card's budgets and tells vLLM to
keep every frame sent; a server started otherwise uses its own.

Connection errors, timeouts, 429 and 5xx answers are first retried by the `openai` client
(`retries`, with its backoff). A request that still gets a connection error, a timeout or a 5xx
then waits for the server: it is sent again with exponential backoff (1 s doubling to 30 s) until
the server answers (a restarted server, the same URL) or `server_wait_s` have passed since its
failure began; then BackendStopped ends the run (finished episodes are kept, a rerun resumes). A
request the server refuses (400, e.g. longer than the context) fails its episode alone; any other
4xx is a BackendError at once. Every answer is handed to `on_answer` as it arrives, in the calling
thread, so a caller can store it before the rest of the batch is done.
"""

from __future__ import annotations

import base64
import io
import logging
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from fractions import Fraction
from typing import Any

import av
import numpy as np
import openai
from PIL import Image as PILImage

from tread_local.backends.base import (
    Answer,
    AnswerCallback,
    Backend,
    BackendError,
    BackendStopped,
    Request,
    Video,
)
from tread_local.backends.qwen_inputs import conversation
from tread_local.backends.vllm_engine import lora_name
from tread_local.cards import ModelCard

log = logging.getLogger(__name__)

DEFAULT_URL = "http://127.0.0.1:8000/v1"


class OpenAIServerBackend(Backend):
    name = "openai"
    # Waiting for a server that stopped answering: the first pause, doubled after each try up to the last.
    backoff_first_s = 1.0
    backoff_max_s = 30.0

    def __init__(
        self,
        card: ModelCard,
        url: str = DEFAULT_URL,
        model: str | None = None,
        api_key: str = "EMPTY",
        concurrency: int = 8,
        timeout_s: float = 600.0,
        retries: int = 3,
        server_wait_s: float = 600.0,
    ) -> None:
        """`url`: the server's OpenAI API root (ending in /v1; a list in the config is the ray executor's
        pool of servers, one per worker); `model`: the served model name
        (default: whichever of the card's name and weights the server serves); `concurrency`:
        requests in flight at once; `timeout_s`: per request; `retries`: the client's, after the
        first try; `server_wait_s`: how long a request then keeps waiting, with backoff, for a
        server that is down or failing (0: stop at once)."""
        if isinstance(url, list):  # a pool of servers: the ray executor gives each worker one of them
            raise ValueError(  # noqa: TRY004 - a config error, reported as the others are
                f"field 'backend.options.url': a list of servers ({url!r}) is for the ray executor, whose worker n "
                "talks to url[n % len(url)]; a local run talks to one server: give one URL, or set executor.kind=ray")
        if concurrency < 1:
            raise ValueError(f"concurrency must be at least 1, got {concurrency} (field 'backend.options.concurrency')")
        if server_wait_s < 0:
            raise ValueError(f"server_wait_s must be at least 0, got {server_wait_s} (field 'backend.options.server_wait_s')")
        self.card = card
        self.url = url
        self.concurrency = concurrency
        self.server_wait_s = server_wait_s
        self._client = openai.OpenAI(base_url=url, api_key=api_key, timeout=timeout_s, max_retries=retries)
        self._waiting_client = self._client.with_options(max_retries=0)  # while waiting, our backoff paces the tries
        self._outage_lock = threading.Lock()
        self._outage_since: float | None = None  # when requests started waiting for the server (for the log)
        self.model = self._served_model(model)

    def _served_model(self, model: str | None) -> str:
        try:
            served = [m.id for m in self._client.models.list()]
        except openai.APIConnectionError as e:
            raise BackendError(
                f"no OpenAI-compatible server answers at {self.url} ({_why(e)}); start one with "
                f"`{self._serve_command()}` or set backend.options.url"
            ) from None
        except openai.APIStatusError as e:
            raise BackendError(f"the server at {self.url} refused to list its models: {_why(e)}") from None
        if model:
            wanted = [model]
        elif self.card.adapter is not None:  # the adapter is served under its own name (tread serve)
            wanted = [lora_name(self.card)]
        else:
            wanted = [self.card.name, self.card.weights, self.card.weights_path()]
        for name in wanted:
            if name in served:
                return name
        raise BackendError(
            f"the server at {self.url} serves {served}, not {' or '.join(map(repr, dict.fromkeys(wanted)))} "
            f"(card {self.card.name!r}); start it with `{self._serve_command()}`, or set "
            "backend.options.model to the served name if it is the same model"
        )

    def _serve_command(self) -> str:
        adapter = "" if self.card.adapter is None else f" --adapter {self.card.adapter_path()}"
        return f"tread serve --card {self.card.name}{adapter}"

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        """Up to `concurrency` requests in flight; `on_answer` is called in this thread as each
        one completes. When one fails (BackendError), no more are sent, the ones in flight are
        awaited (their answers still reach `on_answer`) and the first failure is raised."""
        if not requests:
            return []
        encoded: dict[int, str] = {}  # few-shot clips recur in every stage-2 request: encoded once per call
        messages = [chat_messages(request, encoded) for request in requests]
        answers: list[Answer | None] = [None] * len(requests)
        failure: BaseException | None = None
        stop = threading.Event()  # set on the first failure: requests waiting for the server give up
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(requests))) as pool:
            futures: dict[Future[Answer], int] = {
                pool.submit(self._one, request, chat, stop): i for i, (request, chat) in enumerate(zip(requests, messages, strict=True))
            }
            try:
                for future in as_completed(futures):
                    if future.cancelled():
                        continue
                    error = future.exception()
                    if error is not None:
                        if failure is None:
                            failure = error
                            stop.set()
                            for other in futures:
                                other.cancel()  # not started yet: never sent
                        continue
                    i = futures[future]
                    answers[i] = future.result()
                    if on_answer is not None:
                        on_answer(i, answers[i])
            except BaseException:  # on_answer failed, or an interrupt: stop as soon as the ones in flight end
                stop.set()
                for other in futures:
                    other.cancel()
                raise
        if failure is not None:
            raise failure
        return answers  # type: ignore[return-value]

    def _one(self, request: Request, messages: list[dict[str, Any]], stop: threading.Event) -> Answer:
        client, failing_since, pause = self._client, None, self.backoff_first_s
        while True:
            started = time.perf_counter()
            try:
                response = client.chat.completions.create(
                    model=self.model,
                    messages=messages,
                    temperature=request.sampling.temperature,
                    top_p=request.sampling.top_p,
                    max_tokens=request.sampling.max_tokens,
                    seed=request.sampling.seed,
                    response_format={"type": "json_schema", "json_schema": {"name": "answer", "schema": request.schema}},
                )
                break
            except openai.BadRequestError as e:  # this request only (too long, refused input)
                self._answering()
                return Answer.refused(request.id, f"the server refused the request: {e.message}")
            except openai.APIStatusError as e:
                if e.status_code < 500:  # 401, 404, 422, 429...: waiting will not change it
                    raise BackendError(self._failed(request, e)) from None
                fault: openai.APIError = e
            except openai.APIConnectionError as e:  # refused, reset, timed out
                fault = e
            now = time.monotonic()
            if failing_since is None:
                failing_since, client = now, self._waiting_client
            waited = now - failing_since
            if self.server_wait_s == 0:
                raise BackendStopped(self._failed(request, fault))
            if waited >= self.server_wait_s:
                raise BackendStopped(
                    f"request {request.id}: the server at {self.url} has been unreachable for {waited:.0f} s "
                    f"(backend.options.server_wait_s = {self.server_wait_s:g}); last error: {_why(fault)}"
                )
            self._waiting(fault)
            if stop.wait(min(pause, self.server_wait_s - waited)):  # another request of the call failed
                raise BackendStopped(f"request {request.id}: given up waiting for the server at {self.url}: another request failed")
            pause = min(2 * pause, self.backoff_max_s)
        self._answering()
        choice, usage = response.choices[0], response.usage
        if choice.finish_reason == "length":
            log.warning("request %s: the answer hit the %d-token limit before the JSON ended", request.id, request.sampling.max_tokens)
        details = usage.prompt_tokens_details if usage else None
        return Answer(
            request.id,
            choice.message.content or "",
            prompt_tokens=usage.prompt_tokens if usage else 0,
            completion_tokens=usage.completion_tokens if usage else 0,
            seconds=time.perf_counter() - started,
            cached_tokens=(details.cached_tokens or 0) if details else 0,
        )

    def _failed(self, request: Request, error: openai.APIError) -> str:
        return f"request {request.id}: the server at {self.url} failed after {self._client.max_retries} retries: {_why(error)}"

    def _waiting(self, fault: openai.APIError) -> None:
        """Says once per outage that requests are waiting for the server."""
        with self._outage_lock:
            if self._outage_since is None:
                self._outage_since = time.monotonic()
                log.warning(
                    "the server at %s does not answer (%s); waiting up to %g s for it, retrying with backoff",
                    self.url, _why(fault), self.server_wait_s,
                )

    def _answering(self) -> None:
        """Says once that the server answers again after an outage."""
        if self._outage_since is None:  # the usual case, without taking the lock
            return
        with self._outage_lock:
            if self._outage_since is not None:
                log.warning("the server at %s answers again after %.0f s", self.url, time.monotonic() - self._outage_since)
                self._outage_since = None


def _why(error: openai.APIError) -> str:
    if isinstance(error, openai.APIStatusError):
        return f"HTTP {error.status_code} {error.message}"
    return f"{error.message} ({error.__cause__})" if error.__cause__ else error.message


def chat_messages(request: Request, encoded: dict[int, str] | None = None) -> list[dict[str, Any]]:
    """The request in the OpenAI chat format, images and videos inlined as data URLs.
    `encoded`: data URLs already made, by id() of the pixels or video, for requests that share them."""
    chat = conversation(request)  # checks every image and video
    encoded = {} if encoded is None else encoded
    images, videos = iter(chat.images), iter(chat.videos)
    messages: list[dict[str, Any]] = []
    for message in chat.messages:
        content = [_inline(part, images, videos, encoded) for part in message["content"]]
        if all(part["type"] == "text" for part in content):
            messages.append({"role": message["role"], "content": "".join(part["text"] for part in content)})
        else:
            messages.append({"role": message["role"], "content": content})
    return messages


def _inline(part: dict[str, Any], images: Iterator[np.ndarray], videos: Iterator[Video], encoded: dict[int, str]) -> dict[str, Any]:
    """A chat-template placeholder part with its image or video as a data URL."""
    if part["type"] == "image":
        pixels = next(images)
        if id(pixels) not in encoded:
            encoded[id(pixels)] = _data_url("image/png", _png(pixels))
        return {"type": "image_url", "image_url": {"url": encoded[id(pixels)]}}
    if part["type"] == "video":
        video = next(videos)
        if id(video) not in encoded:
            encoded[id(video)] = _data_url("video/mp4", lossless_mp4(video))
        return {"type": "video_url", "video_url": {"url": encoded[id(video)]}}
    return part


def _data_url(mime: str, data: bytes) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _png(pixels: np.ndarray) -> bytes:
    buf = io.BytesIO()
    PILImage.fromarray(pixels).save(buf, format="PNG")
    return buf.getvalue()


def lossless_mp4(video: Video) -> bytes:
    """The clip's frames as lossless RGB H.264 at the clip's own rate (decodes to the same pixels)."""
    frames = video.frames
    # frames / episode duration, exactly (Video.fps is rounded)
    rate = Fraction(len(frames)) * Fraction(video.source_fps).limit_denominator(1001) / video.total_frames
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as container:
        stream = container.add_stream("libx264rgb", rate=rate)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
        stream.options = {"crf": "0", "preset": "ultrafast"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return buf.getvalue()
