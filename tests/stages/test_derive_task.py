"""decompose.derive_task: where an instruction says nothing (empty, too short, a placeholder), stage 1 says the task
from the episode's video with its plan, and the later stages and D_L's task_aug rows use it."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import SchemaAnswers
from rich.console import Console

from tread_local.cards import load_card
from tread_local.config import RunConfig, load_config
from tread_local.engine import run_sampling
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.formats.lerobot_v3 import write_dataset
from tread_local.formats.lerobot_v3.language import LANGUAGE_PERSISTENT
from tread_local.labels import read_labels
from tread_local.query import Image, Video
from tread_local.stages import StageContext
from tread_local.stages.decompose import DecomposeStage
from tread_local.testing.coded_frames import FPS, coded_episode

CAMERA = "observation.images.front"
TASKS = ("debug", "pick up the red block and put it in the bowl")


def _stage(**decompose) -> DecomposeStage:
    config = RunConfig(dataset=Path("x"), decompose=decompose)
    card = load_card("tiny-qwen2.5-vl")
    return DecomposeStage(StageContext(config, card, CAMERA, run_sampling(card, config)))


@pytest.mark.parametrize(
    ("mode", "derived"),
    [
        ("off", [False, False, False, False, False]),
        ("if_short", [True, True, True, True, False]),
        ("always", [True, True, True, True, True]),
    ],
)
def test_which_instructions_are_derived(mode: str, derived: list[bool]) -> None:
    stage = _stage(derive_task=mode)
    instructions = ["", "  ", "Debug", "grasp it", "pick up the red block"]
    assert [stage.derives(text) for text in instructions] == derived


def test_the_settings_and_templates_change_only_where_tasks_are_derived() -> None:
    off, on = RunConfig(dataset=Path("x")), RunConfig(dataset=Path("x"), decompose={"derive_task": "if_short"})
    assert DecomposeStage.settings_read(off) == DecomposeStage.settings_fields
    assert "decompose.derive_task" in DecomposeStage.settings_read(on)
    assert DecomposeStage.prompt_sha256(off) != DecomposeStage.prompt_sha256(on)


def test_a_placeholder_task_is_said_from_the_video_and_used_downstream(tmp_path: Path) -> None:
    dataset = tmp_path / "D"
    write_dataset(dataset, fps=FPS, episodes=[coded_episode(e, 30, t, (CAMERA,)) for e, t in enumerate(TASKS)])
    out = tmp_path / "out"
    backend = SchemaAnswers()
    sets = {
        "dataset": str(dataset),
        "output": str(out),
        "camera": CAMERA,
        "decompose": {"derive_task": "if_short"},
        "diversify": {"task_rephrasings": 2},
    }
    summary = relabel(load_config(None, sets), make_backend=lend(backend), console=Console(file=io.StringIO()))
    assert summary.done == 2, summary.failures
    requests = {r.id: r for r in backend.requests}
    derived, plain = requests["decompose/0/0"], requests["decompose/1/0"]
    assert [type(p) for p in derived.messages[0].content] == [Video, str] and '"debug"' in derived.messages[0].content[
        1
    ]
    assert "task" in derived.schema["properties"]
    assert [type(p) for p in plain.messages[0].content] == [Image, str] and "task" not in plain.schema["properties"]

    labels = read_labels(out / "labels.jsonl")
    task = labels[0].task
    assert task and task != "debug" and labels[0].task_text == task
    assert labels[1].task is None and '"task"' not in (out / "labels.jsonl").read_text().splitlines()[1]
    assert f'"{task}"' in requests["segment/0/0"].messages[0].content[-1]  # stage 2 is told the derived task
    rephrase = [r for r in backend.requests if r.id.startswith("diversify/0/")][-1]
    assert f'"{task}"' in rephrase.messages[0].content[-1]

    table = pq.read_table(next((out / "D_L" / "data").rglob("*.parquet")))
    first = table[LANGUAGE_PERSISTENT].to_pylist()[0]  # episode 0's first frame
    tasks = [r["content"] for r in first if r["style"] == "task_aug"]
    assert tasks[0] == task and "debug" not in tasks and len(tasks) == 3
    assert json.loads((out / "summary.json").read_text())["done"] == 2
