"""lerobot 0.6's language columns (tread_local/formats/lerobot_v3/language.py): D_L written beside D_A / D_H, its
schema, the rules a row keeps, a source that already has the columns, and the sub-episodes D_A / D_H cut from one.
lerobot 0.6.1's own reading of D_L is in tests/formats/test_lerobot_v61.py."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SchemaAnswers
from rich.console import Console

from tread_local.config import load_config
from tread_local.episodes import EpisodeError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.language import language_rows
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset, SubEpisode, write_dataset, write_subepisodes
from tread_local.formats.lerobot_v3.language import (
    COLUMN_TYPES,
    LANGUAGE_EVENTS,
    LANGUAGE_PERSISTENT,
    FrameRow,
    broadcast_column,
    episode_rows,
    events_column,
    for_subepisode,
    write_language_dataset,
)
from tread_local.labels import read_labels
from tread_local.testing.coded_frames import FPS, coded_episode

LENGTHS = (12, 9)
TASKS = ("stack the cups", "wipe the table")


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("language") / "D"
    write_dataset(root, fps=FPS, episodes=[coded_episode(e, n, TASKS[e]) for e, n in enumerate(LENGTHS)])
    return root


def _sub(frame: int, text: str) -> FrameRow:
    return FrameRow(frame, "subtask", "assistant", text)


ROWS = {
    0: [
        FrameRow(0, "task_aug", "user", "stack the cups"),
        FrameRow(0, "task_aug", "user", "put the red cup on the blue one"),
        _sub(0, "grasp the red cup"),
        _sub(5, "place it on the blue cup"),
        FrameRow(0, "plan", "assistant", "1. grasp the red cup\n2. place it on the blue cup"),
        FrameRow(5, "plan", "assistant", "1. place it on the blue cup"),
    ]
}


def _rows_by_frame(root: Path) -> dict[int, list[tuple[list, list]]]:
    """episode -> each frame's (persistent, events) rows, as the data parquet holds them."""
    table = pq.read_table(next((root / "data").rglob("*.parquet")))
    out: dict[int, list] = {}
    for ep, p, e in zip(
        table["episode_index"].to_pylist(),
        table[LANGUAGE_PERSISTENT].to_pylist(),
        table[LANGUAGE_EVENTS].to_pylist(),
        strict=True,
    ):
        out.setdefault(ep, []).append((p, e))
    return out


def _active(rows: list[dict], t: float, style: str) -> str | None:
    """lerobot's active_at, restated: the latest row of the style at or before t."""
    before = [r for r in rows if r["style"] == style and r["timestamp"] <= t]
    return max(before, key=lambda r: r["timestamp"])["content"] if before else None


def test_the_language_dataset_is_d_with_both_columns_in_lerobots_schema(source: Path, tmp_path: Path) -> None:
    report = write_language_dataset(source, tmp_path / "D_L", ROWS)
    out = tmp_path / "D_L"
    assert (report.episodes, report.annotated, report.frames) == (2, 1, sum(LENGTHS))
    schema = pq.read_schema(next((out / "data").rglob("*.parquet")))
    assert schema.field(LANGUAGE_PERSISTENT).type == COLUMN_TYPES[LANGUAGE_PERSISTENT]
    row = schema.field(LANGUAGE_PERSISTENT).type.value_type
    assert [(f.name, f.type, f.nullable) for f in row] == [  # lerobot 0.6.1's language_persistent_row_arrow_type
        ("role", pa.string(), False),
        ("content", pa.string(), True),
        ("style", pa.string(), True),
        ("timestamp", pa.float32(), False),
        ("camera", pa.string(), True),
        ("tool_calls", pa.list_(pa.json_()), True),
    ]
    assert [f.name for f in schema.field(LANGUAGE_EVENTS).type.value_type] == [
        "role",
        "content",
        "style",
        "camera",
        "tool_calls",
    ]
    info = json.loads((out / "meta/info.json").read_text())
    for column in (LANGUAGE_PERSISTENT, LANGUAGE_EVENTS):
        assert info["features"][column] == {"dtype": "language", "shape": [1], "names": None}
    # everything but the data parquet and info.json is D's, byte for byte; the videos are D's files, linked
    for rel in ("meta/tasks.parquet", "meta/stats.json", "meta/episodes/chunk-000/file-000.parquet"):
        assert (out / rel).read_bytes() == (source / rel).read_bytes(), rel
    for video in (source / "videos").rglob("*.mp4"):
        assert (out / video.relative_to(source)).stat().st_ino == video.stat().st_ino
    # D's own columns unchanged, row for row
    ours, theirs = (
        pq.read_table(next((out / "data").rglob("*.parquet"))),
        pq.read_table(next((source / "data").rglob("*.parquet"))),
    )
    assert ours.drop_columns([LANGUAGE_PERSISTENT, LANGUAGE_EVENTS]).equals(theirs)

    frames = _rows_by_frame(out)
    ep0 = frames[0]
    assert all(p == ep0[0][0] and e == [] for p, e in ep0)  # the same rows on every frame, no events
    for i, (persistent, _) in enumerate(ep0):
        t = float(np.float32(i / FPS))
        assert _active(persistent, t, "subtask") == ("grasp the red cup" if i < 5 else "place it on the blue cup")
        assert _active(persistent, t, "plan").startswith("1. grasp" if i < 5 else "1. place")
    assert [r["content"] for r in ep0[0][0] if r["style"] == "task_aug"] == [  # the instruction first
        "stack the cups",
        "put the red cup on the blue one",
    ]
    assert {r["role"] for r in ep0[0][0] if r["style"] == "task_aug"} == {"user"}
    assert all(p == [] for p, _ in frames[1])  # an episode without labels: no rows
    # our reader reads it, with the language features left out of the numeric ones
    assert LeRobotV3Dataset(out).numeric_keys == LeRobotV3Dataset(source).numeric_keys


