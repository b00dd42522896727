"""Our datasets read by lerobot 0.6.1 itself (in a subprocess with .venv/lerobot-v61 first on PYTHONPATH, installed
by scripts/setup.sh for this machine's Python 3.11; see tests/lerobot_scripts/lerobot_v61_reader.py): D_L's
language columns as lerobot's ``active_at`` and task resolver read them, and D_A / D_H as lerobot 0.6.1's
``LeRobotDataset`` loads them, from a plain source and from one that already has language columns (as
lerobot-annotate leaves a dataset)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SchemaAnswers
from rich.console import Console

from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.formats.lerobot_v3.language import FrameRow, episode_rows, write_language_dataset
from tread_local.labels import read_labels
from tread_local.testing.source_writers import REPO

V61_DIR = Path(os.environ.get("TREAD_LEROBOT_V61_DIR", REPO / ".venv" / "lerobot-v61"))  # scripts/setup.sh
READER = Path(__file__).parents[1] / "lerobot_scripts" / "lerobot_v61_reader.py"
EPISODES = [0, 2]  # the runs label some of the sample's episodes: D_L holds the others too, with their own rows


def read_v61(roots: list[Path], tmp: Path) -> list[dict]:
    """What lerobot 0.6.1 makes of each dataset (one subprocess)."""
    if not (V61_DIR / "lerobot-0.6.1.dist-info").is_dir():
        pytest.fail(f"{V61_DIR}: no lerobot 0.6.1 (run scripts/setup.sh)")
    outs = [tmp / f"{n}.json" for n in range(len(roots))]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(V61_DIR), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_CACHE": str(tmp / "hf_datasets"),
        "HF_LEROBOT_HOME": str(tmp / "lerobot_home"),
    }
    args = [str(x) for pair in zip(roots, outs, strict=True) for x in pair]
    proc = subprocess.run([sys.executable, str(READER), *args], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = [json.loads(out.read_text()) for out in outs]
    assert all(r["version"] == "0.6.1" for r in results)  # lerobot 0.6.1, not the venv's 0.4.4
    return results


def _relabel(dataset: Path, out: Path) -> Path:
    sets = {"dataset": str(dataset), "output": str(out), "episodes": EPISODES, "diversify": {"task_rephrasings": 3}}
    relabel(load_config(None, sets), make_backend=lend(SchemaAnswers()), console=Console(file=io.StringIO()))
    return out


def _theirs(length: int) -> list[FrameRow]:
    """Rows as lerobot-annotate writes them: its own sub-tasks, a memory at the boundary."""
    half = length // 2
    return [
        FrameRow(0, "subtask", "assistant", "their first part"),
        FrameRow(half, "subtask", "assistant", "their second part"),
        FrameRow(half, "memory", "assistant", "the first part is done"),
    ]


@pytest.fixture(scope="module")
def runs(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("v61")
    annotated = tmp / "annotated"
    metas = LeRobotV3Dataset(sample_dataset).episodes
    write_language_dataset(sample_dataset, annotated, {m.index: _theirs(m.length) for m in metas})
    return {"plain": _relabel(sample_dataset, tmp / "plain"), "annotated": _relabel(annotated, tmp / "annotated.out")}


@pytest.fixture(scope="module")
def reads(runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    which = {
        "plain D_A": runs["plain"] / "D_A",
        "plain D_H": runs["plain"] / "D_H",
        "D_L": runs["annotated"] / "D_L",
        "D_A": runs["annotated"] / "D_A",
        "D_H": runs["annotated"] / "D_H",
    }
    return dict(zip(which, read_v61(list(which.values()), tmp_path_factory.mktemp("v61_reads")), strict=True))


def test_lerobot_061_finds_each_frames_subtask_plan_and_task_in_d_l(runs: dict[str, Path], reads: dict) -> None:
    got = reads["D_L"]
    assert got["has_language_columns"]
    labels = read_labels(runs["annotated"] / "labels.jsonl")
    metas = {m.index: m for m in LeRobotV3Dataset(runs["annotated"] / "D_L").episodes}
    drawn: dict[int, set[str]] = {}
    for n, frame in enumerate(got["frames"]):
        rec = labels.get(frame["episode"])
        assert frame["events"] == 0
        half = metas[frame["episode"]].length // 2
        assert frame["memory"] == (None if frame["frame"] < half else "the first part is done"), n  # theirs, kept
        if rec is None:  # an episode the run did not label keeps its rows, and lerobot's own task
            assert frame["subtask"] == ("their first part" if frame["frame"] < half else "their second part"), n
            assert frame["plan"] is None and frame["task"] == metas[frame["episode"]].tasks[0], n
            continue
        (seg,) = [s for s in rec.segments if s.start_frame <= frame["frame"] < s.end_frame]
        assert frame["subtask"] == seg.label, n
        assert frame["plan"].splitlines()[0] == f"1. {seg.label}", n
        assert frame["task"] in [rec.instruction, *rec.task_paraphrases], n
        drawn.setdefault(frame["episode"], set()).add(frame["task"])
    assert sorted(drawn) == EPISODES and len(got["frames"]) == sum(m.length for m in metas.values())
    assert all(len(tasks) > 1 for tasks in drawn.values())  # the resolver rotates through the rephrasings
    assert all(item["same_rows"] and item["frame_shape"][0] == 3 for item in got["items"])
    assert len(got["items"]) == 2 * len(metas)


@pytest.mark.parametrize("variant", ["D_A", "D_H"])
def test_lerobot_061_loads_d_a_and_d_h_with_the_rows_of_their_time_range(
    runs: dict[str, Path], reads: dict, variant: str
) -> None:
    for run, got in ((runs["plain"], reads[f"plain {variant}"]), (runs["annotated"], reads[variant])):
        annotated = run == runs["annotated"]
        assert got["has_language_columns"] == annotated  # as D has them or not
        segments = [(e, s) for e, rec in sorted(read_labels(run / "labels.jsonl").items()) for s in rec.segments]
        tasks = {item["episode"]: item["task"] for item in got["items"]}
        assert [tasks[e] for e in sorted(tasks)] == [s.label if variant == "D_A" else s.chosen for _, s in segments]
        assert all(frame["task"] == tasks[frame["episode"]] for frame in got["frames"])  # no task_aug rows
        if not annotated:
            assert all(frame["subtask"] is None for frame in got["frames"])
            continue
        d = LeRobotV3Dataset(run.parent / "annotated")
        for frame in got["frames"]:  # the sub-task D had active at the same source frame
            source_episode, seg = segments[frame["episode"]]
            table = d.episode_table(source_episode)
            (persistent, _), t = episode_rows(table), table["timestamp"][seg.start_frame + frame["frame"]].as_py()
            active = max(
                (r for r in persistent if r["style"] == "subtask" and r["timestamp"] <= t), key=lambda r: r["timestamp"]
            )
            assert frame["subtask"] == active["content"]
