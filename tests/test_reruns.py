"""A rerun on a finished output folder with other settings: the stages whose settings changed are
redone (with the stages after them), their unchanged requests answered from the request cache, and
the labels record the settings that made them."""

from __future__ import annotations

import io
import json
import shutil

from conftest import SchemaAnswers, reencode_video
from rich.console import Console
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import STAGES, read_labels
from tread_local.paths import PROMPTS_DIR
from tread_local.sources import open_source


def _run(engine: SchemaAnswers, **sets):
    config = load_config(None, sets)
    return relabel(config, make_backend=lend(engine), console=Console(file=io.StringIO()))


def _sent_since(backend: SchemaAnswers, before: int) -> set[str]:
    """The stages of the requests sent since `before` requests."""
    return {r.id.split("/")[0] for r in backend.requests[before:]}


def test_a_changed_setting_or_prompt_redoes_its_stage_and_the_later_ones(sample_dataset, tmp_path):
    out = tmp_path / "out"
    backend = SchemaAnswers()
    run = {"dataset": str(sample_dataset), "output": str(out), "episodes": [0, 1]}
    first = _run(backend, **run)
    assert first.done == 2 and _sent_since(backend, 0) == set(STAGES)
    labels = (out / "labels.jsonl").read_bytes()
    assert all(
        rec.provenance["diversify"].settings["diversify.k"] == 3 for rec in read_labels(out / "labels.jsonl").values()
    )

    sent = len(backend.requests)
    same = _run(backend, **run)
    assert len(backend.requests) == sent and (out / "labels.jsonl").read_bytes() == labels
    assert all(same.total.stages[s].redone == 0 for s in STAGES)

    # diversify.k: stage 3 alone is asked again, and the labels hold the new paraphrases.
    fewer = _run(backend, **run, diversify={"k": 2})
    assert _sent_since(backend, sent) == {"diversify"}
    assert [fewer.total.stages[s].redone for s in STAGES] == [0, 0, 2]
    for rec in read_labels(out / "labels.jsonl").values():
        assert rec.status == "done" and rec.provenance["diversify"].settings["diversify.k"] == 2
        assert all(len(seg.paraphrases) == 2 and seg.chosen in seg.paraphrases for seg in rec.segments)
        assert sum(r.stage == "diversify" for r in rec.repairs) == 0
    assert (out / "labels.jsonl").read_bytes() != labels

    # Back to k=3: every answer is stored, so nothing is sent and the first labels come back.
    sent = len(backend.requests)
    _run(backend, **run)
    assert len(backend.requests) == sent and (out / "labels.jsonl").read_bytes() == labels
    before = read_labels(out / "labels.jsonl")

    # One prompt edited (stage 2's, in a copy of the templates): stage 1 stays, stages 2 and 3 run again.
    prompts = tmp_path / "prompts"
    shutil.copytree(PROMPTS_DIR, prompts)
    with (prompts / "segment" / "user.j2").open("a") as f:
        f.write("\nAnswer with care.\n")
    edited = _run(backend, **run, prompts=str(prompts))
    assert [edited.total.stages[s].redone for s in STAGES] == [0, 2, 0]  # counted where the settings changed
    assert "decompose" not in _sent_since(backend, sent) and "segment" in _sent_since(backend, sent)
    after = read_labels(out / "labels.jsonl")
    assert all(
        rec.status == "done"
        and rec.provenance["segment"].prompt_sha256 != before[i].provenance["segment"].prompt_sha256
        and rec.provenance["decompose"] == before[i].provenance["decompose"]
        for i, rec in after.items()
    )


def test_a_stage_run_alone_redoes_only_itself_and_leaves_the_others(sample_dataset, tmp_path):
    """`tread diversify` after decompose's setting changed: the plans stay (decompose was not asked
    for); a changed stage-3 setting redoes stage 3."""
    out = tmp_path / "out"
    backend = SchemaAnswers()
    run = {"dataset": str(sample_dataset), "output": str(out), "episodes": [0]}
    _run(backend, **run)
    sent = len(backend.requests)
    config = load_config(None, run | {"decompose": {"max_subtasks": 4}, "diversify": {"k": 2}})
    summary = relabel(config, ("diversify",), make_backend=lend(backend), console=Console(file=io.StringIO()))
    assert _sent_since(backend, sent) == {"diversify"} and summary.total.stages["diversify"].redone == 1
    rec = read_labels(out / "labels.jsonl")[0]
    assert (
        rec.provenance["decompose"].settings["decompose.max_subtasks"] == 8
        and rec.provenance["diversify"].settings["diversify.k"] == 2
    )


