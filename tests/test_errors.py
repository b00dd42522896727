"""Validation errors as one line naming the file and the field (tread_local/errors.py), where each file kind is read."""

from __future__ import annotations

import json

import pytest
from pydantic import BaseModel, ValidationError

from tread_local.errors import first_problem
from tread_local.export.mix import MixError, read_losses
from tread_local.finetune.data import FinetuneDataError, _caption_lines
from tread_local.stages.segment import load_few_shot


class Item(BaseModel):
    size: int


class Box(BaseModel):
    items: list[Item]


def test_the_first_problem_names_the_dotted_field_and_a_whole_value_by_its_placeholder():
    with pytest.raises(ValidationError) as e:
        Box.model_validate({"items": [{"size": 1}, {"size": "big"}]})
    assert first_problem(e.value, "box.json") == (
        "box.json: field 'items.1.size': Input should be a valid integer, unable to parse string as an integer"
    )
    with pytest.raises(ValidationError) as e:
        Box.model_validate_json("[]")
    assert first_problem(e.value, "box.json:3", "(line)").startswith("box.json:3: field '(line)': Input should be")


def test_a_bad_few_shot_file_names_its_field(tmp_path):
    path = tmp_path / "shots.yaml"
    path.write_text("dataset: d\nexamples:\n  - episode: first\n    plan: [a]\n    segments: [[0.0, 1.0]]\n")
    with pytest.raises(ValueError, match=rf"^{path}: field 'examples\.0\.episode': Input should be a valid integer"):
        load_few_shot(path)
    with pytest.raises(FileNotFoundError, match=r"few-shot file not found \(field 'segment\.few_shot'\)"):
        load_few_shot(tmp_path / "missing.yaml")


def test_a_bad_caption_line_names_its_line_and_field(tmp_path):
    path = tmp_path / "captions.jsonl"
    path.write_text(json.dumps({"media": "a.png", "text": "pick it"}) + "\n[]\n")
    with pytest.raises(FinetuneDataError, match=rf"^{path}:2: field '\(line\)': "):
        _caption_lines(path)


def test_a_bad_loss_file_names_its_field(tmp_path):
    path = tmp_path / "losses.json"
    path.write_text("[1, 2]")
    with pytest.raises(MixError, match=rf"^{path}: field '\(the file\)': "):
        read_losses(path, ["D", "D_A"])


def test_every_error_class_of_the_package_is_a_tread_error():
    """The CLI turns only TreadError into a one-line message: every error a user can cause must be one."""
    import importlib
    import inspect
    import pkgutil

    import tread_local
    from tread_local.errors import TreadError

    internal = {"GrammarError"}  # a schema the grammar cannot take: the backends raise it as a BackendError
    found = {}
    # not imported here: the torchvision hook (the package's __init__ ran it), and the TensorFlow child's module
    # (importing TensorFlow in this process would abort a later import of triton, tests/hooks/test_rlds_octo.py)
    skipped = {"tread_local._torchvision_fix", "tread_local.sources.rlds_tf"}
    for info in pkgutil.walk_packages(tread_local.__path__, "tread_local."):
        if info.name in skipped:
            continue
        module = importlib.import_module(info.name)
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == info.name and issubclass(cls, Exception) and name.endswith("Error"):
                found[name] = cls
    assert {"ConfigError", "DatasetError", "EpisodeError", "BackendError", "LabelsError"} <= set(found)
    outside = sorted(name for name, cls in found.items() if not issubclass(cls, TreadError) and name not in internal)
    assert not outside, f"user-facing errors that are not TreadError: {outside}"


def test_the_cli_prints_a_tread_error_as_one_line_and_lets_a_bug_show_its_traceback(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    import tread_local.cli.common as cli
    from tread_local.errors import ConfigError

    def config_error(*args, **kwargs):
        raise ConfigError("run.yaml: field 'in_flight': Input should be greater than or equal to 1")

    monkeypatch.setattr(cli, "load_config", config_error)
    result = CliRunner().invoke(cli.app, ["relabel", "--dataset", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "error: run.yaml: field 'in_flight'" in result.output and "Traceback" not in result.output

    def bug(*args, **kwargs):
        raise ValueError("an internal mistake")

    monkeypatch.setattr(cli, "load_config", bug)
    result = CliRunner().invoke(cli.app, ["relabel", "--dataset", str(tmp_path)])
    assert result.exit_code == 1 and isinstance(result.exception, ValueError)
