"""Supervised examples for fine-tuning the VLM, rendered exactly as inference renders its requests.

An example is a stage's own `Request` (built by the stage's `requests`, so the same templates,
few-shot turns, frames and pixel budgets) and the answer that stage would have accepted: the JSON
of the labels' final values, validated by the stage's answer schema and passed through the stage's
own `apply`. A captions JSONL adds captioning examples: the request the caption prompt
(prompts/caption/) makes of the image or video clip, answered with the caption as the `Caption`
schema writes it. `encode` turns an example into token ids with `qwen_inputs`, as the transformers
engine does; the answer tokens (and the end of turn) are the only ones with a loss.
"""

from __future__ import annotations

import bisect
import json
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
import torch
from PIL import Image as PILImage
from pydantic import BaseModel, ConfigDict, ValidationError

from tread_local.backends.base import BackendError
from tread_local.backends.qwen_inputs import conversation, model_inputs, prompt_text
from tread_local.cards import ModelCard
from tread_local.config import RunConfig
from tread_local.engine import run_sampling
from tread_local.episodes import Episode, EpisodeError, FrameReader
from tread_local.errors import TreadError, first_problem
from tread_local.eval.ground_truth import load_ground_truth
from tread_local.formats.lerobot_v3 import DatasetError
from tread_local.formats.lerobot_v3.video import decode_nearest
from tread_local.labels import (
    STAGES,
    EpisodeLabels,
    LabelsError,
    Segment,
    Stage,
    read_labels,
)
from tread_local.prompts import PromptTemplate, load_prompt
from tread_local.query import Answer, Image, Message, Part, Request, Video
from tread_local.repair import RepairRejected, repair_paraphrases
from tread_local.schemas import (
    Caption,
    json_schema,
    paraphrases_model,
    segmentation_json,
    time_grid,
)
from tread_local.sources import config_source, run_camera
from tread_local.stages import make_stages
from tread_local.stages.base import StageContext, StageError, validate
from tread_local.stages.decompose import DecomposeStage
from tread_local.stages.diversify import DiversifyStage
from tread_local.stages.segment import SegmentStage
from tread_local.video import episode_video

IGNORE = -100  # the label of tokens without a loss (torch's cross-entropy ignore_index)


class FinetuneDataError(TreadError, ValueError):
    """Training data that cannot be built; raised before any model is loaded or trained."""


@dataclass(frozen=True)
class Example:
    id: str  # the stage's request id: "<stage>/<episode index>/<i>"; a caption's: "caption/<line number>/0"
    stage: Stage | Literal["caption"]  # the stage that sends the request, or "caption" (a captions JSONL line)
    episode: int  # the episode index; a caption's line number. The eval split holds these out whole
    request: Request  # exactly what inference sends for it
    answer: str  # the JSON the stage would have accepted (compact, as the constrained decoder writes it)


@dataclass(frozen=True)
class ExampleSet:
    examples: list[Example]
    skipped: list[tuple[str, str]]  # (example id, why): label values no schema-valid answer can say
    episodes: list[int]  # the done episodes the examples come from (none for captions)