def test_labels_of_a_dry_run_are_redone_by_a_model(sample_dataset, tmp_path):
    """The dry run's answers are no model's: a run with a real backend on the same folder asks everything."""
    out = tmp_path / "out"
    run = {"dataset": str(sample_dataset), "output": str(out), "episodes": [0]}
    dry = _run(SchemaAnswers(), **run, backend={"name": "dryrun"})
    assert dry.done == 1
    model = SchemaAnswers()  # standing in for the card's transformers engine
    summary = _run(model, **run, backend={"name": "transformers"})
    assert summary.cache_hits == 0 and {r.id.split("/")[0] for r in model.requests} == set(STAGES)
    assert [summary.total.stages[s].redone for s in STAGES] == [1, 0, 0]


def test_a_stage_run_before_the_one_it_needs_says_so(sample_dataset, tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "segment",
            "--dataset",
            str(sample_dataset),
            "--output",
            str(tmp_path / "out"),
            "--set",
            "backend.name=dryrun",
            "--set",
            "episodes=[0, 1]",
        ],
        env={"COLUMNS": "200"},
    )
    assert result.exit_code == 0, result.output
    assert "2 episodes lack an earlier stage the requested ones need" in result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["throughput"]["total"]["waiting"] == 2 and summary["throughput"]["total"]["episodes"] == 0


def test_episodes_the_source_changed_under_their_labels_are_relabelled(tmp_path):
    """The dataset was replaced after a finished run (another seed: other instructions and lengths at the same
    indices): a rerun redoes those episodes instead of keeping the old labels as done, says how many, and exports
    what the new episodes hold."""
    from tread_local.sample_data import generate_sample_dataset

    data, out = tmp_path / "sample", tmp_path / "out"
    generate_sample_dataset(data, episodes=2, seed=0)
    backend, printed = SchemaAnswers(), io.StringIO()
    first = _run(backend, dataset=str(data), output=str(out))
    assert first.done == 2 and first.total.changed == 0
    generate_sample_dataset(data, episodes=2, seed=5)
    episodes = {ep.index: ep for ep in open_source(data).episodes(None, out)}
    differ = [i for i, rec in read_labels(out / "labels.jsonl").items() if rec.length != episodes[i].length]
    assert differ  # the draw made other episodes of the same indices
    again = relabel(
        load_config(None, {"dataset": str(data), "output": str(out)}),
        make_backend=lend(backend),
        console=Console(file=printed, width=200),
    )
    assert again.total.changed >= len(differ) and again.failed == 0 and again.done == 2
    labels = read_labels(out / "labels.jsonl")
    assert {i: (r.instruction, r.length) for i, r in labels.items()} == {
        i: (ep.instruction, ep.length) for i, ep in episodes.items()
    }
    assert f"{again.total.changed} episodes differ from their labels" in printed.getvalue()
    unchanged = _run(backend, dataset=str(data), output=str(out))
    assert unchanged.total.changed == 0 and unchanged.cache_misses == 0


