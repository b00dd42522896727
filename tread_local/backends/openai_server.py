"""An OpenAI-compatible server (vLLM's first; `tread serve` starts one): requests go out
concurrently, at most `concurrency` in flight, and the server batches them.

Answers are constrained with `response_format` json_schema (the request's own schema). Images
travel as PNG data URLs and videos as lossless H.264 (libx264rgb, rate = the clip's fps) data
URLs, so the server decodes exactly the pixels and the time axis the other engines see. Pixel
budgets and frame sampling are the server's settings (vLLM refuses per-request ones unless
started with --trust-request-mm-kwargs): `tread serve` sets the card's budgets and tells vLLM to
keep every frame sent; a server started otherwise uses its own.

Connection errors, timeouts, 429 and 5xx answers are retried with exponential backoff (the
`openai` client's); a request the server refuses (400, e.g. longer than the context) fails its
episode alone; a server that stays unreachable stops the run (finished episodes are kept).
"""

from __future__ import annotations

import base64
import io
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction
from typing import Any

import av
import numpy as np
import openai
from PIL import Image as PILImage

from tread_local.backends.base import Answer, Backend, BackendError, Request, Video
from tread_local.backends.qwen_inputs import conversation
from tread_local.cards import ModelCard

log = logging.getLogger(__name__)

DEFAULT_URL = "http://127.0.0.1:8000/v1"


class OpenAIServerBackend(Backend):
    name = "openai"

    def __init__(
        self,
        card: ModelCard,
        url: str = DEFAULT_URL,
        model: str | None = None,
        api_key: str = "EMPTY",
        concurrency: int = 8,
        timeout_s: float = 600.0,
        retries: int = 3,
    ) -> None:
        """`url`: the server's OpenAI API root (ending in /v1); `model`: the served model name
        (default: whichever of the card's name and weights the server serves); `concurrency`:
        requests in flight at once; `timeout_s`: per request; `retries`: after the first try."""
        if concurrency < 1:
            raise ValueError(f"concurrency must be at least 1, got {concurrency} (field 'backend.options.concurrency')")
        self.card = card
        self.url = url
        self.concurrency = concurrency
        self._client = openai.OpenAI(base_url=url, api_key=api_key, timeout=timeout_s, max_retries=retries)
        self.model = self._served_model(model)

    def _served_model(self, model: str | None) -> str:
        try:
            served = [m.id for m in self._client.models.list()]
        except openai.APIConnectionError as e:
            raise BackendError(
                f"no OpenAI-compatible server answers at {self.url} ({_why(e)}); start one with "
                f"`tread serve --card {self.card.name}` or set backend.options.url"
            ) from None
        except openai.APIStatusError as e:
            raise BackendError(f"the server at {self.url} refused to list its models: {_why(e)}") from None
        wanted = [model] if model else [self.card.name, self.card.weights, self.card.weights_path()]
        for name in wanted:
            if name in served:
                return name
        raise BackendError(
            f"the server at {self.url} serves {served}, not {' or '.join(map(repr, dict.fromkeys(wanted)))} "
            f"(card {self.card.name!r}); start it with `tread serve --card {self.card.name}`, or set "
            "backend.options.model to the served name if it is the same model"
        )

    def generate(self, requests: list[Request]) -> list[Answer]:
        if not requests:
            return []
        encoded: dict[int, str] = {}  # few-shot clips recur in every stage-2 request: encoded once per call
        messages = [chat_messages(request, encoded) for request in requests]
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(requests))) as pool:
            return list(pool.map(self._one, requests, messages))

    def _one(self, request: Request, messages: list[dict[str, Any]]) -> Answer:
        started = time.perf_counter()
        try:
            response = self._client.chat.completions.create(
                model=self.model,
                messages=messages,
                temperature=request.sampling.temperature,
                top_p=request.sampling.top_p,
                max_tokens=request.sampling.max_tokens,
                seed=request.sampling.seed,
                response_format={"type": "json_schema", "json_schema": {"name": "answer", "schema": request.schema}},
            )
        except openai.BadRequestError as e:  # this request only (too long, refused input)
            return Answer.refused(request.id, f"the server refused the request: {e.message}")
        except (openai.APIConnectionError, openai.APIStatusError) as e:
            raise BackendError(
                f"request {request.id}: the server at {self.url} failed after {self._client.max_retries} retries: {_why(e)}"
            ) from None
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
