"""The tiny random Qwen3-VL: Qwen3's tokens, Qwen3-VL's template and processors, timestamps that are the
frames' true times, and the three stages end to end through the transformers backend."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from transformers import AutoProcessor

from tread_local.backends.qwen_inputs import conversation, model_inputs, processor_kwargs, prompt_text
from tread_local.budget import BudgetCounter, EpisodeShape
from tread_local.cards import load_card
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.families import family
from tread_local.labels import read_labels
from tread_local.query import Video
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.video import sample_indices

CARD = load_card("tiny-qwen3-vl")
TIMESTAMP = re.compile(r"<(\d+\.\d) seconds>")


@pytest.fixture(scope="module")
def processor(tiny_qwen3_vl: Path):
    return AutoProcessor.from_pretrained(tiny_qwen3_vl, local_files_only=True)


def test_tokens_template_and_geometry_are_qwen3_vl(processor) -> None:
    tokenizer = processor.tokenizer
    assert len(tokenizer) == 151669
    expected = {"<|im_end|>": 151645, "<|image_pad|>": 151655, "<|video_pad|>": 151656, "<think>": 151667}
    assert {token: tokenizer.convert_tokens_to_ids(token) for token in expected} == expected
    assert 151667 not in tokenizer.all_special_ids  # <think> is an ordinary added token, as in Qwen3
    assert processor.chat_template == family("qwen3_vl").chat_template_text()
    chat = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Next?"}]}]
    assert processor.apply_chat_template(chat, tokenize=False, add_generation_prompt=True) == (
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Next?<|im_end|>\n<|im_start|>assistant\n"
    )  # no default system prompt, unlike Qwen2.5-VL
    image = processor.image_processor(
        images=[np.zeros((128, 128, 3), np.uint8)], return_tensors="np", **processor_kwargs(CARD)["images_kwargs"]
    )
    assert image["image_grid_thw"].tolist() == [[1, 8, 8]]  # 128x128 in 16 px patches: 16 tokens after merging


def _times(text: str) -> list[str]:
    return TIMESTAMP.findall(text)


def test_stage_2_prompt_gives_the_frames_true_times(processor) -> None:
    """The segment stage's prompt for an episode at 15 fps: every temporal patch is told the mean time of its
    two frames (frame index / 15), for the few-shot clips and the query; without the video metadata the
    processor would assume 24 fps."""
    shape = EpisodeShape(128, 128, fps=15.0, seconds=6.0)
    (request,) = BudgetCounter().requests(CARD, shape)["segment"]
    chat = conversation(request)
    inputs = model_inputs(processor, CARD, [chat], [prompt_text(processor, chat)])
    times = _times(processor.tokenizer.decode(inputs["input_ids"][0]))
    # 128x128 frames at the card's 4096 pixels per frame: 64x64, 2x2 tokens per temporal patch
    assert [grid[1:] for grid in inputs["video_grid_thw"].tolist()] == [[4, 4]] * len(chat.videos)

    def true_times(video: Video) -> list[str]:
        pairs = zip(video.frame_indices[::2], video.frame_indices[1::2], strict=True)
        return [f"{(a + b) / 2 / video.source_fps:.1f}" for a, b in pairs]

    assert times == [t for video in chat.videos for t in true_times(video)]
    query, _ = sample_indices(shape.length, shape.fps, CARD.video)
    assert chat.videos[-1].frame_indices == tuple(query) and chat.videos[-1].source_fps == 15.0
    assert times[-1] == f"{(query[-2] + query[-1]) / 2 / 15.0:.1f}" == "5.7"  # frames 81 and 89

    without = processor(
        text=[prompt_text(processor, chat)],
        videos=[video.frames for video in chat.videos],
        return_tensors="pt",
        videos_kwargs=processor_kwargs(CARD)["videos_kwargs"],
    )
    assert _times(processor.tokenizer.decode(without["input_ids"][0])) != times


def test_relabel_through_transformers(tiny_qwen3_vl: Path, sample_dataset: Path, tmp_path: Path) -> None:
    """Two sample episodes, the three stages with the tiny Qwen3-VL: every answer schema-valid (no episode
    fails), D_A and D_H written and read back."""
    overrides = {
        "dataset": str(sample_dataset),
        "output": str(tmp_path / "out"),
        "episodes": [0, 1],
        "model": {"card": CARD.name},
        "backend": {"name": "transformers"},
        "sampling": {"temperature": 1.0, "seed": 0},
    }
    config = load_config(None, overrides)
    summary = relabel(config)
    labels = read_labels(config.output_dir / "labels.jsonl")
    assert summary.failed == 0 and summary.done == 2 == len(labels), summary.failures
    for rec in labels.values():
        assert rec.status == "done" and rec.segments
        assert {prov.card for prov in rec.provenance.values()} == {CARD.name}
    segments = sum(len(rec.segments) for rec in labels.values())
    assert {x.name for x in summary.exports} >= {"D_A", "D_H"}
    for name in ("D_A", "D_H"):
        assert len(open_lerobot_v3(config.output_dir / name)) == segments


def test_build_tiny_takes_a_tiny_card(tiny_qwen3_vl: Path) -> None:
    """`tread model build-tiny --card`: a tiny card's build is kept as it is; a real card is one line (exit 2)."""
    from conftest import one_line_error
    from typer.testing import CliRunner

    from tread_local.cli import app

    cli = CliRunner()
    result = cli.invoke(app, ["model", "build-tiny", "--card", CARD.name])  # default DIR: the card's weights
    assert result.exit_code == 0 and str(tiny_qwen3_vl) in result.output.replace("\n", ""), result.output
    line = one_line_error(cli.invoke(app, ["model", "build-tiny", "--card", "qwen3-vl-8b-instruct"]))
    assert "card 'qwen3-vl-8b-instruct' has no tiny model to build; tiny cards: tiny-qwen2.5-vl, tiny-qwen3-vl" in line
