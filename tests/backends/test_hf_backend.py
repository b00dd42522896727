"""The transformers engine on the tiny random model: every answer must be schema-valid JSON."""

from __future__ import annotations

import json
import re
from decimal import Decimal
from enum import Enum
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pytest
import torch
from lmformatenforcer import JsonSchemaParser, TokenEnforcer
from pydantic import BaseModel, ConfigDict, Field

from tread_local.backends.base import BackendError
from tread_local.backends.grammar import MAX_FRACTION_DIGITS, NumberRange, _CompactJson
from tread_local.backends.hf import TransformersBackend
from tread_local.backends.options import TransformersOptions
from tread_local.cards import load_card
from tread_local.query import Image, Message, Request, SamplingSettings, Video

MAX_TOKENS = 256


class Phase(str, Enum):  # noqa: UP042 - the (str, Enum) form a user writes; StrEnum changes str()
    REACH = "reach"
    GRASP = "grasp"
    LIFT = "lift"


class Grasp(BaseModel):
    model_config = ConfigDict(extra="forbid")
    object: Annotated[str, Field(pattern=r"^[a-z][a-z ]{2,24}$")]
    gripper: Literal["open", "closed"]
    width_cm: float = Field(ge=0.5, le=12.0)


class Plan(BaseModel):
    """Nested objects, an array of them, a free string with a length range, a small integer."""

    model_config = ConfigDict(extra="forbid")
    task: str = Field(min_length=3, max_length=40)
    grasps: list[Grasp] = Field(min_length=2, max_length=3)
    priority: int = Field(ge=1, le=5)


class Timing(BaseModel):
    """Exclusive bounds, negative integers, a $ref enum, a boolean and an optional field."""

    model_config = ConfigDict(extra="forbid")
    start_s: float = Field(gt=0, lt=30)
    offset: int = Field(ge=-20, le=-3)
    phase: Phase
    success: bool
    note: Annotated[str, Field(max_length=12)] | None = None


class Labels(BaseModel):
    """Enum arrays, an exact-length array of labels with punctuation, other patterns (one with
    "any character"), a numeric literal, a constant."""

    model_config = ConfigDict(extra="forbid")
    tags: list[Literal["pick", "place", "push", "open the drawer"]] = Field(min_length=1, max_length=4)
    labels: list[Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9 ,'()/-]{1,30}$")]] = Field(
        min_length=3, max_length=3
    )
    code: Annotated[str, Field(pattern=r"^[A-Z]{2}-[0-9]{3}$")]
    anything: Annotated[str, Field(pattern=r"^.{3,10}$")]
    step: Literal[1, 2, 3]
    subtask: Literal["put the mug in the drawer"]


class Code(BaseModel):
    """A pattern small enough for the library's own (slow) token walk."""

    code: Annotated[str, Field(pattern=r"^[a-c]{1,3}$")]
    note: Annotated[str, Field(max_length=8)] | None = None


MODELS = [Plan, Timing, Labels]
RNG = np.random.default_rng(0)
IMAGE = RNG.integers(0, 256, (120, 160, 3), dtype=np.uint8)
FRAMES = RNG.integers(0, 256, (16, 128, 128, 3), dtype=np.uint8)


def video(fps: float = 2.0, source_fps: float = 20.0, frames: np.ndarray = FRAMES) -> Video:
    step = round(source_fps / fps)
    return Video(frames, tuple(range(0, len(frames) * step, step)), fps, source_fps, len(frames) * step)


INPUTS: dict[str, tuple[object, ...]] = {"text": (), "image": (Image(IMAGE),), "video": (video(),)}


def request(
    model: type[BaseModel], media: tuple[object, ...] = (), *, sampling: SamplingSettings | None = None, rid: str = "r"
) -> Request:
    prompt = f"Answer with a {model.__name__} for this robot episode."
    return Request(
        rid,
        (Message("user", (*media, prompt)),),
        model.model_json_schema(),
        sampling or SamplingSettings(max_tokens=MAX_TOKENS),
    )


def outside_strings(text: str) -> str:
    """The characters of a JSON text (without escapes) that are not inside string literals."""
    kept, inside = [], False
    for c in text:
        if c == '"':
            inside = not inside
        elif not inside:
            kept.append(c)
    return "".join(kept)


