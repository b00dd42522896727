"""The run's life cycle, written once (tread_local.executors.relabel): it locks the output folder,
resolves the run (engine spec, source, episodes) and hands an executor a RunPlan; the executor only
decides where run_stages runs on which episodes, and nothing is written into the user's config."""

from __future__ import annotations

import io
import json

from conftest import SchemaAnswers
from rich.console import Console

from tread_local import executors
from tread_local.config import load_config
from tread_local.engine import engine_spec
from tread_local.executors import local, ray_executor, relabel
from tread_local.executors.plan import Executed, Executor, RunPlan, lend
from tread_local.executors.shards import plan_shards
from tread_local.labels import STAGES, read_labels
from tread_local.runner import run_fingerprints
from tread_local.sources import open_source


def _quiet() -> Console:
    return Console(file=io.StringIO())


def test_an_executor_is_handed_the_resolved_run_and_its_result_finishes_it(sample_dataset, tmp_path, monkeypatch):
    plans: list[RunPlan] = []

    class Recording(Executor):
        def execute(self, plan, make_backend):
            plans.append(plan)
            return Executed([], 0.0, {"recorded": True}, "recorded: one plan")

    monkeypatch.setitem(executors.EXECUTORS, "local", Recording)
    config = load_config(None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "episodes": [2, 0]})
    printed = io.StringIO()
    summary = relabel(config, ("decompose",), console=Console(file=printed, width=200))
    (plan,) = plans
    assert plan.config is config and plan.spec == engine_spec(config) and plan.out == config.output_dir
    assert [ep.index for ep in plan.episodes] == [2, 0] and plan.stages == ("decompose",)
    assert plan.source == open_source(config.dataset)
    # The executor's result is finished by the life cycle: summary.json with its extra, its note after the table.
    assert summary.episodes == 0 and json.loads((config.output_dir / "summary.json").read_text())["recorded"]
    assert printed.getvalue().rstrip().endswith("recorded: one plan")


def test_run_stages_gets_the_users_config_and_its_episodes_and_folders_as_arguments(
    sample_dataset, tmp_path, monkeypatch
):
    """In this process and in a Ray worker (called here, in this process): the config run_stages reads is the
    run's own object, unchanged; the episodes, the output folder and the preparation processes are arguments."""
    calls = []
    original = local.run_stages

    def recording(config, source, episodes, stages, **kwargs):
        calls.append((config, [ep.index for ep in episodes], kwargs))
        return original(config, source, episodes, stages, **kwargs)

    monkeypatch.setattr(local, "run_stages", recording)
    monkeypatch.setattr(ray_executor, "run_stages", recording)
    run = {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "episodes": [0, 1]}
    config = load_config(None, run)
    before = config.model_dump()
    assert relabel(config, make_backend=lend(SchemaAnswers()), console=_quiet()).done == 2
    [(seen, episodes, kwargs)] = calls
    assert seen is config and episodes == [0, 1] and kwargs["out"] == config.output_dir
    assert "run_out" not in kwargs and "prepare_workers" not in kwargs

    source, spec = open_source(config.dataset), engine_spec(config)
    worker = ray_executor.ShardWorker(config, source, spec, 0, lambda spec: SchemaAnswers())
    shard = plan_shards([0, 1], 1)[1]
    fingerprints = run_fingerprints(
        config, spec, [ep for ep in source.episodes(None, tmp_path) if ep.index < 2], STAGES
    )
    ray_out = tmp_path / "ray"
    assert worker.run_shard(shard, str(ray_out), fingerprints, False).report.episodes == 1
    seen, episodes, kwargs = calls[1]
    assert seen is config and episodes == [1]
    assert kwargs["out"] == shard.folder(ray_out) and kwargs["run_out"] == ray_out and kwargs["prepare_workers"] == 1
    assert list(read_labels(shard.folder(ray_out) / "labels.jsonl")) == [1]
    assert config.model_dump() == before  # nothing of either executor was written into it
