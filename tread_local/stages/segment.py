"""Stage 2: episode video (or contact sheets of its frames, segment.input: sheets) + the stage-1 plan, after
few-shot examples shown the same way -> start/end seconds per sub-task."""

from __future__ import annotations

import hashlib
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tread_local.config import RefineSection, RunConfig
from tread_local.episodes import Episode
from tread_local.errors import ConfigError, MissingInput, first_problem
from tread_local.kinematics import REFINE_RULE, events, refine_starts, signals
from tread_local.labels import EpisodeLabels, Segment
from tread_local.prompts import load_prompt
from tread_local.query import Answer, Image, Message, Request, Video
from tread_local.repair import (
    FrameRange,
    Repair,
    RepairRejected,
    frame_to_seconds,
    min_frames,
    repair_segments,
)
from tread_local.schemas import (
    segmentation_json,
    segmentation_model,
    segmentation_schema,
    segmentation_times,
)
from tread_local.sheets import episode_sheets, sheet_indices
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.stages.base import AnswerRejected, StageContext, StageRunner, validate
from tread_local.video import VideoSampling, episode_video, sample_indices

SHEETS_PROMPT = "segment_sheets"  # prompts/segment_sheets/: the templates for contact sheets


class FewShotExample(BaseModel):
    model_config = ConfigDict(extra="forbid")

    episode: int  # episode index in the few-shot dataset
    plan: list[str] = Field(min_length=1)
    segments: list[tuple[float, float]]  # start/end seconds per sub-task, plan order

    @model_validator(mode="after")
    def _same_length(self) -> FewShotExample:
        if len(self.plan) != len(self.segments):
            raise ValueError(f"plan has {len(self.plan)} sub-tasks but segments has {len(self.segments)}")
        return self


class FewShotSet(BaseModel):
    """A YAML file of worked examples: episodes of a LeRobot dataset with known segments."""

    model_config = ConfigDict(extra="forbid")

    dataset: Path  # relative paths resolve against the YAML file's folder
    camera: str | None = None
    examples: list[FewShotExample]


def load_few_shot(path: Path) -> tuple[FewShotSet, str]:
    """The parsed few-shot set and the sha256 of its file."""
    try:
        raw = path.read_bytes()
        fs = FewShotSet.model_validate(yaml.safe_load(raw))
    except FileNotFoundError:
        raise MissingInput(f"{path}: few-shot file not found (field 'segment.few_shot')") from None
    except ValidationError as e:
        raise ConfigError(first_problem(e, str(path))) from None
    if not fs.dataset.is_absolute():
        fs.dataset = path.parent / fs.dataset
    return fs, hashlib.sha256(raw).hexdigest()