def test_episodes_whose_video_was_reencoded_under_their_labels_are_relabelled(tmp_path):
    """The run camera's mp4 of one episode replaced by another encoding of as many frames (other pixels, another
    quality; instruction, length and fps unchanged): a rerun relabels that episode alone and says so; the other
    camera's video changing changes nothing; a rerun after that asks nothing and writes the same labels."""
    from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
    from tread_local.sample_data import generate_sample_dataset

    data, out = generate_sample_dataset(tmp_path / "sample", episodes=2, seed=0), tmp_path / "out"
    dataset = LeRobotV3Dataset(data)
    camera, other = dataset.camera_keys
    backend, printed = SchemaAnswers(), io.StringIO()
    run = {"dataset": str(data), "output": str(out)}
    assert _run(backend, **run).done == 2
    before = read_labels(out / "labels.jsonl")
    assert [dataset.episode(1).length, dataset.fps] == [before[1].length, before[1].fps]

    reencode_video(dataset.video_file(1, camera))
    assert LeRobotV3Dataset(data).episode(1).length == before[1].length  # what the labels compared until now
    sent = len(backend.requests)
    again = relabel(load_config(None, run), make_backend=lend(backend), console=Console(file=printed, width=200))
    assert again.total.changed == 1 and again.done == 2 and again.failed == 0
    assert {r.id.split("/")[1] for r in backend.requests[sent:]} == {"1"}  # episode 0 stays done, nothing asked
    assert "1 episodes differ from their labels (instruction, length, fps or frames' files)" in printed.getvalue()
    after = read_labels(out / "labels.jsonl")
    assert after[0] == before[0] and after[1].status == "done"
    assert after[1].frames_identity[camera] != before[1].frames_identity[camera]

    reencode_video(dataset.video_file(0, other))  # not the camera the stages show
    labels = (out / "labels.jsonl").read_bytes()
    unchanged = _run(backend, **run)
    assert unchanged.total.changed == 0 and unchanged.cache_misses == 0
    assert (out / "labels.jsonl").read_bytes() == labels


def test_a_run_resolves_its_engine_once(sample_dataset, tmp_path, monkeypatch):
    """The run's engine spec (card, backend, options, sampling) is resolved once, where the run starts, and
    handed down: every module that imported engine_spec is counted, a Ray worker is handed its spec."""
    import sys

    from tread_local import engine
    from tread_local.executors.ray_executor import ShardWorker

    calls = []

    def counted(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    original = engine.engine_spec
    for module in [m for m in list(sys.modules.values()) if getattr(m, "engine_spec", None) is original]:
        monkeypatch.setattr(module, "engine_spec", counted)
    backend = SchemaAnswers()
    config = load_config(None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "episodes": [0]})
    assert calls == []  # loading a config resolves no engine
    assert relabel(config, make_backend=lend(backend), console=Console(file=io.StringIO())).done == 1
    assert len(calls) == 1
    worker = ShardWorker(config, open_source(config.dataset), original(config), 0, lambda spec: backend)
    assert len(calls) == 1 and worker.engine.backend is backend


def test_a_command_classifies_its_source_once(sample_dataset, tmp_path, monkeypatch):
    """The dataset's format is detected once per command, where it starts (open_source), and the Source is handed
    down: to the runner and its preparation workers (a thread here, so that they are counted), the export and the
    run's end, a Ray worker. Every format's `detect` is counted; each classification tries the first one."""
    from tread_local import sources
    from tread_local.engine import engine_spec
    from tread_local.executors.ray_executor import ShardWorker
    from tread_local.executors.shards import plan_shards
    from tread_local.runner import run_fingerprints

    calls = []
    for kind in sources.SOURCES:

        def counted(cls, path, original=kind.detect.__func__):
            calls.append(cls)
            return original(cls, path)

        monkeypatch.setattr(kind, "detect", classmethod(counted))
    out, backend = tmp_path / "out", SchemaAnswers()
    run = {"dataset": str(sample_dataset), "output": str(out), "episodes": [0], "prepare_workers": 0}
    config = load_config(None, run)
    assert relabel(config, make_backend=lend(backend), console=Console(file=io.StringIO())).done == 1
    assert calls == [sources.SOURCES[0]]  # the relabel run, its export included
    cli = CliRunner()
    for command in (["export"], ["mix", "--no-materialise"], ["eval", "--no-paraphrases"]):
        calls.clear()
        result = cli.invoke(app, [*command, "--dataset", str(sample_dataset), "--output", str(out)])
        assert result.exit_code == 0, result.output
        assert calls == [sources.SOURCES[0]], command
    source, spec = open_source(config.dataset), engine_spec(config)
    episodes = sources.run_episodes(config, source)
    calls.clear()
    worker = ShardWorker(config, source, spec, 0, lambda spec: backend)
    (shard,) = plan_shards([ep.index for ep in episodes], 1)
    assert worker.run_shard(shard, str(out), run_fingerprints(config, spec, episodes, STAGES), False).report
    assert calls == []  # the Ray worker reads the Source it was handed