def labels_examples(labels_path: Path, run: RunConfig, card: ModelCard, stages: Sequence[Stage] = STAGES) -> ExampleSet:
    """Examples from the done episodes of a labels.jsonl over the run's source dataset `run.dataset`,
    with the run's stage settings (few-shot set, k, max_subtasks, time grid, camera) and the card's
    video and pixel settings. Every frame is read here, so missing media fail now."""
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise FinetuneDataError(f"field 'data.stages': {unknown or 'empty'}; choose from {', '.join(STAGES)}")
    if not labels_path.is_file():
        raise FinetuneDataError(f"{labels_path}: labels file not found")
    try:
        records = read_labels(labels_path)
    except LabelsError as e:
        raise FinetuneDataError(str(e)) from None
    done = [r for i, r in sorted(records.items()) if r.status == "done"]
    if not done:
        counts = {s: sum(r.status == s for r in records.values()) for s in ("pending", "failed")}
        raise FinetuneDataError(
            f"{labels_path}: no done episodes to train on ({len(records)} records: {counts['pending']} pending, "
            f"{counts['failed']} failed); finish a relabel run (tread relabel) first"
        )
    try:
        source = config_source(run)  # once per fine-tune
        by_index = {ep.index: ep for ep in source.episodes(run.camera, run.output_dir)}
    except (DatasetError, EpisodeError, OSError) as e:
        raise FinetuneDataError(f"source dataset of {labels_path}: {e}") from None
    if not by_index:
        raise FinetuneDataError(f"{run.dataset}: the source dataset of {labels_path} has no episodes")
    camera = run_camera(run, by_index.values())
    ctx = StageContext(run, card, camera, run_sampling(card, run))
    try:
        runners = make_stages(ctx, stages)
    except (FileNotFoundError, ValueError) as e:
        raise FinetuneDataError(f"stage settings of the run: {e}") from None
    examples: list[Example] = []
    skipped: list[tuple[str, str]] = []
    for rec in done:
        episode = _source_episode(by_index, rec, labels_path, run)
        try:
            for stage in stages:
                made, why = _STAGE_EXAMPLES[stage](runners[stage], episode, rec)
                examples += made
                skipped += why
        except (EpisodeError, BackendError, OSError) as e:  # unreadable or missing frames, bad pixels
            raise FinetuneDataError(f"episode {rec.episode_index} of {labels_path}: {e}") from None
    if not examples:
        raise FinetuneDataError(f"{labels_path}: no usable examples in {len(done)} done episodes ({skipped[:3]})")
    return ExampleSet(examples, skipped, [r.episode_index for r in done])


def _source_episode(by_index: dict[int, Episode], rec: EpisodeLabels, labels_path: Path, run: RunConfig) -> Episode:
    episode = by_index.get(rec.episode_index)
    if episode is None:
        raise FinetuneDataError(
            f"{labels_path}: episode {rec.episode_index} is not in the source dataset {run.dataset}"
        )
    if episode.length != rec.length or abs(episode.fps - rec.fps) > 1e-6:
        raise FinetuneDataError(
            f"{labels_path}: episode {rec.episode_index} has {rec.length} frames at {rec.fps:g} fps in the labels but "
            f"{episode.length} at {episode.fps:g} fps in {run.dataset}: labels of another dataset?"
        )
    return episode


def _decompose(
    stage: DecomposeStage, episode: Episode, rec: EpisodeLabels
) -> tuple[list[Example], list[tuple[str, str]]]:
    assert rec.plan is not None
    request = stage.requests(episode, rec.model_copy(deep=True))[0]
    answer = json.dumps({"subtasks": rec.plan}, separators=(",", ":"))
    why = _rejected(stage, episode, rec.model_copy(deep=True), [answer])
    return (
        ([], [(request.id, why)])
        if why
        else ([Example(request.id, "decompose", rec.episode_index, request, answer)], [])
    )


def _segment(stage: SegmentStage, episode: Episode, rec: EpisodeLabels) -> tuple[list[Example], list[tuple[str, str]]]:
    assert rec.segments
    # The plan as the final segments say it: a sub-task that repair dropped (too short) or a human
    # removed is neither asked for nor answered, so plan and answer agree.
    labels = rec.model_copy(deep=True, update={"plan": [s.label for s in rec.segments]})
    request = stage.requests(episode, labels)[0]
    grid = time_grid(episode.duration, stage.ctx.config.segment.time_resolution_s)
    times = [(_on_grid(grid, s.start_s), _on_grid(grid, s.end_s)) for s in rec.segments]
    answer = segmentation_json(labels.plan, times)
    why = _rejected(stage, episode, labels, [answer])
    return (
        ([], [(request.id, why)]) if why else ([Example(request.id, "segment", rec.episode_index, request, answer)], [])
    )


def _diversify(
    stage: DiversifyStage, episode: Episode, rec: EpisodeLabels
) -> tuple[list[Example], list[tuple[str, str]]]:
    assert rec.segments
    made: list[Example] = []
    skipped: list[tuple[str, str]] = []
    # Each example asks for as many paraphrases as the labels hold: a run keeps k less the ones its
    # repair dropped (duplicates), and the example's request and answer must agree.
    counts = [max(len(seg.paraphrases), 1) for seg in rec.segments]
    requests = stage.segment_requests(episode, rec.model_copy(deep=True), counts)
    for i, (seg, request, k) in enumerate(zip(rec.segments, requests, counts, strict=True)):
        answer = json.dumps({"paraphrases": seg.paraphrases}, separators=(",", ":"))
        try:  # the stage's own checks, one segment at a time (its apply takes the whole episode)
            validate(paraphrases_model(k), Answer(request.id, answer, 0, 0, 0.0), episode, stage.name)
            repair_paraphrases(seg.label, seg.paraphrases, subtask=i)
        except (StageError, RepairRejected) as e:
            skipped.append((request.id, str(e)))
            continue
        made.append(Example(request.id, "diversify", rec.episode_index, request, answer))
    return made, skipped


