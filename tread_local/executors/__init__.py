"""Executors: where a run's stages run, and the run's life cycle, written once here (`relabel`):

    lock the output folder -> resolve (config -> engine spec -> source -> episodes) -> the
    executor runs the stages -> finish (labels compacted, D_A/D_H exported, summary.json, the table)

An executor (executors/plan.py: `Executor.execute(plan, make_backend)`) decides only where
tread_local.runner.run_stages runs and on which episodes: in this process (local.py) or in Ray
actors, a shard each (ray_executor.py). `config.executor.kind` picks one; the stages never know
which one runs them.
"""

from __future__ import annotations

from collections.abc import Sequence

from rich.console import Console

from tread_local.config import RunConfig, absolute_paths
from tread_local.engine import engine_spec
from tread_local.executors.local import LocalExecutor
from tread_local.executors.plan import BackendFactory, Executor, RunPlan
from tread_local.executors.ray_executor import RayExecutor
from tread_local.finish import RunSummary, finish_run
from tread_local.labels import LABELS_FILE, STAGES, LabelStore, Stage
from tread_local.lock import output_lock
from tread_local.sources import config_source, run_episodes

EXECUTORS: dict[str, type[Executor]] = {"local": LocalExecutor, "ray": RayExecutor}


def relabel(
    config: RunConfig,
    stages: Sequence[Stage] = STAGES,
    *,
    where: str = "config",
    export: bool = True,
    retry_failed: bool = False,
    console: Console | None = None,
    make_backend: BackendFactory | None = None,
) -> RunSummary:
    """Relabel with the config's executor, then finish the run (labels, exports, summary); a second
    run on the same output folder is refused while this one holds its lock. `where`: the config
    file, as errors in its settings name it. `make_backend(spec)`: builds the engines instead of the
    registry (tests, benchmarks)."""
    executor = EXECUTORS[config.executor.kind]()
    if executor.elsewhere:
        config = absolute_paths(config)
    spec = engine_spec(config, where)  # the engine's settings checked before anything starts
    source = config_source(config, where)  # a wrong dataset path creates no output folder
    out, console = config.output_dir, console or Console(stderr=True)
    with output_lock(out):  # held to the end, the exports included
        LabelStore(out / LABELS_FILE).compact()  # what a killed run left in the journal
        episodes = run_episodes(config, source)
        plan = RunPlan(config, spec, source, tuple(episodes), tuple(stages), out, retry_failed, console)
        executed = executor.execute(plan, make_backend)
        summary = finish_run(
            config,
            source,
            episodes,
            executed.workers,
            executed.wall,
            export=export,
            console=console,
            extra=executed.extra,
        )
    if executed.note:
        console.print(executed.note)
    return summary
