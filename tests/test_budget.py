"""Token budgets of the model cards (tread_local/budget.py, `tread model list --budget`), measured
with each family's real processor and vocabulary and no weights."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tread_local.backends.hf import TransformersBackend
from tread_local.backends.options import TransformersOptions
from tread_local.budget import LIBERO_SHAPES, PROMPT_BLIND, WORST_LABEL, BudgetCounter, EpisodeShape
from tread_local.cards import TINY_CARD, ModelCard, all_cards, load_card
from tread_local.cli import app
from tread_local.config import DecomposeSection, DiversifySection, RunConfig
from tread_local.families import family
from tread_local.query import SamplingSettings
from tread_local.schemas import LABEL_PATTERN


@pytest.fixture(scope="module")
def counter() -> BudgetCounter:
    return BudgetCounter()


def test_the_worst_label_is_allowed_and_costs_a_token_per_character(counter: BudgetCounter):
    assert re.fullmatch(LABEL_PATTERN, WORST_LABEL) and len(WORST_LABEL) == 80
    assert counter.tokens(WORST_LABEL) == 80
    assert counter.tokens(f'"{WORST_LABEL}"') >= 80  # not merged with the quotes around it either


@pytest.mark.parametrize("card", [c for c in all_cards()], ids=lambda c: c.name)
def test_every_card_fits_libero_episodes(counter: BudgetCounter, card):
    budgets = counter.measure(card)
    assert len(budgets) == 3 * len(LIBERO_SHAPES)
    misfits = [
        f"{b.stage} on {b.shape}: prompt {b.prompt_tokens} + answer {b.answer_tokens}" for b in budgets if not b.fits
    ]
    assert not misfits, (
        f"{card.name} (max_model_len {card.max_model_len}, max_tokens {card.sampling.max_tokens}): {misfits}"
    )


def _largest(section: type, field: str) -> int:
    (bound,) = [m.le for m in section.model_fields[field].metadata if getattr(m, "le", None) is not None]
    return bound


@pytest.fixture(scope="module")
def largest(counter: BudgetCounter) -> BudgetCounter:
    """The most sub-tasks and paraphrases the config accepts, on a millisecond time grid."""
    config = RunConfig(
        dataset=Path("budget"),
        decompose={"max_subtasks": _largest(DecomposeSection, "max_subtasks")},
        diversify={"k": _largest(DiversifySection, "k")},
        segment={"time_resolution_s": 0.001},
    )
    return BudgetCounter(config, counter.processors)


@pytest.mark.parametrize("card", [c for c in all_cards()], ids=lambda c: c.name)
def test_every_card_fits_the_largest_settings_a_run_allows(largest: BudgetCounter, card):
    longest = EpisodeShape(256, 256, 20.0, 60.0)
    budgets = largest.measure(card, (longest,))
    misfits = [f"{b.stage}: prompt {b.prompt_tokens} + answer {b.answer_tokens}" for b in budgets if not b.fits]
    assert not misfits, (
        f"{card.name} (max_model_len {card.max_model_len}, max_tokens {card.sampling.max_tokens}): {misfits}"
    )


def test_prompts_grow_with_the_episode_and_its_frames(counter: BudgetCounter):
    card = load_card("qwen2.5-vl-7b-instruct")
    short, long = EpisodeShape(128, 128, 20.0, 10.0), EpisodeShape(256, 256, 20.0, 60.0)
    segment = {b.shape: b.prompt_tokens for b in counter.measure(card, (short, long)) if b.stage == "segment"}
    # 2 fps: 20 and 120 frames; 128x128 is raised to the card's 224x224 minimum (64 tokens a frame pair),
    # 256x256 becomes 252x252 (81 tokens a pair); the few-shot clips and the text are the same in both
    assert segment[long] - segment[short] == 60 * 81 - 10 * 64


def test_a_card_that_cannot_hold_an_answer_or_a_long_episode_does_not_fit(counter: BudgetCounter):
    card = load_card("qwen2.5-vl-7b-instruct")
    small = card.model_copy(
        update={"max_model_len": 6144, "sampling": card.sampling.model_copy(update={"max_tokens": 512})}
    )
    budgets = {
        (b.stage, b.shape.seconds): b
        for b in counter.measure(small, (EpisodeShape(256, 256, 20.0, 10.0), EpisodeShape(256, 256, 20.0, 60.0)))
    }
    assert not budgets["decompose", 10.0].answer_fits and not budgets["segment", 10.0].answer_fits
    assert budgets["diversify", 10.0].fits
    assert not budgets["segment", 60.0].context_fits and budgets["segment", 10.0].context_fits


def test_cards_alike_but_for_fields_no_prompt_reads_are_counted_once(counter: BudgetCounter):
    """A family's sizes share their prompts (`--budget` counts them once); a field the prompts read keeps cards
    apart, and every field the counter ignores is a card's."""
    card, shape = load_card("qwen2.5-vl-7b-instruct"), EpisodeShape(128, 128, 20.0, 10.0)
    counted = counter.stage_prompt_tokens(card, shape)
    twin = card.model_copy(
        update={"name": "twin", "weights": "/elsewhere", "max_model_len": 4096, "tensor_parallel": 2}
    )
    assert counter.stage_prompt_tokens(twin, shape) is counted
    slower = card.model_copy(update={"video": card.video.model_copy(update={"fps": 1.0})})
    assert counter.stage_prompt_tokens(slower, shape)["segment"] < counted["segment"]
    assert counter.stage_prompt_tokens(slower, shape)["decompose"] == counted["decompose"]
    assert set(ModelCard.model_fields) > PROMPT_BLIND