@pytest.fixture(scope="module")
def backend(tiny_model: Path) -> TransformersBackend:
    # one thread: the tiny model gains nothing from two, and loses a lot when other jobs share the CPU
    return TransformersBackend(load_card("tiny-qwen2.5-vl"), TransformersOptions(threads=1))


@pytest.mark.parametrize("media", INPUTS, ids=str)
@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__name__)
def test_answers_are_schema_valid_json(backend: TransformersBackend, model: type[BaseModel], media: str) -> None:
    (answer,) = backend.generate([request(model, INPUTS[media], rid=f"{model.__name__}-{media}")])
    assert answer.request_id == f"{model.__name__}-{media}"
    model.model_validate_json(answer.text)
    assert " " not in outside_strings(answer.text)  # no whitespace between JSON tokens
    assert 0 < answer.completion_tokens < MAX_TOKENS  # ended with <|im_end|>, far from the limit
    assert answer.prompt_tokens > 20 and answer.seconds > 0


@pytest.mark.parametrize("model", [Timing, Labels], ids=lambda m: m.__name__)
def test_sampled_answers_are_valid_and_seeded(backend: TransformersBackend, model: type[BaseModel]) -> None:
    sampling = SamplingSettings(temperature=1.0, top_p=0.9, max_tokens=MAX_TOKENS, seed=7)
    first, second = backend.generate([request(model, sampling=sampling), request(model, sampling=sampling)])
    model.model_validate_json(first.text)
    assert first.text == second.text  # same seed, same answer
    assert first.text != backend.generate([request(model)])[0].text  # and not the greedy one


def test_greedy_is_deterministic_and_batching_does_not_change_answers(backend, monkeypatch) -> None:
    # three prompts of different lengths, so that the batch is left-padded
    requests = [request(Timing, INPUTS[media], rid=media) for media in ("text", "image", "video")]
    alone = [backend.generate([r])[0] for r in requests]
    assert backend.generate(requests[:1])[0].text == alone[0].text
    monkeypatch.setattr(backend, "batch_size", 2)
    together = backend.generate(requests)  # a batch of 2, then 1
    assert [a.text for a in together] == [a.text for a in alone]
    monkeypatch.setattr(backend, "batch_size", 3)
    together = backend.generate(requests)
    assert [a.request_id for a in together] == ["text", "image", "video"]
    assert [a.text for a in together] == [a.text for a in alone]
    assert [a.prompt_tokens for a in together] == [a.prompt_tokens for a in alone]


def test_vision_tokens_in_the_prompt_follow_the_card_budget(backend: TransformersBackend) -> None:
    one_token = SamplingSettings(max_tokens=1)  # only the prompt matters here
    text, image, clip = backend.generate([request(Timing, media, sampling=one_token) for media in INPUTS.values()])
    # 120x160 within 3136..12544 px -> 84x112 -> 12 tokens; 16 frames of 128x128 at 3136 px -> 8 x 4 tokens;
    # each also adds <|vision_start|> and <|vision_end|>
    assert image.prompt_tokens - text.prompt_tokens == 12 + 2
    assert clip.prompt_tokens - text.prompt_tokens == 32 + 2
    assert text.completion_tokens == 1


@pytest.mark.parametrize(("fps", "spacing"), [(2.0, 2), (1.0, 4), (0.5, 8)])
def test_video_fps_sets_temporal_position_ids(backend: TransformersBackend, fps: float, spacing: int) -> None:
    inputs = backend._inputs([request(Timing, (video(fps=fps),))])
    assert inputs["second_per_grid_ts"].tolist() == [2 / fps]  # 2 frames per temporal patch
    positions, _ = backend._model.model.get_rope_index(
        inputs["input_ids"],
        inputs["mm_token_type_ids"],
        video_grid_thw=inputs["video_grid_thw"],
        second_per_grid_ts=inputs["second_per_grid_ts"],
        attention_mask=inputs["attention_mask"],
    )
    temporal = positions[0, 0][inputs["input_ids"][0] == 151656].unique()
    # Qwen2.5-VL: 2 position ids per second (tokens_per_second), one step per temporal patch
    assert len(temporal) == 8 and set(temporal.diff().tolist()) == {spacing}


