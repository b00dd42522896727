"""Stage 3: first frame of each segment + its label -> k grounded paraphrases, one chosen; and, with
diversify.task_rephrasings > 0, the episode's first frame + its instruction -> that many rephrasings of the whole
instruction (D_L's task_aug rows)."""

from __future__ import annotations

import random

from tread_local.config import RunConfig
from tread_local.episodes import Episode
from tread_local.labels import EpisodeLabels
from tread_local.prompts import load_prompt
from tread_local.query import Answer, Image, Message, Request
from tread_local.repair import Repair, RepairRejected, repair_paraphrases
from tread_local.schemas import json_schema, paraphrases_model
from tread_local.stages.base import AnswerRejected, Ask, StageContext, StageRunner, validate, with_templates

REPHRASE_PROMPT = "rephrase"  # prompts/rephrase/: the whole instruction's rephrasings
TASK = -1  # a Repair's `subtask` for the whole instruction's rephrasings


class DiversifyStage(StageRunner):
    name = "diversify"
    settings_fields = ("diversify.k", "diversify.choose", "diversify.seed", "retry.temperature")

    def __init__(self, ctx: StageContext) -> None:
        super().__init__(ctx)
        self.prompt = load_prompt(self.name, ctx.config.prompts)
        self.k = ctx.config.diversify.k
        self.model = paraphrases_model(self.k)
        self.schema = json_schema(self.model)
        self.prefix = (Message("system", (self.prompt.render_system(),)),)
        self.rephrasings = ctx.config.diversify.task_rephrasings
        if self.rephrasings:
            self.rephrase = Ask.of(REPHRASE_PROMPT, paraphrases_model(self.rephrasings), ctx.config)

    @classmethod
    def settings_read(cls, config: RunConfig) -> tuple[str, ...]:
        rephrase = ("diversify.task_rephrasings",) if config.diversify.task_rephrasings else ()
        return cls.settings_fields + rephrase

    @classmethod
    def prompt_sha256(cls, config: RunConfig) -> str:
        """Of the paraphrase templates, and of the rephrasing ones where they are asked."""
        own = super().prompt_sha256(config)
        return with_templates(own, REPHRASE_PROMPT, config) if config.diversify.task_rephrasings else own

    def ready(self, labels: EpisodeLabels) -> bool:
        return labels.finished("segment")

    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        assert labels.segments is not None
        requests = self.segment_requests(episode, labels, [self.k] * len(labels.segments))
        if self.rephrasings:
            (first,) = episode.frames(self.ctx.camera, [0])
            text = self.rephrase.prompt.render_user(instruction=labels.task_text, k=self.rephrasings)
            requests.append(
                Request(
                    self.request_id(episode, len(requests)),
                    (Message("user", (Image(first), text)),),
                    self.rephrase.schema,
                    self.ctx.sampling,
                    self.rephrase.prefix,
                )
            )
        return requests

    def segment_requests(self, episode: Episode, labels: EpisodeLabels, counts: list[int]) -> list[Request]:
        """The requests for each segment's paraphrases, asking counts[i] of segment i (the run asks
        k; a fine-tuning example asks as many as its labels hold)."""
        assert labels.segments is not None
        firsts = episode.frames(self.ctx.camera, [s.start_frame for s in labels.segments])
        return [
            Request(
                self.request_id(episode, i),
                (Message("user", (Image(frame), self.prompt.render_user(label=seg.label, k=k))),),
                self.schema if k == self.k else json_schema(paraphrases_model(k)),
                self.ctx.sampling,
                self.prefix,
            )
            for i, (seg, frame, k) in enumerate(zip(labels.segments, firsts, counts, strict=True))
        ]

    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        assert labels.segments is not None
        cfg = self.ctx.config.diversify
        kept: list[list[str]] = []
        repairs: list[Repair] = []
        rephrased: list[str] = []
        if self.rephrasings:
            *answers, last = answers
            rephrased, dropped = self._checked(
                self.rephrase.model, last, episode, labels.task_text, TASK, "rephrasings of the instruction"
            )
            repairs.extend(dropped)
        for i, (seg, answer) in enumerate(
            zip(labels.segments, answers, strict=True)
        ):  # all checked before any is stored
            good, dropped = self._checked(self.model, answer, episode, seg.label, i, f"paraphrases of segment {i}")
            kept.append(good)
            repairs.extend(dropped)
        for i, (seg, paraphrases) in enumerate(zip(labels.segments, kept, strict=True)):
            seg.paraphrases = paraphrases
            # The choice depends only on (seed, episode, sub-task), so reruns and resumes agree.
            rng = random.Random(f"{cfg.seed}/{episode.index}/{i}")
            seg.chosen = paraphrases[0] if cfg.choose == "first" else rng.choice(paraphrases)
        labels.task_paraphrases = rephrased
        labels.repairs.extend(repairs)

    def _checked(
        self, model: type, answer: Answer, episode: Episode, text: str, subtask: int, what: str
    ) -> tuple[list[str], list[Repair]]:
        """The paraphrases of `text` an answer gives, less those the written rules drop; AnswerRejected if none."""
        paraphrases = list(validate(model, answer, episode, self.name).paraphrases)
        try:
            return repair_paraphrases(text, paraphrases, subtask=subtask)
        except RepairRejected as e:
            raise AnswerRejected(f"{episode.source}: episode {episode.index}: {what} rejected: {e}") from None
