"""The client of an OpenAI-compatible server (vLLM's first; `tread serve` starts one): every submitted request
goes out on one of `concurrency` connections as soon as one is free, whatever episode or stage it
belongs to, and the server batches what it holds.

Answers are constrained with `response_format` json_schema (the request's own schema). Images
travel as PNG data URLs and videos as lossless H.264 (libx264rgb, rate = the clip's fps) data
URLs, so the server decodes exactly the pixels and the time axis the other engines see. The
episode's own images and clips are encoded where the request is prepared (`encode`, in the
runner's worker processes); a stage's fixed prefix (the few-shot clips) once per backend. Pixel
budgets and frame sampling are the server's settings (vLLM refuses per-request ones unless
started with --trust-request-mm-kwargs): `tread serve` sets the card's budgets and tells vLLM to
keep every frame sent; a server started otherwise uses its own.

Connection errors, timeouts, 429 and 5xx answers are first retried by the `openai` client
(`retries`, with its backoff). A request that still gets a connection error, a timeout or a 5xx
then waits for the server: it is sent again with exponential backoff (1 s doubling to 30 s) until
the server answers (a restarted server, the same URL) or `server_wait_s` have passed since its
failure began; then BackendStopped ends the run (finished episodes are kept, a rerun resumes). A
request the server refuses (400, e.g. longer than the context) fails its episode alone; any other
4xx is a BackendError at once. `close()` makes requests waiting for the server give up.
"""

from __future__ import annotations

import base64
import io
import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from fractions import Fraction
from typing import Any

import av
import numpy as np
import openai
from openai.types.chat import ChatCompletion
from PIL import Image as PILImage

from tread_local.backends.base import Backend, BackendError, BackendStopped
from tread_local.backends.options import OpenAIOptions
from tread_local.backends.qwen_inputs import check_image, check_video
from tread_local.backends.vllm_engine import lora_name
from tread_local.cards import ModelCard
from tread_local.query import Answer, DataURL, Image, Message, Part, Request, Video

log = logging.getLogger(__name__)


