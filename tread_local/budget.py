"""Token budgets of the model cards, measured without weights (`tread model list --budget`).

For each card and LIBERO-like episode shape: the exact prompt tokens of each stage's request, as
the card's family's processor (tread_local.tiny.qwen_processor: the real vocabulary, chat template and
image/video processors, no model) builds them with the card's pixel budgets and video settings, and
the most tokens an answer that the stage's schema allows can take. A card fits when every answer can
end within its max_tokens and every prompt with its longest answer leaves CONTEXT_MARGIN of
max_model_len free.

The requests are the stages' own (default run settings, the default few-shot clips), over
worst-case text: every sub-task label and paraphrase is WORST_LABEL, the label the schema allows
that costs the most tokens.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tread_local.backends.qwen_inputs import conversation, model_inputs, prompt_text
from tread_local.cards import ModelCard
from tread_local.config import RunConfig
from tread_local.engine import run_sampling
from tread_local.episodes import Episode
from tread_local.families import FamilyName
from tread_local.labels import EpisodeLabels, Segment, Stage
from tread_local.query import Request
from tread_local.schemas import time_grid
from tread_local.stages import STAGE_CLASSES, StageContext, StageRunner

if TYPE_CHECKING:
    from rich.console import Console, ConsoleOptions, RenderResult

CONTEXT_MARGIN = 0.10
# 80 characters (LABEL_PATTERN's most), each a token of its own: Qwen2's pre-tokenizer splits digits
# one by one and a run of punctuation from the digits around it. tests/test_budget.py checks both.
WORST_LABEL = "A" + "0(" * 39 + "0"
# LIBERO-spatial's longest instruction.
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
CAMERA = "observation.images.image"
END_TOKENS = 1  # <|im_end|> ends every answer and counts in max_tokens
# A card's fields that no prompt depends on: cards equal in all the others (a family's sizes, most often) have
# the same prompts, counted once. A field not named here keeps cards apart, so a new one is counted per card.
PROMPT_BLIND = frozenset(
    {
        "name",
        "description",
        "weights",
        "revision",
        "adapter",
        "dtype",
        "max_model_len",
        "backend",
        "structured_outputs",
        "sampling",
        "tensor_parallel",
        "cpu_kv_cache_gib",
    }
)


@dataclass(frozen=True)
class EpisodeShape:
    height: int
    width: int
    fps: float  # the dataset's recording rate
    seconds: float

    @property
    def length(self) -> int:
        return round(self.seconds * self.fps)

    def __str__(self) -> str:
        return f"{self.height}x{self.width}, {self.seconds:g} s"


# LIBERO's 128x128 and 256x256 renders at 20 fps; its demos last 10-60 s.
LIBERO_SHAPES = tuple(EpisodeShape(side, side, 20.0, seconds) for side in (128, 256) for seconds in (10.0, 30.0, 60.0))


@dataclass(frozen=True)
class StageBudget:
    card: ModelCard
    stage: Stage
    shape: EpisodeShape
    prompt_tokens: int  # the longest of the stage's requests for the episode
    answer_tokens: int  # the most the schema lets an answer take, its end token included
    max_tokens: int  # the run's: the card's, or the config's sampling.max_tokens

    @property
    def context_left(self) -> int:
        return self.card.max_model_len - self.prompt_tokens - self.answer_tokens

    @property
    def answer_fits(self) -> bool:
        return self.answer_tokens <= self.max_tokens

    @property
    def context_fits(self) -> bool:
        return self.context_left >= CONTEXT_MARGIN * self.card.max_model_len

    @property
    def fits(self) -> bool:
        return self.answer_fits and self.context_fits


def _episode(shape: EpisodeShape) -> Episode:
    """A LIBERO-like episode of grey frames (pixel values do not change token counts)."""

    def frames(camera: str, indices: list[int]) -> np.ndarray:
        return np.full((len(indices), shape.height, shape.width, 3), 128, dtype=np.uint8)

    return Episode("budget", 0, INSTRUCTION, shape.fps, shape.length, (CAMERA,), frames, dict)


class BudgetCounter:
    """Measures cards on episode shapes with one processor per family (building one takes seconds).
    `processors` (family name -> processor) may be another counter's, to build them once."""

    def __init__(self, config: RunConfig | None = None, processors: dict[str, Any] | None = None) -> None:
        self.config = config or RunConfig(dataset=Path("budget"))
        self.processors = {} if processors is None else processors
        self._stages: dict[ModelCard, dict[Stage, StageRunner]] = {}
        self._counted: dict[tuple[str, EpisodeShape], dict[Stage, int]] = {}

    def processor(self, family_name: FamilyName) -> Any:
        """The family's processor, built on first use."""
        from tread_local.tiny import qwen_processor

        if family_name not in self.processors:
            self.processors[family_name] = qwen_processor(family_name)
        return self.processors[family_name]

    def tokens(self, text: str) -> int:
        """Tokens of answer text: every family shares Qwen2's vocabulary (tread_local.families)."""
        return len(self.processor("qwen2_5_vl").tokenizer(text, add_special_tokens=False)["input_ids"])

    def _answer_tokens(self, answer: dict[str, Any]) -> int:
        # As the decoder writes it: no whitespace outside strings (the cards' disable_any_whitespace).
        return self.tokens(json.dumps(answer, separators=(",", ":"))) + END_TOKENS

    def _prompt_tokens(self, card: ModelCard, requests: list[Request]) -> int:
        counts = []
        processor = self.processor(card.family)
        for request in requests:
            chat = conversation(request)
            inputs = model_inputs(processor, card, [chat], [prompt_text(processor, chat)])
            counts.append(int(inputs["input_ids"].shape[1]))
        return max(counts)

    def _labels(self, shape: EpisodeShape) -> EpisodeLabels:
        plan = [WORST_LABEL] * self.config.decompose.max_subtasks
        step = shape.length // len(plan)
        segments = [
            Segment(
                label=label,
                start_s=i * step / shape.fps,
                end_s=(i + 1) * step / shape.fps,
                start_frame=i * step,
                end_frame=(i + 1) * step,
            )
            for i, label in enumerate(plan)
        ]
        return EpisodeLabels(
            episode_index=0, instruction=INSTRUCTION, fps=shape.fps, length=shape.length, plan=plan, segments=segments
        )

    def _worst_time(self, shape: EpisodeShape) -> float:
        grid = time_grid(shape.length / shape.fps, self.config.segment.time_resolution_s)
        return max(grid, key=lambda t: self.tokens(json.dumps(t)))

    def _worst_answer(self, stage: Stage, shape: EpisodeShape) -> dict[str, Any]:
        if stage == "decompose":
            return {"subtasks": [WORST_LABEL] * self.config.decompose.max_subtasks}
        if stage == "segment":
            t = self._worst_time(shape)
            return {
                f"subtask_{i}": {"subtask": WORST_LABEL, "start": t, "end": t}
                for i in range(1, self.config.decompose.max_subtasks + 1)
            }
        return {"paraphrases": [WORST_LABEL] * self.config.diversify.k}

    def requests(self, card: ModelCard, shape: EpisodeShape) -> dict[Stage, list[Request]]:
        """Each stage's requests for an episode of `shape` whose labels are all WORST_LABEL."""
        if card not in self._stages:  # the segment stage decodes its few-shot clips once per card
            ctx = StageContext(self.config, card, CAMERA, run_sampling(card, self.config))
            self._stages[card] = {name: cls(ctx) for name, cls in STAGE_CLASSES.items()}
        episode, labels = _episode(shape), self._labels(shape)
        return {name: stage.requests(episode, labels) for name, stage in self._stages[card].items()}

    def stage_prompt_tokens(self, card: ModelCard, shape: EpisodeShape) -> dict[Stage, int]:
        """Each stage's longest prompt for an episode of `shape`, counted once for cards alike but in PROMPT_BLIND."""
        key = (card.model_dump_json(exclude=set(PROMPT_BLIND)), shape)
        if key not in self._counted:
            self._counted[key] = {
                name: self._prompt_tokens(card, requests) for name, requests in self.requests(card, shape).items()
            }
        return self._counted[key]

    def measure(self, card: ModelCard, shapes: tuple[EpisodeShape, ...] = LIBERO_SHAPES) -> list[StageBudget]:
        return [
            StageBudget(
                card,
                name,
                shape,
                prompt_tokens,
                self._answer_tokens(self._worst_answer(name, shape)),
                run_sampling(card, self.config).max_tokens,
            )
            for shape in shapes
            for name, prompt_tokens in self.stage_prompt_tokens(card, shape).items()
        ]


