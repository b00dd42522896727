"""The one backend interface: a batch of requests in, one answer per request out.

Stages build `Request`s; engines (transformers, vLLM, an OpenAI-compatible server) turn them
into text. Each engine lives in its own module and is found through `registry.get_backend`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SamplingSettings(BaseModel):
    """Decoding settings of one request. temperature 0 means greedy."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    temperature: float = Field(0.0, ge=0.0, le=2.0)
    top_p: float = Field(1.0, gt=0.0, le=1.0)
    max_tokens: int = Field(512, ge=1, le=32768)
    seed: int = 0


@dataclass(frozen=True)
class Image:
    """One still image, uint8 RGB (H, W, 3)."""

    pixels: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Video:
    """Frames sampled from an episode for the VLM.

    `frames` are uint8 RGB (N, H, W, 3); `frame_indices` are their positions in the source
    episode; `fps` is the sampling rate of `frames` (what the model's time axis uses);
    `source_fps` and `total_frames` describe the episode they were taken from.
    """

    frames: np.ndarray = field(repr=False)
    frame_indices: tuple[int, ...]
    fps: float
    source_fps: float
    total_frames: int

    @property
    def duration(self) -> float:
        return self.total_frames / self.source_fps


Part = str | Image | Video


@dataclass(frozen=True)
class Message:
    role: Literal["system", "user", "assistant"]
    content: tuple[Part, ...]


@dataclass(frozen=True)
class Request:
    """One VLM query: a chat, the JSON schema the answer must follow, and sampling settings."""

    id: str
    messages: tuple[Message, ...]
    schema: dict[str, Any]
    sampling: SamplingSettings


@dataclass(frozen=True)
class Answer:
    """An engine's answer to one request, or why that one request could not be answered
    (`error`, e.g. a prompt longer than the context): its episode fails, the others go on."""

    request_id: str
    text: str  # the raw answer; stages validate it with the pydantic model the schema came from
    prompt_tokens: int
    completion_tokens: int
    seconds: float  # wall time this answer took (for a batch: the batch's time shared out)
    cached_tokens: int = 0  # prompt tokens served from the engine's prefix cache, where it reports them
    error: str | None = None

    @classmethod
    def refused(cls, request_id: str, error: str, prompt_tokens: int = 0) -> Answer:
        return cls(request_id, "", prompt_tokens, 0, 0.0, error=error)


# on_answer(position of the request in the call's list, its answer)
AnswerCallback = Callable[[int, Answer], None]


class BackendError(RuntimeError):
    """The engine cannot answer at all (load failure, server down, a malformed request...)."""


class BackendStopped(BackendError):
    """The engine stopped answering part-way (a server down for longer than it is waited for, an
    engine process that died): nothing is wrong with the run, the same command resumes it."""


class Backend(ABC):
    """An engine that answers requests. Subclasses take the model card and backend settings."""

    name: str

    @abstractmethod
    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        """Answer every request, in order. Engines may batch or run them concurrently.

        `on_answer(i, answer)`, if given, is called as soon as each answer is ready (refusals
        included), with the request's position `i` in `requests`: once per request, in the order
        the answers arrive, always from the thread that called `generate`. The return value is
        still the full list in request order. Callers use it to keep every answer that arrived
        when a later one makes the call raise (BackendError) or the process is killed."""

    def close(self) -> None:  # noqa: B027 - engines without resources need nothing here
        """Release the engine's resources."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