class OpenAIClientBackend(Backend):
    # Waiting for a server that stopped answering: the first pause, doubled after each try up to the last.
    backoff_first_s = 1.0
    backoff_max_s = 30.0

    def __init__(self, card: ModelCard, options: OpenAIOptions) -> None:
        if not isinstance(options.url, str):  # the ray executor gives each worker one of a list
            raise BackendError(f"field 'backend.options.url': one server URL, not {options.url!r}")
        self.card, self.options = card, options
        self.url = options.url
        self.capacity = options.concurrency
        self.server_wait_s = options.server_wait_s
        self._client = openai.OpenAI(
            base_url=self.url, api_key=options.api_key, timeout=options.timeout_s, max_retries=options.retries
        )
        self._waiting_client = self._client.with_options(max_retries=0)  # while waiting, our backoff paces the tries
        self._outage_lock = threading.Lock()
        self._outage_since: float | None = None  # when requests started waiting for the server (for the log)
        self._closing = threading.Event()  # set by close(): requests waiting for the server give up
        self._prefix_lock = threading.Lock()
        self._prefixes: dict[
            int, tuple[tuple[Message, ...], list[dict[str, Any]]]
        ] = {}  # id -> (prefix kept alive, chat)
        self.model = self._served_model(options.model)
        self._pool = ThreadPoolExecutor(max_workers=options.concurrency, thread_name_prefix="openai")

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

    def submit(self, request: Request) -> Future[Answer]:
        return self._pool.submit(self._one, request)

    def _prefix_chat(self, prefix: tuple[Message, ...]) -> list[dict[str, Any]]:
        """The stage's fixed prefix in the chat format, encoded the first time it is seen."""
        with self._prefix_lock:
            if id(prefix) not in self._prefixes:
                self._prefixes[id(prefix)] = (prefix, chat_messages(prefix))
            return self._prefixes[id(prefix)][1]

    def _one(self, request: Request) -> Answer:
        body = {
            "model": self.model,
            "messages": self._prefix_chat(request.prefix) + chat_messages(request.messages, request.id),
            "temperature": request.sampling.temperature,
            "top_p": request.sampling.top_p,
            "max_tokens": request.sampling.max_tokens,
            "seed": request.sampling.seed,
            "response_format": {"type": "json_schema", "json_schema": {"name": "answer", "schema": request.schema}},
        }
        client, failing_since, pause = self._client, None, self.backoff_first_s
        while True:
            started = time.perf_counter()
            try:
                # The client's low-level post: chat.completions.create() first walks the whole body (base64
                # clips, the schema's enums) to transform typed dicts, which costs more CPU than the request.
                response = client.post("/chat/completions", body=body, cast_to=ChatCompletion)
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
            if self._closing.wait(min(pause, self.server_wait_s - waited)):
                raise BackendStopped(
                    f"request {request.id}: given up waiting for the server at {self.url}: the run is stopping"
                )
            pause = min(2 * pause, self.backoff_max_s)
        self._answering()
        choice, usage = response.choices[0], response.usage
        if choice.finish_reason == "length":
            log.warning(
                "request %s: the answer hit the %d-token limit before the JSON ended",
                request.id,
                request.sampling.max_tokens,
            )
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
        return (
            f"request {request.id}: the server at {self.url} failed after {self._client.max_retries} retries: "
            f"{_why(error)}"
        )

    def _waiting(self, fault: openai.APIError) -> None:
        """Says once per outage that requests are waiting for the server."""
        with self._outage_lock:
            if self._outage_since is None:
                self._outage_since = time.monotonic()
                log.warning(
                    "the server at %s does not answer (%s); waiting up to %g s for it, retrying with backoff",
                    self.url,
                    _why(fault),
                    self.server_wait_s,
                )

    def _answering(self) -> None:
        """Says once that the server answers again after an outage."""
        if self._outage_since is None:  # the usual case, without taking the lock
            return
        with self._outage_lock:
            if self._outage_since is not None:
                log.warning(
                    "the server at %s answers again after %.0f s", self.url, time.monotonic() - self._outage_since
                )
                self._outage_since = None

    def close(self) -> None:
        """Requests not yet sent are dropped, requests waiting for the server give up; the ones on the
        wire finish in their threads (at most timeout_s)."""
        self._closing.set()
        self._pool.shutdown(wait=False, cancel_futures=True)


def _why(error: openai.APIError) -> str:
    if isinstance(error, openai.APIStatusError):
        return f"HTTP {error.status_code} {error.message}"
    return f"{error.message} ({error.__cause__})" if error.__cause__ else error.message


def encode(request: Request) -> Request:
    """The episode's own images and clips as data URLs, made where the request is prepared (the
    stage's prefix is encoded once, by the backend, at its first request)."""
    return replace(
        request,
        messages=tuple(Message(m.role, tuple(_encoded(request.id, p) for p in m.content)) for m in request.messages),
    )


def chat_messages(messages: Sequence[Message], request_id: str = "") -> list[dict[str, Any]]:
    """Messages in the OpenAI chat format: images and clips inlined as data URLs (DataURL parts,
    made by `encode`, as they are); a message of text alone is one string."""
    chat: list[dict[str, Any]] = []
    for message in messages:
        content = [_inline(_encoded(request_id, part)) for part in message.content]
        if all(part["type"] == "text" for part in content):
            chat.append({"role": message.role, "content": "".join(part["text"] for part in content)})
        else:
            chat.append({"role": message.role, "content": content})
    return chat


def _encoded(request_id: str, part: Part) -> str | DataURL:
    """A message part with its image or clip (checked first) as a data URL."""
    if isinstance(part, Image):
        check_image(request_id, part)
        return DataURL("image", _data_url("image/png", _png(part.pixels)))
    if isinstance(part, Video):
        check_video(request_id, part)
        return DataURL("video", _data_url("video/mp4", lossless_mp4(part)))
    return part


def _inline(part: str | DataURL) -> dict[str, Any]:
    if isinstance(part, DataURL):
        return {"type": f"{part.kind}_url", f"{part.kind}_url": {"url": part.url}}
    return {"type": "text", "text": part}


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