_STAGE_EXAMPLES: dict[str, Any] = {"decompose": _decompose, "segment": _segment, "diversify": _diversify}


def _rejected(
    stage: DecomposeStage | SegmentStage, episode: Episode, labels: EpisodeLabels, answers: list[str]
) -> str | None:
    """Why the stage's `apply` would refuse these answers, or None when it takes them."""
    try:
        stage.apply(episode, labels, [Answer(f"{stage.name}/{episode.index}/0", a, 0, 0, 0.0) for a in answers])
    except StageError as e:
        return str(e)
    return None


def _on_grid(grid: list[float], seconds: float) -> float:
    """The allowed answer time nearest to `seconds` (frame times need not lie on the time grid)."""
    i = bisect.bisect_left(grid, seconds)
    return min(grid[max(0, i - 1) : i + 1], key=lambda g: abs(g - seconds))


# ---------------------------------------------------------------------------------------------
# Token ids


@dataclass(frozen=True)
class Encoded:
    """One example as the model's forward takes it (batch dimension 1)."""

    id: str
    episode: int
    inputs: dict[str, torch.Tensor]  # input_ids, attention_mask, pixel values and grids of prompt + answer
    labels: torch.Tensor  # (1, L): the answer's token ids, IGNORE on the prompt
    prompt_tokens: int


def encode(example: Example, processor: Any, card: ModelCard) -> Encoded:
    """The prompt tokenised exactly as the transformers engine tokenises the request, followed by
    the answer's tokens and the end of turn (<|im_end|>, where generation stops)."""
    chat = conversation(example.request)
    prompt = model_inputs(processor, card, [chat], [prompt_text(processor, chat)])
    tokenizer = processor.tokenizer
    answer = [*tokenizer.encode(example.answer, add_special_tokens=False), tokenizer.eos_token_id]
    n = prompt["input_ids"].shape[1]
    if n + len(answer) > card.max_model_len:
        raise FinetuneDataError(
            f"example {example.id}: {n} prompt + {len(answer)} answer tokens exceed max_model_len {card.max_model_len} "
            f"of card {card.name!r}"
        )
    tail = torch.tensor([answer], dtype=prompt["input_ids"].dtype)
    inputs = dict(prompt)
    for key, value in _PER_TOKEN.items():  # the answer is text: attended to, no media token
        if key in prompt:
            extra = tail if key == "input_ids" else torch.full_like(tail, 1 if key == "attention_mask" else value)
            inputs[key] = torch.cat([prompt[key], extra.to(prompt[key].dtype)], dim=1)
    labels = torch.cat([torch.full((1, n), IGNORE, dtype=tail.dtype), tail], dim=1)
    return Encoded(example.id, example.episode, inputs, labels, n)


# Inputs with one value per token, and the value of padding (input_ids: the tokenizer's pad id).
_PER_TOKEN = {"input_ids": None, "attention_mask": 0, "mm_token_type_ids": 0}


def collate(batch: Sequence[Encoded], pad_token_id: int) -> dict[str, torch.Tensor]:
    """Right-padded token rows (padding masked and IGNOREd); pixels and grids concatenated in
    example order, which is how Qwen2.5-VL matches them to its image and video pad tokens."""
    width = max(e.labels.shape[1] for e in batch)

    def pad(t: torch.Tensor, value: int) -> torch.Tensor:
        return torch.nn.functional.pad(t, (0, width - t.shape[1]), value=value)

    out = {"labels": torch.cat([pad(e.labels, IGNORE) for e in batch])}
    for key, value in _PER_TOKEN.items():
        if key in batch[0].inputs:
            out[key] = torch.cat([pad(e.inputs[key], pad_token_id if value is None else value) for e in batch])
    for key in sorted({k for e in batch for k in e.inputs} - set(_PER_TOKEN)):
        parts = [e.inputs[key] for e in batch if key in e.inputs]
        out[key] = torch.cat([p if isinstance(p, torch.Tensor) else torch.tensor(p) for p in parts])
    return out