class SegmentStage(StageRunner):
    name = "segment"
    settings_fields = (
        "segment.time_resolution_s",
        "segment.min_segment_s",
        "refine.kinematic",
        "refine.window_s",
        "refine.state",
        "retry.temperature",
    )

    def __init__(self, ctx: StageContext) -> None:
        super().__init__(ctx)
        self.sheets = ctx.config.segment.sheets if ctx.config.segment.input == "sheets" else None
        self.prompt = load_prompt(self.prompt_folder(ctx.config), ctx.config.prompts)
        few_shot, _ = load_few_shot(ctx.config.segment.few_shot)
        if self.sheets is None and len(few_shot.examples) + 1 > ctx.card.media_per_prompt.videos:
            raise ConfigError(
                f"{ctx.config.segment.few_shot}: {len(few_shot.examples)} examples and the query make "
                f"{len(few_shot.examples) + 1} videos per prompt, but card {ctx.card.name!r} allows "
                f"{ctx.card.media_per_prompt.videos} (field 'media_per_prompt.videos' of the card)"
            )
        # Fixed instructions and worked examples come first, identical for every episode, so
        # engines with prefix caching reuse them; the episode's own video and text come last.
        prefix: tuple[Message, ...] = (Message("system", (self.prompt.render_system(),)),)
        if few_shot.examples:
            by_index = {ep.index: ep for ep in open_lerobot_v3(few_shot.dataset, few_shot.camera)}
            for ex in few_shot.examples:
                if ex.episode not in by_index:
                    raise ConfigError(
                        f"{ctx.config.segment.few_shot}: example episode {ex.episode} not in {few_shot.dataset}"
                    )
                ep = by_index[ex.episode]
                turn = self._user_turn(ep, ex.plan, ep.cameras[0], ep.instruction)  # cameras[0]: few_shot.camera
                prefix += (turn, Message("assistant", (segmentation_json(ex.plan, ex.segments),)))
        self.prefix = prefix
        if self.sheets is not None:
            left = ctx.card.media_per_prompt.images - sum(
                isinstance(part, Image) for message in prefix for part in message.content
            )
            if left < self.sheets.max_sheets:  # the images a query may still add
                raise ConfigError(
                    f"{ctx.config.segment.few_shot}: the few-shot examples' contact sheets and up to "
                    f"{self.sheets.max_sheets} of the query (field 'segment.sheets.max_sheets') make more images per "
                    f"prompt than card {ctx.card.name!r} allows ({ctx.card.media_per_prompt.images}, field "
                    "'media_per_prompt.images' of the card)"
                )

    @classmethod
    def prompt_folder(cls, config: RunConfig) -> str:
        return SHEETS_PROMPT if config.segment.input == "sheets" else cls.name

    @classmethod
    def settings_read(cls, config: RunConfig) -> tuple[str, ...]:
        sheets = ("segment.input", "segment.sheets") if config.segment.input == "sheets" else ()
        return cls.settings_fields + sheets

    @classmethod
    def prompt_sha256(cls, config: RunConfig) -> str:
        """Of the templates (the contact sheets' where those are shown) and the few-shot file (whose examples every
        request shows)."""
        _, few_shot_sha = load_few_shot(config.segment.few_shot)
        templates = load_prompt(cls.prompt_folder(config), config.prompts).sha256
        return hashlib.sha256((templates + few_shot_sha).encode()).hexdigest()

    def ready(self, labels: EpisodeLabels) -> bool:
        return labels.finished("decompose")

    def _user_turn(self, episode: Episode, plan: list[str], camera: str, task: str) -> Message:
        media, _ = self._shown(episode, camera)
        text = self.prompt.render_user(duration=episode.duration, instruction=task, plan=plan)
        return Message("user", (*media, text))

    def _shown(self, episode: Episode, camera: str) -> tuple[tuple[Video | Image, ...], VideoSampling]:
        """What the model sees of an episode: the card's video of it, or its contact sheets."""
        if self.sheets is None:
            video, sampling = episode_video(episode, camera, self.ctx.card.video)
            return (video,), sampling
        return episode_sheets(episode, camera, self.sheets)

    def _sampling(self, episode: Episode) -> VideoSampling:
        """What `requests` showed of the episode, without decoding it."""
        if self.sheets is None:
            return sample_indices(episode.length, episode.fps, self.ctx.card.video)[1]
        return sheet_indices(episode.length, episode.fps, self.sheets)[1]

    def requests(self, episode: Episode, labels: EpisodeLabels) -> list[Request]:
        assert labels.plan is not None
        schema = segmentation_schema(labels.plan, episode.duration, self.ctx.config.segment.time_resolution_s)
        turn = self._user_turn(episode, labels.plan, self.ctx.camera, labels.task_text)
        return [Request(self.request_id(episode), (turn,), schema, self.ctx.sampling, self.prefix)]

    def apply(self, episode: Episode, labels: EpisodeLabels, answers: list[Answer]) -> None:
        assert labels.plan is not None
        model = segmentation_model(len(labels.plan), episode.duration, self.ctx.config.segment.time_resolution_s)
        answer = validate(model, answers[0], episode, self.name, context={"plan": labels.plan})
        times = segmentation_times(answer)
        shortest = min_frames(self.ctx.config.segment.min_segment_s, episode.fps)
        try:
            ranges, repairs = repair_segments(times, fps=episode.fps, length=episode.length, min_frames=shortest)
        except RepairRejected as e:
            raise AnswerRejected(f"{episode.source}: episode {episode.index}: segments rejected: {e}") from None
        if self.ctx.config.refine.kinematic:
            ranges, snapped = kinematic_refinement(ranges, episode, self.ctx.config.refine, shortest)
            repairs = repairs + snapped
        labels.answered_times = times
        labels.video = self._sampling(episode)
        labels.repairs.extend(repairs)
        labels.segments = [
            Segment(
                label=labels.plan[r.subtask],
                start_s=frame_to_seconds(r.start, episode.fps),
                end_s=frame_to_seconds(r.end, episode.fps),
                start_frame=r.start,
                end_frame=r.end,
            )
            for r in ranges
        ]


def kinematic_refinement(
    ranges: list[FrameRange], episode: Episode, refine: RefineSection, shortest: int
) -> tuple[list[FrameRange], list[Repair]]:
    """refine.kinematic: the repaired ranges with their boundaries moved to the episode's gripper events
    within refine.window_s (tread_local/kinematics/refine.py), each move a recorded repair."""
    sig = signals(episode.arrays(), episode.fps, refine.state, f"{episode.source}: episode {episode.index}")
    starts, snaps = refine_starts(
        [r.start for r in ranges],
        events(sig, episode.length),
        fps=episode.fps,
        length=episode.length,
        window_s=refine.window_s,
        min_frames=shortest,
    )
    ends = [*starts[1:], episode.length]
    refined = [FrameRange(r.subtask, s, e) for r, s, e in zip(ranges, starts, ends, strict=True)]
    repairs = [
        Repair(
            stage="segment",
            rule=REFINE_RULE,
            subtask=ranges[s.boundary].subtask,
            detail=f"start frame {s.old} -> {s.new} ({s.kind})",
        )
        for s in snaps
    ]
    return refined, repairs