@pytest.mark.parametrize(
    ("rows", "field"),
    [
        ([_sub(0, "  ")], "language_persistent[0].content"),
        ([_sub(0, "a"), FrameRow(0, "thought", "assistant", "hi")], "language_persistent[1].style"),
        ([_sub(0, "grasp"), _sub(3, "lift"), _sub(3, "place")], "language_persistent[2].timestamp"),
        ([_sub(2, "grasp")], "language_persistent"),
        ([_sub(0, "grasp"), _sub(12, "late")], "language_persistent"),
        ([FrameRow(0, "subtask", "", "grasp")], "language_persistent[0].role"),
    ],
    ids=[
        "empty content",
        "unknown style",
        "two subtasks at one time",
        "no subtask at frame 0",
        "past the end",
        "no role",
    ],
)
def test_a_bad_row_cannot_be_written(source: Path, tmp_path: Path, rows: list[FrameRow], field: str) -> None:
    with pytest.raises(EpisodeError) as e:
        write_language_dataset(source, tmp_path / "D_L", {0: rows})
    assert "episode 0" in str(e.value) and f"field '{field}" in str(e.value)
    assert not (tmp_path / "D_L").exists()


def test_a_source_with_language_columns_keeps_them_and_its_subepisodes_carry_their_own(
    source: Path, tmp_path: Path
) -> None:
    """As lerobot-annotate leaves a dataset: memory rows and an event; our rows replace only the styles they hold."""
    annotated = tmp_path / "annotated"
    theirs = {
        0: [_sub(0, "their first"), _sub(4, "their second"), FrameRow(4, "memory", "assistant", "the cup is held")],
        1: [_sub(0, "their only"), FrameRow(3, "motion", "assistant", "move left")],
    }
    write_language_dataset(source, annotated, theirs)
    # an event on frame 2 of episode 1; both columns with the types pyarrow infers, as lerobot-annotate's writer
    # leaves them (its tool_calls: null)
    path = next((annotated / "data").rglob("*.parquet"))
    table = pq.read_table(path)
    events = table[LANGUAGE_EVENTS].to_pylist()
    first_of_1 = table["episode_index"].to_pylist().index(1)
    vqa = {
        "role": "assistant",
        "content": "two cups",
        "style": "vqa",
        "camera": "observation.images.front",
        "tool_calls": None,
    }
    events[first_of_1 + 2] = [vqa]
    for name, values in ((LANGUAGE_PERSISTENT, table[LANGUAGE_PERSISTENT].to_pylist()), (LANGUAGE_EVENTS, events)):
        table = table.set_column(table.column_names.index(name), name, pa.array(values))
    assert pa.types.is_null(table.schema.field(LANGUAGE_EVENTS).type.value_type.field("tool_calls").type)
    pq.write_table(table, path)

    write_language_dataset(annotated, tmp_path / "D_L", ROWS)
    frames = _rows_by_frame(tmp_path / "D_L")
    ep0 = frames[0][0][0]
    assert [r["content"] for r in ep0 if r["style"] == "subtask"] == ["grasp the red cup", "place it on the blue cup"]
    assert [r["content"] for r in ep0 if r["style"] == "memory"] == ["the cup is held"]  # theirs, kept
    assert frames[1][0][0] == _rows_by_frame(annotated)[1][0][0]  # not relabelled: kept whole
    assert frames[1][2][1] == [vqa] and all(e == [] for i, (_, e) in enumerate(frames[1]) if i != 2)

    # D_A of it: frames [3, 9) of episode 0 and [1, 9) of episode 1, each with the rows of its own time range
    items = [SubEpisode(0, 3, 9, "a part"), SubEpisode(1, 1, 9, "another part")]
    write_subepisodes(tmp_path / "D_L", tmp_path / "D_A", items)
    sub = _rows_by_frame(tmp_path / "D_A")
    rows0 = sub[0][0][0]
    assert not [r for r in rows0 if r["style"] == "task_aug"]  # a sub-episode's task is its own
    assert [(r["content"], r["timestamp"]) for r in rows0 if r["style"] == "subtask"] == [
        ("grasp the red cup", 0.0),
        ("place it on the blue cup", float(np.float32(2 / FPS))),
    ]
    assert [(r["content"], r["timestamp"]) for r in rows0 if r["style"] == "memory"] == [
        ("the cup is held", float(np.float32(1 / FPS)))
    ]
    rows1 = sub[1][0][0]
    assert [(r["style"], r["timestamp"]) for r in rows1] == [("subtask", 0.0), ("motion", float(np.float32(2 / FPS)))]
    assert [i for i, (_, e) in enumerate(sub[1]) if e] == [1] and sub[1][1][1] == [vqa]  # the event kept its frame
    # the sub-episodes' own reader sees the rows again
    persistent, _ = episode_rows(LeRobotV3Dataset(tmp_path / "D_A").episode_table(0))
    assert persistent == rows0


