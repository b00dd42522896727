"""The bad data matrix, one test per row: each broken input gives a precise message naming the
file, episode and field; broken episodes are marked failed with the reason in the labels and the
summary, the others complete, and `--retry-failed` retries only those. (The exit code 1 of such
a run: test_bad_input.)"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SchemaAnswers, _set_episode_column

from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels

AGENT = "observation.images.image"
WRIST = "observation.images.wrist_image"
DATA = "data/chunk-000/file-000.parquet"


def _video(root: Path, camera: str, episode: int) -> Path:
    return root / "videos" / camera / "chunk-000" / f"file-{episode:03d}.mp4"


def _set_actions(root: Path, episode: int, change: Callable[[np.ndarray], list]) -> None:
    """Rewrite the action column, with `change` applied to the rows of `episode` (T, 7) -> T lists."""
    path = root / DATA
    table = pq.read_table(path)
    actions = np.asarray(table["action"].to_pylist(), dtype=np.float32)
    rows = np.flatnonzero(np.asarray(table["episode_index"]) == episode)
    values = [list(map(float, a)) for a in actions]
    for row, new in zip(rows, change(actions[rows]), strict=True):
        values[row] = new
    column = pa.array(values, pa.list_(pa.float32()))  # variable-length lists, so a row may be the wrong size
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", column), path)


def _with_nan(actions: np.ndarray) -> list:
    actions = actions.copy()
    actions[5, 2] = np.nan
    return actions.tolist()


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 5])


def _set_fps(root: Path, fps: int) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info["fps"] = fps
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))


# row -> (damage to the copied dataset, episodes expected to fail, what each message must say)
MATRIX: dict[str, tuple[Callable[[Path], None], set[int], list[str]]] = {
    "truncated mp4": (lambda r: _truncate(_video(r, AGENT, 1)), {1}, ["file-001.mp4", "episode 1", AGENT]),
    "corrupt mp4": (
        lambda r: _video(r, WRIST, 1).write_bytes(b"\x00" * 4096),
        {1},
        ["file-001.mp4", "episode 1", "cannot decode", WRIST],
    ),
    "video folder missing": (
        lambda r: shutil.rmtree(r / "videos" / WRIST),
        {0, 1, 2},
        [f"videos/{WRIST}", "video file missing", "file_index"],
    ),
    "NaN actions": (
        lambda r: _set_actions(r, 1, _with_nan),
        {1},
        ["episode 1", "field 'action'", "NaN", "first at frame 5"],
    ),
    "wrong-shape actions": (
        lambda r: _set_actions(r, 2, lambda a: a[:, :6].tolist()),
        {2},
        ["episode 2", "field 'action'", "feature shape [7]"],
    ),
    "empty instruction": (
        lambda r: _set_episode_column(r, "tasks", [["a"], [], ["c"], ["d"]]),
        {1},
        ["episode 1", "field 'task'"],
    ),
    "0-frame episode": (
        lambda r: _set_episode_column(r, "length", [81, 0, 31, 46]),
        {1},
        ["episode 1", "field 'length'", "0 frames"],
    ),
    "1-frame episode": (
        lambda r: _set_episode_column(r, "length", [81, 71, 1, 46]),
        {2},
        ["episode 2", "field 'length'", "1 frame,"],
    ),
    "fps disagrees with the video": (
        lambda r: _set_fps(r, 20),
        {0, 1, 2},
        ["runs at 10 fps", "field 'fps'", "meta/info.json", "says 20"],
    ),
}


@pytest.mark.parametrize("row", list(MATRIX))
def test_bad_data_row(row, sample_dataset, tmp_path, capsys):
    damage, failing, phrases = MATRIX[row]
    root = Path(shutil.copytree(sample_dataset, tmp_path / "data"))
    damage(root)
    cfg = load_config(None, {"dataset": str(root), "output": str(tmp_path / "out"), "episodes": [0, 1, 2]})
    summary = relabel(cfg, make_backend=lend(SchemaAnswers()))  # the data is under test, not the model
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert {i for i, r in labels.items() if r.status == "failed"} == failing
    assert all(labels[i].status == "done" for i in {0, 1, 2} - failing)  # the others complete
    report = "".join(capsys.readouterr().err.split())  # the run's report, unwrapped
    for i in failing:
        assert all(p in labels[i].error for p in phrases), labels[i].error
        assert labels[i].failed_stage == "decompose"  # found before any request was sent for it
        assert "".join(labels[i].error.split()) in report
    written = json.loads((cfg.output_dir / "summary.json").read_text())
    assert (
        summary.failed == written["failed"] == len(failing) and {f["episode"] for f in written["failures"]} == failing
    )
    assert (cfg.output_dir / "D_A" / "meta" / "info.json").is_file() == (failing != {0, 1, 2})


def test_retry_failed_retries_only_the_failed_episodes(sample_dataset, tmp_path):
    """NaN actions, in the data parquet (which an episode's frames identity does not cover): the episode stays
    failed until --retry-failed, which asks about it alone once the data is fixed."""
    root = Path(shutil.copytree(sample_dataset, tmp_path / "data"))
    good = (root / DATA).read_bytes()
    _set_actions(root, 1, _with_nan)
    cfg = load_config(None, {"dataset": str(root), "output": str(tmp_path / "out"), "episodes": [0, 1, 2]})
    backend = SchemaAnswers()
    first = relabel(cfg, make_backend=lend(backend))
    assert (first.done, first.failed) == (2, 1)
    before = read_labels(cfg.output_dir / "labels.jsonl")

    (root / DATA).write_bytes(good)  # the user repairs the file
    backend.requests.clear()
    again = relabel(cfg, make_backend=lend(backend))
    assert (again.done, again.failed) == (2, 1)  # without --retry-failed a failed episode stays failed
    assert backend.requests == [] and again.total.changed == 0
    fixed = relabel(cfg, make_backend=lend(backend), retry_failed=True)
    assert (fixed.done, fixed.failed) == (3, 0)
    assert {r.id.split("/")[1] for r in backend.requests} == {"1"}  # only the failed episode was asked about
    after = read_labels(cfg.output_dir / "labels.jsonl")
    assert after[0] == before[0] and after[2] == before[2]


def test_a_failed_episode_whose_video_is_repaired_is_redone_by_any_rerun(sample_dataset, tmp_path):
    """A truncated mp4 fails its episode; while it stays truncated a rerun keeps the failure, and once the file is
    replaced the episode's frames are other files: a rerun redoes it alone, counted as a changed source."""
    root = Path(shutil.copytree(sample_dataset, tmp_path / "data"))
    good = _video(root, AGENT, 1).read_bytes()
    _truncate(_video(root, AGENT, 1))
    cfg = load_config(None, {"dataset": str(root), "output": str(tmp_path / "out"), "episodes": [0, 1, 2]})
    backend = SchemaAnswers()
    first = relabel(cfg, make_backend=lend(backend))
    assert (first.done, first.failed) == (2, 1)
    before = read_labels(cfg.output_dir / "labels.jsonl")
    backend.requests.clear()
    unchanged = relabel(cfg, make_backend=lend(backend))
    assert (unchanged.done, unchanged.failed, unchanged.total.changed) == (2, 1, 0) and backend.requests == []

    _video(root, AGENT, 1).write_bytes(good)  # the user repairs the file
    repaired = relabel(cfg, make_backend=lend(backend))
    assert (repaired.done, repaired.failed, repaired.total.changed) == (3, 0, 1)
    assert {r.id.split("/")[1] for r in backend.requests} == {"1"}
    after = read_labels(cfg.output_dir / "labels.jsonl")
    assert after[0] == before[0] and after[2] == before[2]