def split_episodes(
    episodes: Sequence[int], eval_fraction: float, seed: int, what: str = "done episode"
) -> tuple[set[int], set[int]]:
    """(train, eval) episode indices (or caption line numbers: `what` names them in errors): a
    seeded shuffle, at least one eval episode when the fraction is above 0. Whole episodes go to
    one side, so eval never sees a trained episode."""
    order = sorted(episodes)
    random.Random(seed).shuffle(order)
    n_eval = 0 if eval_fraction == 0 else max(1, round(eval_fraction * len(order)))
    if eval_fraction > 0 and n_eval >= len(order):
        raise FinetuneDataError(
            f"{len(order)} {what}{'s' * (len(order) != 1)} cannot be split into train and eval "
            f"(field 'data.eval_fraction' = {eval_fraction}); add more {what}s or set it to 0"
        )
    return set(order[n_eval:]), set(order[:n_eval])


# ---------------------------------------------------------------------------------------------
# Captions JSONL

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".webm", ".avi")
_CLIP_CAMERA = "video"  # the one camera of a caption's video clip, seen as an episode


class CaptionLine(BaseModel):
    """One line of a captions JSONL: an image or a video clip, and its caption."""

    model_config = ConfigDict(extra="forbid")

    media: Path  # an image (IMAGE_SUFFIXES) or a video (VIDEO_SUFFIXES); relative to the JSONL's folder
    frames: tuple[int, int] | None = (
        None  # video only: the clip, frames [start, end) (0-based, end exclusive); default: all
    )
    text: str  # the caption, the answer: the `Caption` schema must accept it


def captions_examples(path: Path, card: ModelCard) -> ExampleSet:
    """One captioning example per line of a captions JSONL (blank lines skipped; line numbers
    count from 1): the caption prompt with the image at the card's image pixel budget, or the clip
    sampled at the card's video fps and pixel budget as stage 2 samples an episode. Every caption,
    media file and frame is checked and read here; bad input raises FinetuneDataError naming
    file:line and the field."""
    lines = _caption_lines(path)
    prompt = load_prompt("caption")
    return ExampleSet([_caption_example(path, n, line, prompt, card) for n, line in lines], [], [])


def _caption_lines(path: Path) -> list[tuple[int, CaptionLine]]:
    if not path.is_file():
        raise FinetuneDataError(f"{path}: captions file not found")
    lines: list[tuple[int, CaptionLine]] = []
    for n, raw in enumerate(path.read_text().splitlines(), start=1):
        if raw.strip():
            try:
                lines.append((n, CaptionLine.model_validate_json(raw)))
            except ValidationError as e:
                raise FinetuneDataError(first_problem(e, f"{path}:{n}", "(line)")) from None
    if not lines:
        raise FinetuneDataError(
            f"{path}: no captions (the file is empty); one JSON object per line: media, text, frames"
        )
    return lines


def _caption_example(path: Path, n: int, line: CaptionLine, prompt: PromptTemplate, card: ModelCard) -> Example:
    where = f"{path}:{n}"
    answer = json.dumps({"caption": line.text}, separators=(",", ":"))
    try:
        Caption.model_validate_json(answer)
    except ValidationError as e:
        raise FinetuneDataError(
            f"{where}: field 'text': {e.errors()[0]['msg']}; the caption answer schema refuses {line.text[:100]!r}"
        ) from None
    media = line.media if line.media.is_absolute() else path.parent / line.media
    if not media.is_file():
        raise FinetuneDataError(f"{where}: field 'media': file not found: {media}")
    suffix = media.suffix.lower()
    if suffix not in IMAGE_SUFFIXES + VIDEO_SUFFIXES:
        raise FinetuneDataError(
            f"{where}: field 'media': {media} is neither an image ({', '.join(IMAGE_SUFFIXES)}) nor a video "
            f"({', '.join(VIDEO_SUFFIXES)})"
        )
    if suffix in IMAGE_SUFFIXES and line.frames is not None:
        raise FinetuneDataError(f"{where}: field 'frames': {media} is an image; a frame range is for videos only")
    try:
        part: Part
        part, duration = (
            (_image(media), None) if suffix in IMAGE_SUFFIXES else _clip(media, line.frames, card, where, n)
        )
    except (OSError, av.FFmpegError, EpisodeError) as e:  # unreadable image or video
        raise FinetuneDataError(f"{where}: field 'media': cannot read {media}: {e}") from None
    user = Message("user", (part, prompt.render_user(duration=duration)))
    request = Request(
        f"caption/{n}/0", (Message("system", (prompt.render_system(),)), user), json_schema(Caption), card.sampling
    )
    return Example(request.id, "caption", n, request, answer)