@dataclass(frozen=True)
class CardBudget:
    """One card's budgets on each shape, with stage 2's prompt tokens when it reads contact sheets."""

    card: ModelCard
    budgets: list[StageBudget]
    sheets: dict[EpisodeShape, int]

    @property
    def fits(self) -> bool:
        return all(b.fits for b in self.budgets)

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        from rich.table import Table

        card = self.card
        table = Table(
            "episode",
            "decompose",
            "segment",
            "diversify",
            "free context",
            "fits",
            "segment, sheets",
            title=f"{card.name}: max_model_len {card.max_model_len:,}, max_tokens {card.sampling.max_tokens:,}",
            title_justify="left",
        )
        for shape, sheet_tokens in self.sheets.items():
            row = [b for b in self.budgets if b.shape == shape]
            free = min(b.context_left for b in row)
            table.add_row(
                str(shape),
                *(
                    f"{b.prompt_tokens:,} + {b.answer_tokens:,}" + ("" if b.answer_fits else " [red](> max_tokens)[/]")
                    for b in row
                ),
                f"{free:,} ({free / card.max_model_len:.0%})",
                "yes" if all(b.fits for b in row) else "[red]NO[/]",
                f"{sheet_tokens:,}",
            )
        yield table


@dataclass(frozen=True)
class BudgetReport:
    """`tread model list --budget`: a table per card and what the columns mean."""

    cards: list[CardBudget]

    @property
    def misfits(self) -> list[str]:
        return [c.card.name for c in self.cards if not c.fits]

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        yield from self.cards
        yield (
            "Tokens of each stage's prompt + its longest answer. A card fits when every answer the schemas allow ends "
            f"within max_tokens and every prompt with its longest answer leaves {CONTEXT_MARGIN:.0%} of max_model_len "
            "free. Labels are the costliest the schema allows (80 tokens each); run settings are the defaults. "
            "'segment, sheets': stage 2's prompt tokens with segment.input: sheets (contact sheets instead of video)."
        )


def budget_report(cards: list[ModelCard], shapes: tuple[EpisodeShape, ...] = LIBERO_SHAPES) -> BudgetReport:
    """Every card's budgets on `shapes`, with the default run settings and with contact sheets."""
    counter = BudgetCounter()
    sheets = BudgetCounter(RunConfig(dataset=Path("budget"), segment={"input": "sheets"}), counter.processors)
    return BudgetReport(
        [
            CardBudget(
                card,
                counter.measure(card, shapes),
                {shape: sheets.stage_prompt_tokens(card, shape)["segment"] for shape in shapes},
            )
            for card in cards
        ]
    )
