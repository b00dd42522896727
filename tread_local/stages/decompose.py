"""Stage 1: instruction + first frame -> ordered sub-task labels."""

from __future__ import annotations

from tread_local.backends.base import Answer, Image, Message, Request
from tread_local.episodes import Episode, EpisodeError
from tread_local.labels import EpisodeLabels
from tread_local.prompts import load_prompt
from tread_local.repair import RepairRejected, max_subtasks, min_frames, repair_plan
from tread_local.schemas import json_schema, plan_model
from tread_local.stages.base import AnswerRejected, StageContext, StageRunner, validate


class DecomposeStage(StageRunner):
    name = "decompose"
    settings_fields = ("decompose.max_subtasks", "segment.min_segment_s", "retry.temperature")

    def __init__(self, ctx: StageContext) -> None:
        super().__init__(ctx)
        self.prompt = load_prompt(self.name, ctx.config.prompts)
        self.model = plan_model(ctx.config.decompose.max_subtasks)
        self.schema = json_schema(self.model)
        self.prefix = (Message("system", (self.prompt.render_system(),)),)

    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        if episode.unreadable:
            raise EpisodeError(episode.unreadable)
        if not episode.instruction.strip():
            raise EpisodeError(f"{episode.source}: episode {episode.index}: field 'task': no instruction to decompose")
        firsts = episode.check(min_frames(self.ctx.config.segment.min_segment_s, episode.fps))
        if self.ctx.camera not in firsts:
            raise episode.unknown_camera(self.ctx.camera)
        first = firsts[self.ctx.camera]
        text = self.prompt.render_user(
            instruction=episode.instruction, max_subtasks=self.ctx.config.decompose.max_subtasks
        )
        messages = (Message("user", (Image(first), text)),)
        return [Request(self.request_id(episode), messages, self.schema, self.ctx.sampling, self.prefix)]

    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        answer = validate(self.model, answers[0], episode, self.name)
        capacity = max_subtasks(episode.length, min_frames(self.ctx.config.segment.min_segment_s, episode.fps))
        try:
            plan, repairs = repair_plan(list(answer.subtasks), capacity=capacity)
        except RepairRejected as e:
            raise AnswerRejected(f"{episode.source}: episode {episode.index}: plan rejected: {e}") from None
        labels.plan = plan
        labels.repairs.extend(repairs)