def _run(sample_dataset: Path, out: Path, **sets) -> None:
    config = load_config(None, {"dataset": str(sample_dataset), "output": str(out), "episodes": [0, 1, 2], **sets})
    relabel(config, make_backend=lend(SchemaAnswers()), console=Console(file=io.StringIO()))


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_relabel_writes_d_l_from_the_labels_and_leaves_d_a_d_h_as_they_were(sample_dataset: Path, tmp_path: Path):
    _run(sample_dataset, tmp_path / "plain", export={"language": False})
    _run(sample_dataset, tmp_path / "lang", diversify={"task_rephrasings": 2})
    plain, lang = tmp_path / "plain", tmp_path / "lang"
    assert not (plain / "D_L").exists()
    for variant in ("D_A", "D_H"):  # the new request and D_L change nothing of them
        assert _tree(lang / variant) == _tree(plain / variant), variant
    assert "task_paraphrases" not in (plain / "labels.jsonl").read_text()
    summary = json.loads((lang / "summary.json").read_text())
    assert [x["name"] for x in summary["exports"]] == ["D_A", "D_H", "D_L"]

    labels = read_labels(lang / "labels.jsonl")
    frames = _rows_by_frame(lang / "D_L")
    d = LeRobotV3Dataset(sample_dataset)
    assert sorted(frames) == [m.index for m in d.episodes]  # every episode of D, labelled or not
    for e, rec in labels.items():
        assert rec.status == "done" and len(rec.task_paraphrases) == 2
        timestamps = d.episode_table(e)["timestamp"].to_pylist()
        for i, (persistent, events) in enumerate(frames[e]):
            (seg,) = [s for s in rec.segments if s.start_frame <= i < s.end_frame]
            assert _active(persistent, timestamps[i], "subtask") == seg.label
            todo = [s.label for s in rec.segments if s.start_frame >= seg.start_frame]
            assert _active(persistent, timestamps[i], "plan") == "\n".join(f"{n}. {t}" for n, t in enumerate(todo, 1))
            assert events == []
        tasks = [(r["content"], r["timestamp"]) for r in frames[e][0][0] if r["style"] == "task_aug"]
        assert sorted(tasks) == sorted((t, 0.0) for t in [rec.instruction, *rec.task_paraphrases])
        assert [r.frame for r in language_rows(rec) if r.style == "subtask"] == [s.start_frame for s in rec.segments]
    assert all(p == [] for p, _ in frames[3])  # not in the run's episodes


def test_a_subepisode_keeps_of_the_rows_landing_on_one_frame_the_latest() -> None:
    def row(style: str, t: float, text: str) -> dict:
        return {
            "role": "assistant",
            "content": text,
            "style": style,
            "timestamp": t,
            "camera": None,
            "tool_calls": None,
        }

    rows = [row("subtask", 0.0, "a"), row("subtask", 0.1, "b"), row("subtask", 0.25, "c"), row("subtask", 0.27, "d")]
    rows += [row("memory", 0.3, "m"), row("subtask", 0.7, "after the end")]
    timestamps = (np.arange(2, 6) / FPS).astype(np.float32)  # frames 2..5 of an episode at 10 fps
    table = pa.table({"timestamp": timestamps})
    table = table.append_column(LANGUAGE_PERSISTENT, broadcast_column(rows, 4))
    table = table.append_column(LANGUAGE_EVENTS, events_column([[]] * 4))
    persistent, _ = episode_rows(for_subepisode(table, FPS, "test"))
    assert [(r["style"], r["content"], r["timestamp"]) for r in persistent] == [
        ("subtask", "b", 0.0),  # active at the sub-episode's first frame (0.2 s)
        ("memory", "m", float(np.float32(0.1))),
        ("subtask", "d", float(np.float32(0.1))),  # 0.25 and 0.27 s both land on 0.3 s: the later
    ]
