"""Training data from a captions JSONL (images and video clips) and the bad input that must fail
before any model is loaded: bad captions and media, a card of another architecture, empty data."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from PIL import Image as PILImage
from typer.testing import CliRunner

from tread_local.cards import CardError, card_files, load_card
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.finetune.data import (
    IGNORE,
    FinetuneDataError,
    captions_examples,
    collate,
    ground_truth_labels,
    labels_examples,
)
from tread_local.finetune.train import (
    INFO_FILE,
    METRICS_FILE,
    load_finetune_config,
    prepare,
    train,
)
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.labels import write_labels
from tread_local.prompts import load_prompt
from tread_local.query import Image, Video
from tread_local.schemas import Caption, json_schema
from tread_local.video import sample_indices

SMOKE = Path(__file__).resolve().parents[2] / "finetune" / "tiny-smoke.yaml"
CARD = "tiny-qwen2.5-vl"
CAMERA = "observation.images.image"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def media(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with a PNG (a sample frame) and an mp4 (a sample episode's video, 10 fps)."""
    folder = tmp_path_factory.mktemp("captions")
    dataset = LeRobotV3Dataset(sample_dataset)
    shutil.copy(dataset.video_file(0, CAMERA), folder / "clip.mp4")
    PILImage.fromarray(dataset.decode_frames(1, CAMERA, [0])[0]).save(folder / "scene.png")
    return folder


LINES = [
    {"media": "scene.png", "text": "A robot arm above a table with coloured blocks"},
    {"media": "clip.mp4", "frames": [0, 20], "text": "The robot reaches for a block"},
    {"media": "clip.mp4", "frames": [10, 30], "text": "The arm lifts the block; then it moves right."},
    {"media": "clip.mp4", "text": "The robot performs the whole task (pick and place)"},
]


def write_captions(folder: Path, lines: list[dict], name: str = "captions.jsonl") -> Path:
    path = folder / name
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def captions_only(captions: Path, **overrides: object):
    return load_finetune_config(SMOKE, {"data.captions": str(captions), **overrides})


def test_captions_become_caption_requests_with_images_and_clips_as_inference_sends_them(
    tiny_model, sample_dataset, media
):
    card = load_card(CARD)
    path = media / "with_blank.jsonl"
    path.write_text("\n".join(json.dumps(line) for line in [LINES[0], {}, *LINES[1:]]).replace("{}", "  ") + "\n")
    examples = captions_examples(path, card).examples  # blank lines skipped, line numbers kept
    assert [e.id for e in examples] == ["caption/1/0", "caption/3/0", "caption/4/0", "caption/5/0"]
    assert {e.stage for e in examples} == {"caption"} and [e.episode for e in examples] == [1, 3, 4, 5]
    prompt = load_prompt("caption")
    source = LeRobotV3Dataset(sample_dataset)
    length = source.episode(0).length
    for example, line in zip(examples, LINES, strict=True):
        assert example.answer == json.dumps({"caption": line["text"]}, separators=(",", ":"))
        assert Caption.model_validate_json(example.answer).caption == line["text"]
        system, user = example.request.messages
        assert system.content == (prompt.render_system(),) and example.request.schema == json_schema(Caption)
        part, text = user.content
        if line["media"].endswith(".png"):
            assert isinstance(part, Image) and part.pixels.dtype == np.uint8 and part.pixels.ndim == 3
            assert text == prompt.render_user(duration=None)
            continue
        # Sampled as stage 2 samples an episode of the clip's length, at the card's video fps;
        # the clip's frame i is the video's frame start + i.
        start, end = line.get("frames", (0, length))
        indices, _ = sample_indices(end - start, 10.0, card.video)
        assert isinstance(part, Video) and part.frame_indices == tuple(indices) and part.total_frames == end - start
        assert text == prompt.render_user(duration=(end - start) / 10.0)
        np.testing.assert_array_equal(part.frames, source.decode_frames(0, CAMERA, [start + i for i in indices]))


def test_caption_examples_encode_and_collate_with_the_loss_on_the_caption(tiny_model, media):
    path = write_captions(media, LINES)
    data = prepare(captions_only(path, **{"data.eval_fraction": 0.0}), None)
    assert len(data.train) == len(LINES) and not data.eval and data.examples.episodes == []
    tokenizer = data.processor.tokenizer
    for enc, line in zip(data.train, LINES, strict=True):
        n = enc.prompt_tokens
        assert (enc.labels[0, :n] == IGNORE).all()
        assert (
            tokenizer.decode(enc.labels[0, n:].tolist())
            == json.dumps({"caption": line["text"]}, separators=(",", ":")) + "<|im_end|>"
        )
        assert ("pixel_values" in enc.inputs) == line["media"].endswith(".png")
        assert ("pixel_values_videos" in enc.inputs) == line["media"].endswith(".mp4")
    batch = collate(data.train, tokenizer.pad_token_id)
    assert {"pixel_values", "pixel_values_videos", "image_grid_thw", "video_grid_thw"} <= set(batch)
    assert (batch["labels"] != IGNORE).sum() == sum((e.labels != IGNORE).sum() for e in data.train)


