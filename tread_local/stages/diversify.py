"""Stage 3: first frame of each segment + its label -> k grounded paraphrases, one chosen."""

from __future__ import annotations

import random

from tread_local.backends.base import Answer, Image, Message, Request
from tread_local.episodes import Episode
from tread_local.labels import EpisodeLabels
from tread_local.prompts import load_prompt
from tread_local.schemas import json_schema, paraphrases_model
from tread_local.stages.base import StageContext, StageRunner, validate


class DiversifyStage(StageRunner):
    name = "diversify"

    def __init__(self, ctx: StageContext) -> None:
        super().__init__(ctx)
        self.prompt = load_prompt("diversify")
        self.prompt_sha256 = self.prompt.sha256
        self.k = ctx.config.diversify.k
        self.model = paraphrases_model(self.k)
        self.schema = json_schema(self.model)

    def ready(self, labels: EpisodeLabels) -> bool:
        return labels.finished("segment")

    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        assert labels.segments is not None
        firsts = episode.frames(self.ctx.camera, [s.start_frame for s in labels.segments])
        system = Message("system", (self.prompt.render_system(),))
        return [
            Request(
                self.request_id(episode, i),
                (system, Message("user", (Image(frame), self.prompt.render_user(label=seg.label, k=self.k)))),
                self.schema,
                self.ctx.sampling,
            )
            for i, (seg, frame) in enumerate(zip(labels.segments, firsts, strict=True))
        ]

    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        assert labels.segments is not None
        cfg = self.ctx.config.diversify
        for i, (seg, answer) in enumerate(zip(labels.segments, answers, strict=True)):
            seg.paraphrases = [p.strip() for p in validate(self.model, answer, episode, self.name).paraphrases]
            # The choice depends only on (seed, episode, sub-task), so reruns and resumes agree.
            rng = random.Random(f"{cfg.seed}/{episode.index}/{i}")
            seg.chosen = seg.paraphrases[0] if cfg.choose == "first" else rng.choice(seg.paraphrases)
