import json

import pytest
from pydantic import ValidationError

from tread_local.schemas import (
    json_schema,
    paraphrases_model,
    plan_model,
    segmentation_json,
    segmentation_model,
    segmentation_times,
    time_grid,
)

PLAN = ("grasp the red block", "lift the red block", "place the red block on the plate")


def walk(node):
    """Every sub-schema of a JSON schema."""
    if isinstance(node, dict):
        yield node
        for v in node.values():
            yield from walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from walk(v)


@pytest.mark.parametrize(
    "schema",
    [json_schema(plan_model(8)), json_schema(segmentation_model(PLAN, 6.3, 0.1)), json_schema(paraphrases_model(3))],
    ids=["plan", "segmentation", "paraphrases"],
)
def test_every_field_is_bounded(schema):
    """Strings need a pattern/enum/const, numbers an enum, arrays maxItems: else a random model may never stop."""
    for node in walk(schema):
        t = node.get("type")
        if t == "string":
            assert "pattern" in node or "enum" in node or "const" in node, node
        if t in ("number", "integer"):
            assert "enum" in node, node
        if t == "array":
            assert "maxItems" in node, node
        if t == "object":
            assert node.get("additionalProperties") is False, node


def test_plan_bounds():
    model = plan_model(3)
    assert model.model_validate_json('{"subtasks":["grasp the mug"]}').subtasks == ["grasp the mug"]
    for bad in ('{"subtasks":[]}', '{"subtasks":["a b","c d","e f","g h"]}', '{"subtasks":["1 starts with a digit"]}',
                '{"subtasks":["has a \\" quote"]}', '{"subtasks":["' + "x" * 81 + '"]}', '{"subtasks":["ok ok"],"extra":1}'):
        with pytest.raises(ValidationError):
            model.model_validate_json(bad)


def test_time_grid_covers_the_duration():
    assert time_grid(1.0, 0.25) == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert time_grid(0.9, 0.5) == [0.0, 0.5, 0.9]
    assert time_grid(6.3, 0.1)[-1] == 6.3 and len(time_grid(6.3, 0.1)) == 64


def test_segmentation_fixes_count_order_and_times():
    model = segmentation_model(PLAN, 3.0, 0.5)
    schema = json_schema(model)
    assert schema["required"] == ["subtask_1", "subtask_2", "subtask_3"]
    good = segmentation_json(list(PLAN), [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0)])
    assert segmentation_times(model.model_validate_json(good)) == [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0)]
    wrong_label = good.replace("lift the red block", "lift the blue block")
    beyond = segmentation_json(list(PLAN), [(0.0, 1.0), (1.0, 2.0), (2.0, 3.5)])
    off_grid = segmentation_json(list(PLAN), [(0.0, 1.0), (1.0, 2.2), (2.2, 3.0)])
    missing = json.dumps({k: v for k, v in json.loads(good).items() if k != "subtask_3"})
    for bad in (wrong_label, beyond, off_grid, missing):
        with pytest.raises(ValidationError):
            model.model_validate_json(bad)


def test_paraphrases_exactly_k():
    model = paraphrases_model(2)
    assert len(model.model_validate_json('{"paraphrases":["grab the mug","take the cup"]}').paraphrases) == 2
    with pytest.raises(ValidationError):
        model.model_validate_json('{"paraphrases":["grab the mug"]}')
