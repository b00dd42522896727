from pathlib import Path

import pytest
from typer.testing import CliRunner

from tread_local.backends.options import VllmOptions
from tread_local.cards import CardError, all_cards, load_card
from tread_local.cli import app
from tread_local.config import load_config, parse_override
from tread_local.engine import engine_spec
from tread_local.errors import ConfigError
from tread_local.prompts import load_prompt


def test_relative_paths_resolve_against_the_config_file(tmp_path):
    cfg_file = tmp_path / "runs" / "run.yaml"
    cfg_file.parent.mkdir()
    cfg_file.write_text("dataset: ../data/libero\nin_flight: 4\nsegment: {few_shot: my_examples.yaml}\n")
    cfg = load_config(cfg_file)
    assert cfg.dataset == tmp_path / "runs" / ".." / "data" / "libero"
    assert cfg.output_dir == cfg.dataset.with_name("libero.tread")
    assert cfg.segment.few_shot == tmp_path / "runs" / "my_examples.yaml"  # every path field, not just the two above
    assert cfg.in_flight == 4
    # A command-line override is relative to the working folder, as any command-line path.
    assert load_config(cfg_file, {"segment.few_shot": "here.yaml"}).segment.few_shot == Path("here.yaml")


def test_overrides_use_dotted_keys_and_yaml_values(tmp_path):
    cfg = load_config(
        None, dict([parse_override("dataset=/x/y"), parse_override("diversify.k=5"), parse_override("episodes=[1, 3]")])
    )
    assert cfg.diversify.k == 5 and cfg.episodes == [1, 3] and cfg.dataset == Path("/x/y")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("dataset: /x\nin_flight: 0\n", "field 'in_flight'"),
        ("dataset: /x\nbatch_size: 8\n", "field 'batch_size' is now 'in_flight'"),
        ("dataset: /x\nexecutor: {in_flight: 8}\n", "field 'executor.in_flight' is now 'in_flight'"),
        (
            "dataset: /x\nbackend: {name: openai, options: {urll: http://x/v1}}\n",
            "field 'backend.options.urll': Extra inputs are not permitted",
        ),
        (
            "dataset: /x\nbackend: {name: openai, options: {concurrency: 0}}\n",
            "field 'backend.options.concurrency': Input should be greater",
        ),
        (
            "dataset: /x\nbackend: {options: {threads: 0}}\n",
            "field 'backend.options.threads'",
        ),  # the tiny card's transformers
        (
            "dataset: /x\nbackend: {name: vllm, options: {gpu_memory_utilisation: 0.5}}\n",
            "field 'backend.options.gpu_memory_utilisation'",
        ),
        (
            "dataset: /x\nbackend: {name: openai, options: {url: [http://a/v1, http://b/v1]}}\n",
            "a list of servers .* is for the ray executor",
        ),
        ("dataset: /x\nmodel: {card: nope}\n", "unknown model card 'nope'"),
        ("dataset: /x\ndiversify: {k: 11}\n", "field 'diversify.k'"),
        ("dataset: /x\nsegmnt: {}\n", "field 'segmnt': Extra inputs"),
        ("in_flight: 2\n", "field 'dataset': Field required"),
        ("- a list\n", "must be a mapping"),
        ("dataset: [unclosed\n", "not valid YAML"),
    ],
)
def test_config_errors_name_the_file_and_field(tmp_path, text, message):
    """The settings are checked as the file loads, its engine (card, backend options) as a run resolves it."""
    f = tmp_path / "run.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        engine_spec(load_config(f), str(f))
    assert str(f) in str(e.value)


def test_backend_options_are_typed_per_backend():
    vllm = engine_spec(
        load_config(
            None,
            {
                "dataset": "/x",
                "backend": {"name": "vllm", "options": {"tensor_parallel_size": 2, "engine_args": {"swap_space": 4}}},
            },
        )
    )
    assert isinstance(vllm.options, VllmOptions) and vllm.options.llm_args() == {
        "tensor_parallel_size": 2,
        "swap_space": 4,
    }
    tiny = engine_spec(load_config(None, {"dataset": "/x", "backend": {"options": {"threads": 1}}}))
    assert tiny.backend == "transformers" and tiny.options.threads == 1  # the card's backend, its options
    ray = load_config(
        None,
        {
            "dataset": "/x",
            "executor": {"kind": "ray"},
            "backend": {"name": "openai", "options": {"url": ["http://a/v1"]}},
        },
    )
    assert engine_spec(ray).options.url == ["http://a/v1"]


def test_a_misspelt_backend_option_is_one_line_and_exit_2(tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "relabel",
            "--dataset",
            str(tmp_path / "data"),
            "--set",
            "backend.name=openai",
            "--set",
            "backend.options.urll=http://127.0.0.1:1/v1",
        ],
    )
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines == ["error: config: field 'backend.options.urll': Extra inputs are not permitted"], result.output
    assert not (tmp_path / "data.tread").exists()


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_bad_override():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("diversify.k")


def test_shipped_cards_validate():
    names = {c.name for c in all_cards()}
    assert {
        "tiny-qwen2.5-vl",
        "qwen2.5-vl-3b-instruct",
        "qwen2.5-vl-7b-instruct",
        "qwen2.5-vl-32b-instruct",
        "qwen2.5-vl-72b-instruct",
    } <= names
    for c in all_cards():
        assert c.video.fps == 2.0


def test_model_list_shows_every_card_whole_with_its_settings(monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    result = CliRunner().invoke(app, ["model", "list"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    for card in all_cards():
        assert any(line.startswith(card.name) for line in lines), card.name  # a title line each, never cut
        assert (
            f"{card.image.max_pixels:,}" in result.output and f"max_tokens {card.sampling.max_tokens}" in result.output
        )
    assert "tiny-qwen2.5-vl (the default card)" in result.output
    assert max(len(line) for line in lines) <= 80


def test_card_errors(tmp_path):
    with pytest.raises(CardError, match="unknown model card 'nope'"):
        load_card("nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    with pytest.raises(CardError, match=str(bad)):
        load_card(str(bad))


def test_tiny_card_weights_follow_tread_home(monkeypatch, tmp_path):
    monkeypatch.setenv("TREAD_HOME", str(tmp_path))
    assert load_card("tiny-qwen2.5-vl").weights_path() == str(tmp_path / "models" / "tiny-qwen2.5-vl")


def test_prompts_render_and_hash():
    p = load_prompt("segment")
    text = p.render_user(
        duration=3.25, instruction="put the red block on the plate", plan=["grasp the red block", "lift it"]
    )
    assert "3.25 seconds" in text and "1. grasp the red block" in text and "2. lift it" in text
    assert len(p.sha256) == 64 and p.sha256 != load_prompt("decompose").sha256
    with pytest.raises(Exception, match="plan"):
        p.render_user(duration=1.0, instruction="x")  # StrictUndefined: a missing value is an error