def test_lora_steps_on_captions_only_reduce_training_loss(tiny_model, media):
    """The CLI with --captions and no labels: a few steps on one fixed batch, whole lines held out."""
    path = write_captions(media, LINES, "train.jsonl")
    result = CliRunner().invoke(
        app,
        [
            "finetune",
            "train",
            "--config",
            str(SMOKE),
            "--captions",
            str(path),
            "--set",
            "train.batch_size=64",
            "--set",
            "train.steps=4",
            "--set",
            "train.lr=1e-2",
            "--set",
            "train.eval_every=4",
            "--set",
            "train.save_every=null",
        ],
    )
    assert result.exit_code == 0, result.output
    out = media / "finetune" / "tiny-smoke"  # beside the captions file
    metrics = [json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines()]
    losses = [m["loss"] for m in metrics if "loss" in m]
    assert len(losses) == 4 and losses[-1] < losses[0] - 0.05, losses
    assert [m["step"] for m in metrics if "eval_loss" in m] == [0, 4]
    info = json.loads((out / "adapter" / INFO_FILE).read_text())
    assert info["stages"] == ["caption"] and (info["train_examples"], info["eval_examples"]) == (3, 1)
    assert yaml.safe_load((out / "finetune.yaml").read_text())["data"]["captions"] == str(path)


def test_captions_join_the_labels_and_split_by_line(tiny_model, sample_dataset, media, tmp_path):
    labels = tmp_path / "sample.tread" / "labels.jsonl"
    write_labels(labels, ground_truth_labels(sample_dataset))
    path = write_captions(media, LINES, "joined.jsonl")
    data = prepare(
        captions_only(
            path, **{"data.dataset": str(sample_dataset), "data.stages": ["decompose"], "data.eval_fraction": 0.25}
        ),
        labels,
    )
    ids = {e.id for e in data.train} | {e.id for e in data.eval}
    assert (
        sum(i.startswith("caption/") for i in ids) == len(LINES) and sum(i.startswith("decompose/") for i in ids) == 4
    )
    assert (
        sum(e.id.startswith("caption/") for e in data.eval) == 1
        and sum(e.id.startswith("decompose/") for e in data.eval) == 1
    )
    assert data.examples.episodes == [0, 1, 2, 3]


BAD = {  # captions lines, and the error after the file's path (a regex)
    "caption too long": ([{"media": "scene.png", "text": "a" * 301}], ":1: field 'text'"),
    "quote in caption": ([LINES[0], {"media": "scene.png", "text": 'the "red" block'}], ":2: field 'text'"),
    "missing media": (
        [LINES[0], LINES[1], {"media": "gone.mp4", "text": "A robot"}],
        ":3: field 'media': file not found: ",
    ),
    "frames outside the video": (
        [{"media": "clip.mp4", "frames": [50, 5000], "text": "A robot"}],
        r":1: field 'frames': \[50, 5000\) is not a clip",
    ),
    "empty range": ([{"media": "clip.mp4", "frames": [5, 5], "text": "A robot"}], ":1: field 'frames'"),
    "frames of an image": (
        [{"media": "scene.png", "frames": [0, 2], "text": "A robot"}],
        ":1: field 'frames': .* is an image",
    ),
    "corrupt video": ([{"media": "broken.mp4", "text": "A robot"}], ":1: field 'media': cannot read .*broken.mp4"),
    "unknown media type": ([{"media": "captions.jsonl", "text": "A robot"}], ":1: field 'media': .* neither an image"),
    "no text": ([{"media": "scene.png"}], ":1: field 'text': Field required"),
    "unknown field": ([{"media": "scene.png", "text": "A robot", "start": 3}], ":1: field 'start'"),
    "empty file": ([], ": no captions"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_captions_fail_before_any_model_is_loaded(tiny_model, media, tmp_path, case):
    lines, message = BAD[case]
    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("scene.png", "clip.mp4"):
        (folder / name).symlink_to(media / name)
    (folder / "broken.mp4").write_bytes(b"\x00" * 4096)
    path = write_captions(folder, lines)
    out = tmp_path / "out"
    with pytest.raises(FinetuneDataError, match=re.escape(str(path)) + message):
        train(captions_only(path), None, out)
    assert not out.exists()


def test_no_training_data_a_missing_captions_file_and_too_few_lines_to_split(tiny_model, media, tmp_path):
    result = CliRunner().invoke(app, ["finetune", "train", "--config", str(SMOKE)])
    assert result.exit_code == 2 and "no training data: give --labels or --captions" in result.output, result.output
    with pytest.raises(FinetuneDataError, match="captions file not found"):
        train(captions_only(tmp_path / "none.jsonl"), None, tmp_path / "out")
    with pytest.raises(FinetuneDataError, match="1 caption line cannot be split into train and eval"):
        train(captions_only(write_captions(media, LINES[:1], "one.jsonl")), None, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_card_of_another_architecture_fails_before_training(tiny_model, media, tmp_path):
    weights = tmp_path / "qwen2-text"
    weights.mkdir()
    (weights / "config.json").write_text(
        json.dumps({"model_type": "qwen2", "architectures": ["Qwen2ForCausalLM"], "hidden_size": 64})
    )
    card = yaml.safe_load(card_files()[CARD].read_text())
    card.update(name="text-only", weights=str(weights))
    card_file = tmp_path / "text-only.yaml"
    card_file.write_text(yaml.safe_dump(card))
    out = tmp_path / "out"
    path = write_captions(media, LINES, "arch.jsonl")
    with pytest.raises(
        CardError, match=rf"card 'text-only': weights at {weights} are a qwen2 model; tread finetune trains Qwen2.5-VL"
    ):
        train(captions_only(path, **{"model.card": str(card_file)}), None, out)
    assert not out.exists()


def test_a_source_dataset_without_episodes(tiny_model, sample_dataset, tmp_path):
    empty = tmp_path / "empty"
    shutil.copytree(sample_dataset, empty)
    meta = next((empty / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    pq.write_table(pq.read_table(meta).slice(0, 0), meta)
    labels = tmp_path / "empty.tread" / "labels.jsonl"
    write_labels(labels, ground_truth_labels(sample_dataset))
    with pytest.raises(FinetuneDataError, match=r"the source dataset of .* has no episodes"):
        labels_examples(labels, load_config(None, {"dataset": str(empty)}), load_card(CARD))
