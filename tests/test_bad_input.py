"""Bad input: one-line errors naming the file, episode and field; one broken episode never stops
the others; nothing already written is lost."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import Future
from pathlib import Path

import pytest
from conftest import _set_episode_column, free_port, one_line_error
from typer.testing import CliRunner

from tread_local import executors
from tread_local.backends.base import Backend, BackendError
from tread_local.backends.registry import create_backend
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.engine import engine_spec
from tread_local.executors.plan import lend
from tread_local.labels import read_labels
from tread_local.query import Answer, Request

cli = CliRunner()


DRY = ("--set", "backend.name=dryrun")  # the input is under test, not the model


def relabel(*args: str):
    return cli.invoke(app, ["relabel", *args])


@pytest.mark.parametrize("command", ["relabel", "decompose", "export", "mix"])
def test_missing_dataset_folder_creates_nothing(tmp_path, command):
    """The error names the path, and no output folder (nor its lock, nor a parent) is made for it."""
    line = one_line_error(cli.invoke(app, [command, "--dataset", str(tmp_path / "data" / "nope")]))
    assert str(tmp_path / "data" / "nope") in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["export", "mix"])
def test_an_output_folder_without_labels_is_not_created(sample_dataset, tmp_path, command):
    line = one_line_error(cli.invoke(app, [command, "--dataset", str(sample_dataset), "--output", str(tmp_path / "o")]))
    assert "no labels to" in line and "tread relabel" in line
    assert list(tmp_path.iterdir()) == []


def test_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_bytes(b"")
    line = one_line_error(relabel("--dataset", str(tmp_path / "photos")))
    assert "not a LeRobot v3.0 dataset" in line and "meta/info.json" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]  # no photos.tread beside it


def test_unknown_camera_names_the_field_and_the_choices(sample_dataset, tmp_path):
    line = one_line_error(
        relabel("--dataset", str(sample_dataset), "--output", str(tmp_path / "o"), "--set", "camera=top", *DRY)
    )
    assert "'top'" in line and "observation.images.image" in line


def test_bad_config_value_names_the_field(sample_dataset, tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"dataset: {sample_dataset}\ndiversify:\n  k: 0\n")
    line = one_line_error(relabel("--config", str(cfg)))
    assert str(cfg) in line and "diversify.k" in line
    cfg.write_text(
        f"dataset: {sample_dataset}\nbackend: {{options: {{thread: 1}}}}\n"
    )  # checked as the run resolves its engine
    line = one_line_error(relabel("--config", str(cfg), "--output", str(tmp_path / "o")))
    assert str(cfg) in line and "backend.options.thread" in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "setting, field",
    [
        ("backend.options.urll=http://127.0.0.1:8000/v1", "backend.options.urll"),  # a typo of an option
        ("executor.address=127.0.0.1:{port}", "executor.address"),  # no Ray cluster there
    ],
)
def test_configuration_errors_are_one_line_with_exit_code_2(sample_dataset, tmp_path, setting, field):
    sets = ["--set", "backend.name=openai", "--set", "executor.kind=ray", "--set", setting.format(port=free_port())]
    line = one_line_error(relabel("--dataset", str(sample_dataset), "--output", str(tmp_path / "o"), *sets))
    assert f"field '{field}'" in line


@pytest.mark.parametrize("command", ["eval", "export"])
def test_an_output_folder_whose_dataset_is_not_beside_it_says_so(tmp_path, command):
    (tmp_path / "X.tread").mkdir()
    line = one_line_error(cli.invoke(app, [command, "--output", str(tmp_path / "X.tread")]))
    assert f"{tmp_path / 'X'}: no dataset there" in line and "--dataset" in line


def test_unknown_card(sample_dataset, tmp_path):
    line = one_line_error(relabel("--dataset", str(sample_dataset), "--output", str(tmp_path / "o"), "--card", "gpt-9"))
    assert "unknown model card 'gpt-9'" in line


def test_missing_weights_say_how_to_build_them(sample_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("TREAD_HOME", str(tmp_path / "empty_home"))
    line = one_line_error(relabel("--dataset", str(sample_dataset), "--output", str(tmp_path / "o")))
    assert "build-tiny" in line
    assert not (tmp_path / "o").exists()  # found before the run made anything, not at its first request


def _garbage_hdf5(tmp_path: Path, sample: Path) -> list[str]:
    (tmp_path / "fake.hdf5").write_text("not HDF5")
    return ["--dataset", str(tmp_path / "fake.hdf5")]


def _info_without_fps(tmp_path: Path, sample: Path) -> list[str]:
    (tmp_path / "bad" / "meta").mkdir(parents=True)
    (tmp_path / "bad" / "meta" / "info.json").write_text('{"codebase_version": "v3.0"}')
    return ["--dataset", str(tmp_path / "bad")]


@pytest.mark.parametrize(
    "make, sets, says",
    [
        (_garbage_hdf5, [], "not an HDF5 file"),
        (_info_without_fps, [], "field 'fps'"),
        (None, ["camera=top"], "unknown camera key 'top'"),
        (None, ["executor.kind=ray", "executor.address=127.0.0.1:{port}"], "field 'executor.address'"),
    ],
    ids=["garbage hdf5", "info.json without fps", "unknown camera", "no ray cluster"],
)
def test_a_run_that_cannot_start_leaves_no_output_folder(sample_dataset, tmp_path, make, sets, says):
    """Bad input found before the stages start: one line, exit 2, and no `<dataset>.tread` with a lock or a
    cache in it (the default output folder, beside the dataset, of a copy of the sample data here)."""
    data = tmp_path / "data"
    data.mkdir()
    args = make(data, sample_dataset) if make else ["--dataset", str(shutil.copytree(sample_dataset, data / "s"))]
    before = sorted(p.name for p in data.iterdir())
    sets = [x for s in sets for x in ("--set", s.format(port=free_port()))]
    line = one_line_error(relabel(*args, *DRY, *sets))
    assert says in line
    assert sorted(p.name for p in data.iterdir()) == before


@pytest.mark.parametrize("inside", [".", "labels"], ids=["the dataset", "a folder inside it"])
def test_an_output_folder_in_the_dataset_is_refused_before_anything_is_written(sample_dataset, tmp_path, inside):
    data = Path(shutil.copytree(sample_dataset, tmp_path / "s"))
    before = sorted(p.relative_to(data) for p in data.rglob("*"))
    line = one_line_error(relabel("--dataset", str(data), "--output", str(data / inside), *DRY))
    assert "field 'output'" in line and "outside it" in line
    assert sorted(p.relative_to(data) for p in data.rglob("*")) == before


@pytest.fixture
def damaged(sample_dataset, tmp_path) -> Path:
    """A copy of the sample data where episode 1's agent-view video is gone and episode 2 has no task."""
    root = Path(shutil.copytree(sample_dataset, tmp_path / "damaged"))
    (root / "videos" / "observation.images.image" / "chunk-000" / "file-001.mp4").unlink()
    tasks = [["put the red block on the plate"], ["b"], [], ["d"]]  # the fixture has 4 episodes
    _set_episode_column(root, "tasks", tasks)
    return root