def test_the_runs_own_max_tokens_decides_whether_an_answer_fits(counter: BudgetCounter):
    card, shape = load_card("qwen2.5-vl-7b-instruct"), EpisodeShape(128, 128, 20.0, 10.0)
    config = RunConfig(dataset=Path("budget"), sampling={"max_tokens": 512})
    budgets = {b.stage: b for b in BudgetCounter(config, counter.processors).measure(card, (shape,))}
    assert budgets["decompose"].max_tokens == 512 and not budgets["decompose"].answer_fits
    assert budgets["diversify"].answer_fits


def test_counts_are_what_the_transformers_engine_reports(counter: BudgetCounter, tiny_model: Path):
    card = load_card(TINY_CARD)
    backend = TransformersBackend(card, TransformersOptions(threads=1))
    try:
        shape = EpisodeShape(128, 128, 20.0, 10.0)
        measured = {b.stage: b.prompt_tokens for b in counter.measure(card, (shape,))}
        for stage, requests in counter.requests(card, shape).items():
            one_token = [dataclasses.replace(requests[0], sampling=SamplingSettings(max_tokens=1))]
            (answer,) = backend.generate(one_token)
            assert answer.prompt_tokens == measured[stage], stage
    finally:
        backend.close()


def test_model_list_budget_prints_a_table_per_card(monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    result = CliRunner().invoke(app, ["model", "list", "--budget"])
    assert result.exit_code == 0, result.output
    for card in all_cards():
        assert (
            f"{card.name}: max_model_len {card.max_model_len:,}, max_tokens {card.sampling.max_tokens:,}"
            in result.output
        )
    assert result.output.count("256x256, 60 s") == len(all_cards())
    assert "NO" not in result.output


# One card per family and pixel budgets: the others resize alike.
BUDGETS = {(c.family, c.image, c.video.pixels): c for c in all_cards()}.values()


@pytest.mark.parametrize("card", BUDGETS, ids=lambda c: c.name)
def test_frames_are_resized_as_qwen_vl_utils_smart_resize(counter: BudgetCounter, card):
    """What the engines send is sized by transformers' Qwen2-VL image processor with the card's budgets;
    that is qwen-vl-utils' smart_resize (the reference), for LIBERO's and common camera sizes."""
    import numpy as np
    from qwen_vl_utils.vision_process import smart_resize

    from tread_local.backends.qwen_inputs import pixel_size

    spec = family(card.family)
    # Qwen3-VL's video budget is the whole clip's (qwen_inputs.processor_kwargs): its frames are not images
    for budget in (card.image,) if spec.clip_pixel_budget else (card.image, card.video.pixels):
        for height, width in ((128, 128), (256, 256), (480, 640), (224, 400)):
            image = np.zeros((height, width, 3), np.uint8)
            grid = counter.processor(card.family).image_processor(
                images=[image], size=pixel_size(budget), return_tensors="np"
            )["image_grid_thw"][0]
            expected = smart_resize(
                height, width, factor=spec.merged_patch, min_pixels=budget.min_pixels, max_pixels=budget.max_pixels
            )
            assert (int(grid[1]) * spec.patch_size, int(grid[2]) * spec.patch_size) == expected, (card.name, height)