def test_video_whose_fps_disagrees_with_its_frames_is_refused(backend: TransformersBackend) -> None:
    wrong = Video(FRAMES, tuple(range(0, 160, 10)), fps=4.0, source_fps=20.0, total_frames=160)
    with pytest.raises(BackendError, match="fps"):
        backend.generate([request(Timing, (wrong,))])


def test_few_shot_turns_are_part_of_the_prompt(backend: TransformersBackend) -> None:
    example = '{"start_s":1.5,"offset":-4,"phase":"grasp","success":true}'
    messages = (
        Message("system", ("You label robot episodes.",)),
        Message("user", ("Example episode.",)),
        Message("assistant", (example,)),
        Message("user", ("This episode.",)),
    )
    answer = backend.generate([Request("fs", messages, Timing.model_json_schema(), SamplingSettings())])[0]
    expected = (
        "<|im_start|>system\nYou label robot episodes.<|im_end|>\n"
        "<|im_start|>user\nExample episode.<|im_end|>\n"
        f"<|im_start|>assistant\n{example}<|im_end|>\n"
        "<|im_start|>user\nThis episode.<|im_end|>\n"
        "<|im_start|>assistant\n"
    )
    assert answer.prompt_tokens == len(backend._tokenizer(expected)["input_ids"])
    Timing.model_validate_json(answer.text)


def test_missing_weights_say_how_to_get_them(tmp_path: Path) -> None:
    tiny = load_card("tiny-qwen2.5-vl").model_copy(update={"weights": str(tmp_path / "absent")})
    with pytest.raises(BackendError, match=r"tread model build-tiny .*absent"):
        TransformersBackend(tiny)
    real = tiny.model_copy(update={"name": "qwen2.5-vl-7b-instruct"})
    with pytest.raises(BackendError, match="Hugging Face cache"):
        TransformersBackend(real)


def test_prompt_longer_than_max_model_len_fails_alone(backend: TransformersBackend, monkeypatch) -> None:
    monkeypatch.setattr(backend, "card", backend.card.model_copy(update={"max_model_len": 512}))
    monkeypatch.setattr(backend, "batch_size", 3)
    text = "pick up the bowl " * 200
    long = Request("long", (Message("user", (text,)),), Timing.model_json_schema(), SamplingSettings())
    short = request(Timing)
    answers = backend.generate([short, long, short])
    assert [a.request_id for a in answers] == [short.id, "long", short.id]
    assert "max_model_len 512" in answers[1].error and answers[1].prompt_tokens > 512
    assert (
        answers[0].error is None and answers[0].text == answers[2].text and Timing.model_validate_json(answers[0].text)
    )


def test_bad_requests_are_refused_clearly(backend: TransformersBackend) -> None:
    class Unique(BaseModel):
        ids: set[int] = Field(max_length=3)

    class Both(BaseModel):
        pattern: str = Field(pattern="^[a-z]+$", max_length=5)  # a field named like the keyword

    with pytest.raises(BackendError, match="uniqueItems"):
        backend.generate([request(Unique)])
    with pytest.raises(BackendError, match="pattern and a length"):
        backend.generate([request(Both)])
    with pytest.raises(BackendError, match="uint8"):
        backend.generate([request(Timing, (Image(IMAGE.astype(np.float32)),))])
    # an image the processor cannot take is data, not a bug: that request fails, the others are answered
    thin = request(Timing, (Image(np.zeros((2, 600, 3), dtype=np.uint8)),), rid="thin")
    refused, fine = backend.generate([thin, request(Timing)])
    assert re.search("processor refused.*aspect ratio", refused.error) and fine.error is None