def test_broken_episodes_fail_alone_and_the_exit_code_says_so(damaged, tmp_path):
    out = tmp_path / "out"
    result = relabel("--dataset", str(damaged), "--output", str(out), "--set", "episodes=[0, 1, 2]", *DRY)
    assert result.exit_code == 1, result.output
    labels = read_labels(out / "labels.jsonl")
    assert labels[0].status == "done"
    assert labels[1].status == "failed" and labels[1].failed_stage == "decompose"
    assert (
        "file-001.mp4" in labels[1].error and "episode 1" in labels[1].error and "video file missing" in labels[1].error
    )
    assert labels[2].status == "failed" and "episode 2" in labels[2].error and "field 'task'" in labels[2].error
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 1 and summary["failed"] == 2
    assert {f["episode"] for f in summary["failures"]} == {1, 2}
    assert len(list((out / "D_A" / "meta").glob("info.json"))) == 1  # the good episode was exported


class DiesOnSecondCall(Backend):
    def __init__(self, inner: Backend) -> None:
        self.inner, self.calls = inner, 0

    def submit(self, request: Request) -> Future[Answer]:
        self.calls += 1
        if self.calls == 2:
            failed: Future[Answer] = Future()
            failed.set_exception(BackendError("engine died"))
            return failed
        return self.inner.submit(request)


def test_a_dying_backend_keeps_what_was_finished(sample_dataset, tiny_model, tmp_path):
    cfg = load_config(
        None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "in_flight": 1, "episodes": [0, 1]}
    )
    inner = create_backend("transformers", engine_spec(cfg).card)
    with pytest.raises(BackendError, match="engine died"):
        executors.relabel(cfg, make_backend=lend(DiesOnSecondCall(inner)))
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert labels[0].finished("decompose") and (1 not in labels or not labels[1].finished("decompose"))
    plan0 = labels[0].plan
    summary = executors.relabel(cfg, make_backend=lend(inner))  # the rerun finishes the job and keeps the stored answer
    inner.close()
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert summary.done == 2 and labels[0].plan == plan0
