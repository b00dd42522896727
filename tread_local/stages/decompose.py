"""Stage 1: instruction + first frame -> ordered sub-task labels; or, with decompose.derive_task, where the
instruction says nothing (empty, too short, a placeholder): the episode's video -> the task it shows and its
sub-task labels, in one answer."""

from __future__ import annotations

from tread_local.config import RunConfig
from tread_local.episodes import Episode, EpisodeError
from tread_local.labels import EpisodeLabels
from tread_local.prompts import load_prompt
from tread_local.query import Answer, Image, Message, Request
from tread_local.repair import RepairRejected, max_subtasks, min_frames, repair_plan
from tread_local.schemas import derived_plan_model, json_schema, plan_model
from tread_local.stages.base import AnswerRejected, Ask, StageContext, StageRunner, validate, with_templates
from tread_local.video import episode_video

DERIVE_PROMPT = "decompose_derive"  # prompts/decompose_derive/: the task said from the video
# Instructions that name no task (lerobot-annotate's list, plan_subtasks_memory.py), compared case-blind.
PLACEHOLDERS = frozenset({"debug", "test", "tbd", "todo", "n/a", "na", "untitled", "unnamed", "default", "placeholder"})


class DecomposeStage(StageRunner):
    name = "decompose"
    settings_fields = ("decompose.max_subtasks", "segment.min_segment_s", "retry.temperature")

    def __init__(self, ctx: StageContext) -> None:
        super().__init__(ctx)
        cfg = ctx.config.decompose
        self.prompt = load_prompt(self.name, ctx.config.prompts)
        self.model = plan_model(cfg.max_subtasks)
        self.schema = json_schema(self.model)
        self.prefix = (Message("system", (self.prompt.render_system(),)),)
        if cfg.derive_task != "off":
            self.derive = Ask.of(DERIVE_PROMPT, derived_plan_model(cfg.max_subtasks), ctx.config)

    @classmethod
    def settings_read(cls, config: RunConfig) -> tuple[str, ...]:
        derive = (
            ("decompose.derive_task", "decompose.derive_min_words") if config.decompose.derive_task != "off" else ()
        )
        return cls.settings_fields + derive

    @classmethod
    def prompt_sha256(cls, config: RunConfig) -> str:
        """Of the plan templates, and of the derivation ones where tasks may be derived."""
        own = super().prompt_sha256(config)
        return own if config.decompose.derive_task == "off" else with_templates(own, DERIVE_PROMPT, config)

    def derives(self, instruction: str) -> bool:
        """Whether stage 1 says the episode's task from its video rather than take its instruction."""
        cfg = self.ctx.config.decompose
        text = instruction.strip()
        if cfg.derive_task == "always":
            return True
        short = len(text.split()) < cfg.derive_min_words or text.casefold() in PLACEHOLDERS
        return cfg.derive_task == "if_short" and short

    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        if episode.unreadable:
            raise EpisodeError(episode.unreadable)
        derive = self.derives(episode.instruction)
        if not derive and not episode.instruction.strip():
            raise EpisodeError(
                f"{episode.source}: episode {episode.index}: field 'task': no instruction to decompose "
                "(decompose.derive_task: if_short says the task from the video)"
            )
        firsts = episode.check(min_frames(self.ctx.config.segment.min_segment_s, episode.fps))
        if self.ctx.camera not in firsts:
            raise episode.unknown_camera(self.ctx.camera)
        cfg = self.ctx.config.decompose
        if derive:
            video, _ = episode_video(episode, self.ctx.camera, self.ctx.card.video)
            text = self.derive.prompt.render_user(
                instruction=episode.instruction.strip(), duration=episode.duration, max_subtasks=cfg.max_subtasks
            )
            messages = (Message("user", (video, text)),)
            return [
                Request(self.request_id(episode), messages, self.derive.schema, self.ctx.sampling, self.derive.prefix)
            ]
        text = self.prompt.render_user(instruction=episode.instruction, max_subtasks=cfg.max_subtasks)
        messages = (Message("user", (Image(firsts[self.ctx.camera]), text)),)
        return [Request(self.request_id(episode), messages, self.schema, self.ctx.sampling, self.prefix)]

    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        derive = self.derives(episode.instruction)
        answer = validate(self.derive.model if derive else self.model, answers[0], episode, self.name)
        capacity = max_subtasks(episode.length, min_frames(self.ctx.config.segment.min_segment_s, episode.fps))
        try:
            plan, repairs = repair_plan(list(answer.subtasks), capacity=capacity)
        except RepairRejected as e:
            raise AnswerRejected(f"{episode.source}: episode {episode.index}: plan rejected: {e}") from None
        labels.plan = plan
        labels.task = answer.task if derive else None
        labels.repairs.extend(repairs)