def _image(media: Path) -> Image:
    with PILImage.open(media) as image:
        return Image(np.array(image.convert("RGB")))  # a writable copy, as decoded video frames are


def _clip(media: Path, frames: tuple[int, int] | None, card: ModelCard, where: str, n: int) -> tuple[Video, float]:
    """The clip (an episode numbered by its line `n`) as stage 2 sends an episode (`episode_video`),
    and its duration in seconds."""
    fps, total, first_time = _video_stream(media)
    start, end = frames or (0, total)
    if not 0 <= start < end <= total:
        raise FinetuneDataError(
            f"{where}: field 'frames': [{start}, {end}) is not a clip of {media}, which has {total} frames "
            f"(a range is [start, end): 0 <= start < end <= {total})"
        )
    clip = Episode(
        str(media), n, "", fps, end - start, (_CLIP_CAMERA,), _clip_reader(media, fps, first_time + start / fps), dict
    )
    video, _ = episode_video(clip, _CLIP_CAMERA, card.video)
    return video, clip.duration


def _video_stream(media: Path) -> tuple[float, int, float]:
    """(fps, number of frames, first frame's time in seconds) of a video file's first video stream."""
    with av.open(str(media)) as container:
        if not container.streams.video:
            raise EpisodeError("no video stream")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate
        if not rate:
            raise EpisodeError("the video stream has no frame rate")
        frames = stream.frames or sum(1 for packet in container.demux(stream) if packet.size)
        first = float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0
    return float(rate), frames, first


def _clip_reader(media: Path, fps: float, start_time: float) -> FrameReader:
    """Frame i of the clip: the video's frame nearest to start_time + i / fps (the LeRobot reader's decoder)."""

    def read(camera: str, indices: Sequence[int]) -> np.ndarray:
        wanted = sorted(set(indices))
        frames = decode_nearest(media, [start_time + i / fps for i in wanted], fps)
        missing = [i for i, f in zip(wanted, frames, strict=True) if f is None]
        if missing:
            raise EpisodeError(f"no frame of the clip at its frame {missing[0]} ({len(missing)} missing)")
        by_index = dict(zip(wanted, frames, strict=True))
        return np.stack([by_index[i] for i in indices])

    return read


_OPENERS = ("Now", "Next", "Carefully", "Then", "Slowly", "Gently", "Please", "Steadily", "Quickly", "Calmly")


def ground_truth_labels(root: Path, k: int = 3) -> dict[int, EpisodeLabels]:
    """Done labels.jsonl records for a sample dataset (tread sample-data) from its ground truth,
    as a reviewer would have left them: plan, exact segments and k templated paraphrases."""
    records: dict[int, EpisodeLabels] = {}
    for index, gt in load_ground_truth(root).items():
        fps = gt.segments[-1].end_frame / gt.segments[-1].end_s
        segments = [
            Segment(
                label=s.label,
                start_s=s.start_s,
                end_s=s.end_s,
                start_frame=s.start_frame,
                end_frame=s.end_frame,
                paraphrases=(paraphrases := [f"{p} {s.label}"[:80] for p in _OPENERS[:k]]),
                chosen=paraphrases[0],
            )
            for s in gt.segments
        ]
        records[index] = EpisodeLabels(
            episode_index=index,
            instruction=gt.instruction,
            fps=round(fps, 6),
            length=gt.length,
            status="done",
            plan=gt.plan,
            segments=segments,
        )
    return records


__all__ = [
    "IGNORE",
    "CaptionLine",
    "Encoded",
    "Example",
    "ExampleSet",
    "FinetuneDataError",
    "captions_examples",
    "collate",
    "encode",
    "ground_truth_labels",
    "labels_examples",
    "split_episodes",
]
