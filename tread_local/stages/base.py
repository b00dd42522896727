"""What every stage shares: the run context, the stage interface, answer validation."""

from __future__ import annotations

import hashlib
import json
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel, ValidationError

from tread_local.cards import ModelCard
from tread_local.config import RunConfig, dotted_parent
from tread_local.episodes import Episode
from tread_local.errors import TreadError, field_name
from tread_local.labels import EpisodeLabels, Stage
from tread_local.prompts import PromptTemplate, load_prompt
from tread_local.query import Answer, Message, Request, SamplingSettings
from tread_local.schemas import json_schema


class StageError(TreadError, ValueError):
    """An answer that cannot be used for one episode; the episode is marked failed with this message."""


class AnswerRejected(StageError):
    """An answer that breaks the schema or a written rule with no repair (see repair.py): the
    runner sends the episode's requests once more with another seed, then fails the episode."""


@dataclass(frozen=True)
class StageContext:
    config: RunConfig
    card: ModelCard  # with any weights override applied
    camera: str
    sampling: SamplingSettings  # the card's defaults with the config's overrides


class StageRunner(ABC):
    name: Stage
    # The run settings (dotted RunConfig fields) that the stage's requests or rules read, besides
    # the prompt, the model card, the sampling and the camera, which every stage depends on.
    settings_fields: ClassVar[tuple[str, ...]]
    # The fixed opening of every request of the stage (system prompt, few-shot turns): first in
    # the prompt so that engines with prefix caching reuse it; one object, shared by every request.
    prefix: tuple[Message, ...] = ()

    def __init__(self, ctx: StageContext) -> None:
        self.ctx = ctx

    def ready(self, labels: EpisodeLabels) -> bool:
        """Whether the earlier stages this one needs have finished for the episode."""
        return True

    @abstractmethod
    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        """The requests this stage sends for one episode (raises EpisodeError on bad input). Changes
        nothing: it runs in the preparation workers, on a copy of the labels."""

    @abstractmethod
    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        """Store the validated answers in `labels`. Raises AnswerRejected (or StageError for what a
        retry cannot change) before changing anything, so that the retry's answers start afresh."""

    def request_id(self, episode: Episode, i: int = 0) -> str:
        return f"{self.name}/{episode.index}/{i}"

    @classmethod
    def settings_read(cls, config: RunConfig) -> tuple[str, ...]:
        """The settings_fields the stage reads under `config` (an optional request's settings only where it is on)."""
        return cls.settings_fields

    @classmethod
    def prompt_sha256(cls, config: RunConfig) -> str:
        """Of the stage's prompt templates (and whatever else the stage shows the model every time)."""
        return load_prompt(cls.name, config.prompts).sha256


@dataclass(frozen=True)
class Ask:
    """One more kind of request a stage sends where a setting turns it on: its templates (prompts/<folder>/), the
    pydantic model of its answer and the JSON schema made from it, and its fixed opening (the system prompt)."""

    prompt: PromptTemplate
    model: type[BaseModel]
    schema: dict[str, Any]
    prefix: tuple[Message, ...]

    @classmethod
    def of(cls, folder: str, model: type[BaseModel], config: RunConfig) -> Ask:
        prompt = load_prompt(folder, config.prompts)
        return cls(prompt, model, json_schema(model), (Message("system", (prompt.render_system(),)),))


def with_templates(sha256: str, folder: str, config: RunConfig) -> str:
    """A stage's prompt hash combined with that of prompts/<folder>/ (the templates of an Ask it sends)."""
    return hashlib.sha256((sha256 + load_prompt(folder, config.prompts).sha256).encode()).hexdigest()


@dataclass(frozen=True)
class StageSettings:
    """What decides a stage's labels besides the episode, as its provenance records them: a
    finished stage whose fingerprint differs from the run's is redone (tread_local/runner.py)."""

    prompt_sha256: str
    settings: dict[str, Any]  # the camera and the stage's settings_fields, by dotted name
    fingerprint: str  # sha256 of these, the model's identity and the sampling


def stage_settings(stage: type[StageRunner], ctx: StageContext, model_identity: dict[str, Any]) -> StageSettings:
    config = ctx.config.model_dump(mode="json")
    settings: dict[str, Any] = {"camera": ctx.camera}
    for name in stage.settings_read(ctx.config):
        node, leaf = dotted_parent(config, name)
        assert node is not None, f"{stage.name}: no setting {name!r}"
        settings[name] = node[leaf]
    prompt = stage.prompt_sha256(ctx.config)
    decides = {
        "prompt": prompt,
        "settings": settings,
        "model": model_identity,
        "sampling": ctx.sampling.model_dump(mode="json"),
    }
    fingerprint = hashlib.sha256(json.dumps(decides, sort_keys=True).encode()).hexdigest()
    return StageSettings(prompt, settings, fingerprint)


def validate(
    model: type[BaseModel], answer: Answer, episode: Episode, stage: str, context: dict[str, object] | None = None
) -> BaseModel:
    try:
        return model.model_validate_json(answer.text, context=context)
    except ValidationError as e:
        err = e.errors()[0]
        field = field_name(err["loc"]) or "(answer)"
        raise AnswerRejected(
            f"{episode.source}: episode {episode.index}: {stage} answer invalid at field '{field}': "
            f"{err['msg']} (answer: {answer.text[:200]!r})"
        ) from None