@pytest.mark.parametrize(
    ("numbers", "good", "bad"),
    [
        (
            NumberRange(integer=True, low=Decimal(-20), high=Decimal(-3)),
            ["-20", "-3", "-15"],
            ["-2", "-21", "3", "-0", "-3.0"],
        ),
        (
            NumberRange(integer=False, low=Decimal(0), low_inclusive=False, high=Decimal(30), high_inclusive=False),
            ["0.0001", "29.9999", "7"],
            ["0", "0.0", "30", "30.0", "-1", "1e3", "1."],
        ),
        (
            NumberRange(integer=False, low=Decimal("0.5"), high=Decimal("12.0")),
            ["0.5", "12", "12.0000", "3.25"],
            ["0.4999", "12.0001", "012"],
        ),
        (NumberRange(integer=False), ["0", "-0.5", "999999999999999"], ["1.23456", "1234567890123456", "-0", "+1"]),
    ],
)
def test_number_ranges(numbers: NumberRange, good: list[str], bad: list[str]) -> None:
    def writable(text: str) -> bool:
        return all(text[i] in numbers.next_characters(text[:i]) for i in range(len(text))) and numbers.allows(text)

    assert all(writable(t) for t in good), [t for t in good if not writable(t)]
    assert not any(writable(t) for t in bad), [t for t in bad if writable(t)]
    assert numbers.next_characters("1." + "0" * MAX_FRACTION_DIGITS) == ""  # no digit past the limit


def test_every_prefix_of_a_bounded_number_can_be_finished() -> None:
    numbers = NumberRange(integer=False, low=Decimal("-2.5"), high=Decimal("0.75"))
    frontier, seen = [""], 0
    while frontier and seen < 3000:  # walk every writable text; each must lead to an allowed number
        text = frontier.pop()
        seen += 1
        following = numbers.next_characters(text)
        assert following or numbers.allows(text), text
        if numbers.allows(text):
            assert Decimal("-2.5") <= Decimal(text) <= Decimal("0.75")
            json.loads(text)
        frontier.extend(text + c for c in following)


def walk(backend: TransformersBackend, allowed, text: str) -> set[int]:
    """Feed `text` token by token (each must be allowed) and return the ids allowed after it."""
    ids = backend._tokenizer.encode("<|im_start|>assistant\n")
    current = set(allowed(ids).tolist())
    for token in backend._tokenizer.encode(text):
        assert token in current, (text, backend._tokenizer.decode([token]))
        ids.append(token)
        current = set(allowed(ids).tolist())
    return current


def test_grammar_closes_the_libraries_loopholes(backend: TransformersBackend) -> None:
    def next_texts(text: str) -> list[str]:
        allowed = backend._grammar.allowed_tokens(Timing.model_json_schema())
        return [backend._tokenizer.decode([i]) for i in walk(backend, allowed, text)]

    answered = '{"start_s":1.5,"offset":-3,"phase":"lift","success":true,'
    after_comma = next_texts(answered)
    assert after_comma and all(t.startswith('"') for t in after_comma)  # no `,}`: only the optional key
    string_start = next_texts(answered + '"note":"')
    assert len(string_start) > 10000 and not any(t.startswith(" ") for t in string_start)
    assert any(t.startswith(" ") for t in next_texts(answered + '"note":"a'))  # spaces inside are fine
    assert not any(t.startswith(" ") for t in next_texts('{"start_s":'))


@pytest.mark.parametrize("prefix", ['{"code":"', '{"code":"a', '{"code":"abc'])
def test_pattern_fast_path_matches_the_library(backend: TransformersBackend, prefix: str) -> None:
    grammar = backend._grammar
    fast = walk(backend, grammar.allowed_tokens(Code.model_json_schema()), prefix)
    parser = _CompactJson(JsonSchemaParser(Code.model_json_schema(), grammar._config))
    library = TokenEnforcer(grammar._data, parser)  # the library's walk of the token tree
    parser.config = grammar._config
    slow = walk(backend, lambda ids: torch.tensor(library.get_allowed_tokens(ids).allowed_tokens), prefix)
    assert fast == slow and fast


def test_backends_on_one_tokenizer_share_its_grammar(backend: TransformersBackend, tiny_model: Path) -> None:
    """Indexing the vocabulary takes seconds: a backend loaded again in this process reuses the grammar, and a
    tokenizer that differs (one more added token) gets its own."""
    from transformers import AutoTokenizer

    from tread_local.backends.grammar import json_grammar

    again = AutoTokenizer.from_pretrained(tiny_model)
    assert json_grammar(again, backend._end_id) is backend._grammar
    again.add_tokens(["<|tread_probe|>"], special_tokens=True)
    other = json_grammar(again, backend._end_id)
    assert other is not backend._grammar
    assert json_grammar(again, backend._end_id) is other
