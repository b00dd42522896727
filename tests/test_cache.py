"""The request cache: stable keys that change with exactly what decides an answer, and reruns
that send no request whose answer is stored."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from conftest import CountingBackend
from typer.testing import CliRunner

from tread_local.backends.registry import create_backend
from tread_local.cache import CACHE_FILE, RequestCache, model_identity, request_key
from tread_local.cards import MediaPerPrompt, load_card
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.engine import EngineSpec
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels
from tread_local.query import Image, Message, Request, SamplingSettings, Video

FRAMES = np.random.default_rng(0).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
VIDEO = Video(FRAMES, (0, 5, 10, 15), fps=2.0, source_fps=10.0, total_frames=20)
SCHEMA = {"type": "object", "properties": {"a": {"type": "integer"}}}
SAMPLING = SamplingSettings()


def make(text="Segment it.", image=FRAMES[0], video=VIDEO, schema=SCHEMA, sampling=SAMPLING, rid="segment/0/0"):
    return Request(
        rid, (Message("system", ("You label robots.",)), Message("user", (Image(image), text, video))), schema, sampling
    )


@pytest.fixture(scope="module")
def identity(tiny_model):
    return model_identity(load_card("tiny-qwen2.5-vl"))


def test_keys_are_stable_and_ignore_the_request_id_and_backend(identity):
    card = load_card("tiny-qwen2.5-vl")
    assert request_key(make(), identity) == request_key(make(rid="other/9/9"), identity)
    assert model_identity(card.model_copy(update={"backend": "vllm"})) == identity
    # the engine's sizes decide no answer: room for more images per prompt (contact sheets) keeps the keys
    assert model_identity(card.model_copy(update={"media_per_prompt": MediaPerPrompt(images=16, videos=2)})) == identity


def test_keys_change_with_everything_that_decides_the_answer(identity):
    base = request_key(make(), identity)
    pixel = FRAMES[0].copy()
    pixel[3, 4, 1] ^= 1
    frame = FRAMES.copy()
    frame[2, 0, 0, 0] ^= 1
    variants = {
        "text": make(text="Segment it!"),
        "one image pixel": make(image=pixel),
        "one video pixel": make(video=Video(frame, VIDEO.frame_indices, 2.0, 10.0, 20)),
        "frame positions": make(video=Video(FRAMES, (0, 5, 10, 16), 2.0, 10.0, 20)),
        "schema": make(schema=SCHEMA | {"required": ["a"]}),
        "sampling": make(sampling=SamplingSettings(seed=1)),
    }
    for what, request in variants.items():
        assert request_key(request, identity) != base, what
    card = load_card("tiny-qwen2.5-vl")
    budgets = card.model_copy(update={"image": card.image.model_copy(update={"max_pixels": 3136})})
    assert request_key(make(), model_identity(budgets)) != base, "card settings"
    assert request_key(make(), model_identity(card.model_copy(update={"weights": "/elsewhere"}))) != base, "weights"


@pytest.fixture(scope="module")
def backend(tiny_model):
    inner = create_backend("transformers", load_card("tiny-qwen2.5-vl"))
    yield CountingBackend(inner)
    inner.close()


def _forget_labels(out):
    (out / "labels.jsonl").unlink()
    for name in ("D_A", "D_H"):
        shutil.rmtree(out / name)


def test_a_rerun_without_labels_asks_the_model_nothing(backend, sample_dataset, tmp_path):
    overrides = {
        "dataset": str(sample_dataset),
        "output": str(tmp_path / "out"),
        "episodes": [0, 1],
        "sampling": {"temperature": 1.0},
    }
    cfg = load_config(None, overrides)
    first = relabel(cfg, make_backend=lend(backend))
    sent = len(backend.requests)
    assert first.cache_misses == sent and first.cache_hits == 0 and first.done == 2
    before = read_labels(cfg.output_dir / "labels.jsonl")
    _forget_labels(cfg.output_dir)

    again = relabel(cfg, make_backend=lend(backend))
    assert len(backend.requests) == sent, "a stored answer was asked for again"
    assert again.cache_hits == sent and again.cache_misses == 0 and again.done == 2
    after = read_labels(cfg.output_dir / "labels.jsonl")
    for i, rec in before.items():
        assert (after[i].plan, after[i].segments, after[i].repairs) == (rec.plan, rec.segments, rec.repairs)

    # More paraphrases: only stage 3's requests change, stages 1 and 2 come from the cache.
    _forget_labels(cfg.output_dir)
    more = load_config(None, overrides | {"diversify": {"k": 4}})
    third = relabel(more, make_backend=lend(backend))
    new = backend.requests[sent:]
    assert new and all(r.id.startswith("diversify/") for r in new)
    assert third.cache_misses == len(new) and third.cache_hits == 2 * len(before)  # stage 1 and 2 of each episode

    result = CliRunner().invoke(
        app, ["cache", "stats", "--dataset", str(sample_dataset), "--output", str(cfg.output_dir)]
    )
    assert result.exit_code == 0, result.output
    assert f"{sent + len(new)} stored answers" in result.output
    stats = RequestCache(cfg.output_dir / CACHE_FILE).stats()
    assert [(h, m) for _, h, m in stats.runs] == [(0, sent), (sent, 0), (third.cache_hits, len(new))]


def test_the_backend_is_not_started_when_everything_is_cached(backend, sample_dataset, tmp_path, monkeypatch):
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "episodes": [2]})
    relabel(cfg, make_backend=lend(backend))
    _forget_labels(cfg.output_dir)

    def no_engine(spec):
        raise AssertionError(f"the {spec.backend} engine was started")

    monkeypatch.setattr(EngineSpec, "create", no_engine)  # what the run would build its engine with
    summary = relabel(cfg)
    assert summary.done == 1 and summary.load_seconds == 0.0 and summary.cache_misses == 0
