"""Pydantic models of every VLM answer; the decoder's JSON schema is generated from them.

Every field is bounded so that grammar-constrained decoding terminates even with a random
model: strings by a pattern whose quantifier caps the length (lm-format-enforcer cannot combine
a pattern with maxLength), list lengths by minItems/maxItems, and times by an enum of the
allowed values (lm-format-enforcer ignores minimum/maximum, and an unbounded number never ends).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import itertools
import json
from collections.abc import Iterator, Sequence
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationInfo,
    WithJsonSchema,
    create_model,
    model_validator,
)

# A sub-task label or paraphrase: starts with a letter, at most 80 characters, no control
# characters or quotes, so that the text is safe as a LeRobot task string and a prompt. Periods are
# allowed: the paper's own labels end with one ("place the white mug on the plate.").
LABEL_PATTERN = r"^[A-Za-z][A-Za-z0-9 ,.'()/-]{1,79}$"
Label = Annotated[str, Field(pattern=LABEL_PATTERN)]


class _Answer(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def json_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON schema handed to the decoder for answers validated by `model`."""
    return model.model_json_schema()


def plan_model(max_subtasks: int) -> type[_Answer]:
    """Stage 1 (decompose): the ordered sub-task list, 1..max_subtasks items."""
    return create_model(
        "Plan",
        __base__=_Answer,
        subtasks=(list[Label], Field(min_length=1, max_length=max_subtasks)),
    )


def derived_plan_model(max_subtasks: int) -> type[_Answer]:
    """Stage 1 with decompose.derive_task: the task the video shows, as one instruction, and its sub-task list."""
    return create_model(
        "DerivedPlan",
        __base__=_Answer,
        task=(Label, ...),
        subtasks=(list[Label], Field(min_length=1, max_length=max_subtasks)),
    )


def time_grid(duration_s: float, resolution_s: float) -> list[float]:
    """Allowed answer times in seconds: 0, r, 2r, ... up to the episode's duration (inclusive)."""
    n = int(duration_s / resolution_s + 1e-9)
    grid = [round(i * resolution_s, 6) for i in range(n + 1)]
    if grid[-1] < round(duration_s, 6):
        grid.append(round(duration_s, 6))
    return grid


@functools.lru_cache(maxsize=64)
def time_type(duration_s: float, resolution_s: float) -> Any:
    """A stage-2 time: one of `time_grid(duration_s, resolution_s)`, a JSON number (strict: no strings).

    The JSON schema is the one pydantic writes for a Literal of the grid (an enum of numbers), but
    checking membership in a set costs pydantic far less to build than a Literal of a hundred
    values, and stage 2 builds a model per episode duration."""
    grid = time_grid(duration_s, resolution_s)
    allowed = frozenset(grid)

    def on_grid(t: float) -> float:
        if t not in allowed:
            raise ValueError(
                f"{t} is not one of the allowed times (multiples of {resolution_s:g} s from 0 to {duration_s:g})"
            )
        return t

    return Annotated[float, Strict(), AfterValidator(on_grid), WithJsonSchema({"enum": grid, "type": "number"})]


class _Segmentation(_Answer):
    @model_validator(mode="after")
    def _labels_of_the_plan(self, info: ValidationInfo) -> _Segmentation:
        plan = (info.context or {}).get("plan")
        if plan is None or len(plan) != len(type(self).model_fields):
            raise ValueError(
                f"a segmentation of {len(type(self).model_fields)} sub-tasks is validated with context={{'plan': "
                f"[...]}}"
            )
        for key, label in zip(type(self).model_fields, plan, strict=True):
            if getattr(self, key).subtask != label:
                raise ValueError(f"{key}.subtask is {getattr(self, key).subtask!r}, not the plan's {label!r}")
        return self


@functools.lru_cache(maxsize=64)
def segmentation_model(subtasks: int, duration_s: float, resolution_s: float) -> type[_Answer]:
    """Stage 2 (segment): start/end seconds for each of `subtasks` sub-tasks, in plan order.

    The number and order of the sub-tasks are fixed by the schema: one required key per
    sub-task (`subtask_1`, `subtask_2`, ...), each holding the sub-task's label, and times drawn
    from `time_grid(duration_s, resolution_s)`. The labels are the episode's plan: an answer is
    validated with `context={"plan": plan}` (another label is an error) and asked for with
    `segmentation_schema(plan, ...)`, this model's schema with each label a constant. One model per
    count and grid rather than per plan: pydantic takes milliseconds to build one, and every episode
    has its own plan.
    """
    Time = time_type(duration_s, resolution_s)
    fields: dict[str, Any] = {}
    for i in range(1, subtasks + 1):
        segment = create_model(f"Segment{i}", __base__=_Answer, subtask=(str, ...), start=(Time, ...), end=(Time, ...))
        fields[f"subtask_{i}"] = (segment, ...)
    return create_model("Segmentation", __base__=_Segmentation, **fields)


