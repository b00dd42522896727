"""What every stage shares: the run context, the stage interface, answer validation."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from pydantic import BaseModel, ValidationError

from tread_local.backends.base import Answer, Message, Request, SamplingSettings
from tread_local.cards import ModelCard
from tread_local.config import RunConfig
from tread_local.episodes import Episode
from tread_local.labels import EpisodeLabels, Stage


class StageError(ValueError):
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
    prompt_sha256: str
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


def validate(model: type[BaseModel], answer: Answer, episode: Episode, stage: str, context: dict[str, object] | None = None) -> BaseModel:
    try:
        return model.model_validate_json(answer.text, context=context)
    except ValidationError as e:
        err = e.errors()[0]
        field = ".".join(map(str, err["loc"])) or "(answer)"
        raise AnswerRejected(
            f"{episode.source}: episode {episode.index}: {stage} answer invalid at field '{field}': "
            f"{err['msg']} (answer: {answer.text[:200]!r})"
        ) from None
