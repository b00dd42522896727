"""Contact sheets, stage 2's other input form (tread_local/sheets.py, segment.input: sheets): which frames they show
and at which printed times, how they are laid out, and stage 2's requests built from them."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SchemaAnswers
from rich.console import Console

from tread_local.cards import MediaPerPrompt, load_card
from tread_local.config import RunConfig, SheetSettings, load_config
from tread_local.engine import run_sampling
from tread_local.episodes import Episode
from tread_local.errors import ConfigError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import EpisodeLabels, read_labels
from tread_local.prompts import load_prompt
from tread_local.query import Image, Video
from tread_local.sheets import render_sheets, sheet_indices, time_label
from tread_local.stages import StageContext
from tread_local.stages.segment import SegmentStage, load_few_shot


def test_sheets_show_a_frame_every_half_second_at_its_true_time() -> None:
    settings = SheetSettings()  # 2 fps
    indices, sampling = sheet_indices(201, 20.0, settings)  # 10 s at 20 fps: frames 0..200
    assert indices == list(range(0, 201, 10)) and sampling.fps == 2.0 and not sampling.subsampled
    assert [time_label(i / 20.0) for i in indices[:3]] == ["000.00s", "000.50s", "001.00s"]
    indices, _ = sheet_indices(81, 10.0, settings)  # 8.1 s at 10 fps: 0.0 .. 8.0 s
    assert [i / 10.0 for i in indices] == [k / 2 for k in range(17)]
    indices, _ = sheet_indices(5, 1.0, settings)  # slower than the sheets' rate: every frame, once
    assert indices == [0, 1, 2, 3, 4]
    # longer than max_sheets sheets hold: that many frames, first to last, recorded as subsampled
    indices, sampling = sheet_indices(1201, 20.0, SheetSettings(max_sheets=2))  # 60 s
    assert len(indices) == 40 and indices[0] == 0 and indices[-1] == 1200 and sampling.subsampled


def _solid(colours: list[tuple[int, int, int]], h: int = 48, w: int = 64) -> np.ndarray:
    return np.stack([np.full((h, w, 3), c, np.uint8) for c in colours])


def test_tiles_go_left_to_right_then_down_each_stamped_with_its_time() -> None:
    settings = SheetSettings(columns=5, frames_per_sheet=20, tile=100)
    colours = [(10 * k, 255 - 10 * k, (37 * k) % 256) for k in range(23)]
    sheets = render_sheets(_solid(colours), [k / 2 for k in range(23)], settings)
    tile_h = 76  # 100 x 48/64, even
    assert [s.shape for s in sheets] == [(4 * tile_h, 500, 3), (1 * tile_h, 500, 3)]
    for k, colour in enumerate(colours):
        sheet, slot = sheets[k // 20], k % 20
        y, x = (slot // 5) * tile_h, (slot % 5) * 100
        assert tuple(sheet[y + tile_h - 5, x + 50]) == colour, k  # below the stamp: the frame itself
        assert (sheet[y + 2 : y + 12, x + 3 : x + 40] != colour).any(), k  # the stamp covers its corner
    # a stamp is the time's and nothing else's: frames of other colours at the same times get the same stamps
    other = render_sheets(_solid([(200, 0, 0)] * 23), [k / 2 for k in range(23)], settings)
    again = render_sheets(_solid([(200, 0, 0)] * 23), [k / 2 + 0.01 for k in range(23)], settings)
    box = (slice(4, 10), slice(6, 30))  # inside the stamp
    blue = render_sheets(_solid([(0, 0, 200)] * 23), [k / 2 for k in range(23)], settings)
    assert np.array_equal(other[0][box], blue[0][box])
    assert not np.array_equal(other[0][box], again[0][box])  # 000.00s vs 000.01s


def _stage(config: RunConfig, images: int | None = None) -> SegmentStage:
    card = load_card("tiny-qwen2.5-vl")
    if images is not None:
        card = card.model_copy(update={"media_per_prompt": MediaPerPrompt(images=images, videos=4)})
    return SegmentStage(StageContext(config, card, "observation.images.image", run_sampling(card, config)))


def _episode(length: int, fps: float) -> Episode:
    def frames(camera: str, indices: list[int]) -> np.ndarray:
        return np.stack([np.full((64, 64, 3), i % 256, np.uint8) for i in indices])

    return Episode("test", 0, "stack the cups", fps, length, ("observation.images.image",), frames, dict)


def test_stage_2_shows_sheets_to_examples_and_query_alike() -> None:
    video = _stage(RunConfig(dataset=Path("x")))
    sheets = _stage(RunConfig(dataset=Path("x"), segment={"input": "sheets"}))
    kinds = [type(part) for message in sheets.prefix for part in message.content if not isinstance(part, str)]
    assert kinds == [Image, Image, Image]  # each few-shot example: one sheet (about 5 s), no video
    assert all(
        isinstance(part, Video) for message in video.prefix for part in message.content if not isinstance(part, str)
    )
    assert "printed in its top-left corner" in sheets.prefix[0].content[0]
    labels = EpisodeLabels(episode_index=0, instruction="stack the cups", fps=20.0, length=500, plan=["grasp", "place"])
    (request,) = sheets.requests(_episode(500, 20.0), labels)  # 25 s: 50 frames, 3 sheets
    parts = request.messages[0].content
    assert [type(p) for p in parts] == [Image, Image, Image, str] and "contact sheets (25.00 seconds)" in parts[-1]
    assert sheets._sampling(_episode(500, 20.0)).frames == 50
    # the settings and templates that decide stage 2 change only where sheets are shown
    config = RunConfig(dataset=Path("x"))
    assert SegmentStage.settings_read(config) == SegmentStage.settings_fields
    assert "segment.sheets" in SegmentStage.settings_read(RunConfig(dataset=Path("x"), segment={"input": "sheets"}))
    assert SegmentStage.prompt_sha256(config) != SegmentStage.prompt_sha256(
        RunConfig(dataset=Path("x"), segment={"input": "sheets"})
    )
    _, few_shot_sha = load_few_shot(config.segment.few_shot)  # video: what it was before sheets existed
    assert (
        SegmentStage.prompt_sha256(config)
        == hashlib.sha256((load_prompt("segment").sha256 + few_shot_sha).encode()).hexdigest()
    )


def test_a_card_that_cannot_hold_the_sheets_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"media_per_prompt\.images"):
        _stage(RunConfig(dataset=Path("x"), segment={"input": "sheets"}), images=5)  # 3 examples + 4 sheets > 5


def test_relabel_with_contact_sheets(sample_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    backend = SchemaAnswers()
    config = load_config(None, {"dataset": str(sample_dataset), "output": str(out), "segment": {"input": "sheets"}})
    summary = relabel(config, make_backend=lend(backend), console=Console(file=io.StringIO()))
    assert summary.done == 4 and (out / "D_A" / "meta" / "info.json").exists()
    for rec in read_labels(out / "labels.jsonl").values():
        assert rec.video.fps == 2.0 and rec.provenance["segment"].settings["segment.input"] == "sheets"
    (request, *_) = [r for r in backend.requests if r.id.startswith("segment/")]
    assert all(isinstance(p, Image) for m in request.messages for p in m.content[:-1])
    assert json.loads((out / "summary.json").read_text())["done"] == 4