@functools.lru_cache(maxsize=64)
def _segmentation_schema(subtasks: int, duration_s: float, resolution_s: float) -> dict[str, Any]:
    return json_schema(segmentation_model(subtasks, duration_s, resolution_s))


def segmentation_schema(plan: Sequence[str], duration_s: float, resolution_s: float) -> dict[str, Any]:
    """The decoder's JSON schema for stage 2: `segmentation_model`'s, with each sub-task's label the
    constant that the plan gives it (what validating with context={"plan": plan} accepts): the schema
    pydantic writes for a `Literal` of the label."""
    schema = copy.deepcopy(_segmentation_schema(len(plan), duration_s, resolution_s))
    for i, label in enumerate(plan, start=1):
        schema["$defs"][f"Segment{i}"]["properties"]["subtask"] = {"const": label, "title": "Subtask", "type": "string"}
    return schema


def segmentation_times(answer: BaseModel) -> list[tuple[float, float]]:
    """(start, end) seconds per sub-task, in plan order, from a validated segmentation answer."""
    return [(float(s.start), float(s.end)) for s in (getattr(answer, k) for k in type(answer).model_fields)]


def segmentation_json(plan: list[str], times: list[tuple[float, float]]) -> str:
    """A segmentation answer as the model should write it (the few-shot examples' model turns)."""
    answer = {
        f"subtask_{i}": {"subtask": label, "start": round(s, 6), "end": round(e, 6)}
        for i, (label, (s, e)) in enumerate(zip(plan, times, strict=True), start=1)
    }
    return json.dumps(answer, separators=(",", ":"))  # no whitespace, as the decoder is constrained


def paraphrases_model(k: int) -> type[_Answer]:
    """Stage 3 (diversify): exactly k paraphrases of one sub-task label."""
    return create_model(
        "Paraphrases",
        __base__=_Answer,
        paraphrases=(list[Label], Field(min_length=k, max_length=k)),
    )


# A caption: starts with a letter or digit, at most 300 characters of text and plain punctuation
# (no quotes, backslashes or control characters, as for labels).
CAPTION_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9 ,.;:!?'()/%&+-]{0,299}$"


class Caption(_Answer):
    """A captioning request's answer: one caption of an image or a video clip."""

    caption: Annotated[str, Field(pattern=CAPTION_PATTERN)]


def simplest_answer(schema: dict[str, Any], texts: Sequence[str] = ()) -> str:
    """A JSON answer that `schema` (objects, arrays, strings, enums, consts, local $refs) allows,
    made without a model: the dry run's answers, and tests' fake servers'. Strings are distinct
    within the answer, salted with a digest of `texts` (the request's text) when given; arrays take
    min(3, maxItems) items (at least minItems); the enum fields (stage 2's times) take evenly spaced
    values from the first allowed to the last, consecutive pairs sharing one, so sub-tasks tile."""
    salt = "answer " + hashlib.sha256(json.dumps(list(texts)).encode()).hexdigest()[:8] if texts else "the answer"
    filled = _fill(schema, schema, itertools.count(), itertools.count(), _count_enums(schema, schema), salt)
    return json.dumps(filled, separators=(",", ":"))


def _resolve(node: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    return root["$defs"][node["$ref"].rsplit("/", 1)[1]] if "$ref" in node else node


def _items(node: dict[str, Any]) -> int:
    return max(node.get("minItems", 1), min(3, node.get("maxItems", 3)))


def _count_enums(node: dict[str, Any], root: dict[str, Any]) -> int:
    node = _resolve(node, root)
    if "enum" in node:
        return 1
    if node.get("type") == "object":
        return sum(_count_enums(sub, root) for sub in node["properties"].values())
    if node.get("type") == "array":
        return _items(node) * _count_enums(node["items"], root)
    return 0


def _fill(
    node: dict[str, Any], root: dict[str, Any], names: Iterator[int], enums: Iterator[int], total: int, salt: str
) -> object:
    node = _resolve(node, root)
    if "const" in node:
        return node["const"]
    if "enum" in node:
        k, values = next(enums), node["enum"]
        share = ((k + 1) // 2) / max(total // 2, 1)  # 0, 1/n, 1/n, 2/n, 2/n, ... 1
        return values[min(round(share * (len(values) - 1)), len(values) - 1)]
    if node.get("type") == "object":
        return {key: _fill(sub, root, names, enums, total, salt) for key, sub in node["properties"].items()}
    if node.get("type") == "array":
        return [_fill(node["items"], root, names, enums, total, salt) for _ in range(_items(node))]
    if node.get("type") == "string":
        return f"variant {next(names)} of {salt}"
    raise ValueError(f"no simple answer for schema {node}")
