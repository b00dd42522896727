"""What a stage asks the VLM and what comes back: the request vocabulary every layer speaks.

A `Request` is a chat (`Message`s of text, `Image`s and `Video`s), the JSON schema its answer must
follow and its `SamplingSettings`; an `Answer` is the engine's text for it. Stages build requests,
the cache and budget read them, engines (tread_local/backends/) answer them.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class DataURL:
    """An image or video already encoded for an OpenAI-compatible server (a `data:` URL), made where
    the request was prepared (a worker process) so that the engine's process only sends it."""

    kind: Literal["image", "video"]
    url: str = field(repr=False)


Part = str | Image | Video | DataURL


@dataclass(frozen=True)
class Message:
    role: Literal["system", "user", "assistant"]
    content: tuple[Part, ...]


@dataclass(frozen=True)
class Request:
    """One VLM query: a chat, the JSON schema the answer must follow, and sampling settings.

    The chat is `prefix + messages`: `prefix` is the stage's fixed opening (system prompt, few-shot
    turns), the same object for every request of a stage, so that it is decoded, hashed, encoded and
    shipped between processes once, not per request; `messages` is the episode's own part."""

    id: str
    messages: tuple[Message, ...]
    schema: dict[str, Any]
    sampling: SamplingSettings
    prefix: tuple[Message, ...] = ()

    @property
    def chat(self) -> tuple[Message, ...]:
        return self.prefix + self.messages


@dataclass(frozen=True)
class Answer:
    """An engine's answer to one request, or why that one request could not be answered
    (`error`, e.g. a prompt longer than the context): its episode fails, the others go on."""

    request_id: str
    text: str  # the raw answer; stages validate it with the pydantic model the schema came from
    prompt_tokens: int
    completion_tokens: int
    # The engine time this answer took up: its share of one of the backend's `capacity` slots (a
    # batch's time shared out among its requests; 0 for answers from the request cache).
    seconds: float
    cached_tokens: int = 0  # prompt tokens served from the engine's prefix cache, where it reports them
    error: str | None = None

    @classmethod
    def refused(cls, request_id: str, error: str, prompt_tokens: int = 0) -> Answer:
        return cls(request_id, "", prompt_tokens, 0, 0.0, error=error)
