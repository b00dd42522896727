"""Executors: where a run's stages run, and the run's life cycle, written once here (`relabel`):

    check (engine spec, source, output folder, executor settings) -> lock the output folder ->
    resolve the episodes, check the engine's weights -> the executor runs the stages -> finish
    (labels compacted, D_A/D_H exported, summary.json, the table)

Bad input found before the stages start leaves nothing behind: what can be checked is checked
before the output folder is made, and a folder made for a run whose episodes cannot be read is
removed again (a missing model included: it is found before the first request).

An executor (executors/plan.py: `Executor.execute(plan, make_backend)`) decides only where
tread_local.runner.run_stages runs and on which episodes: in this process (local.py) or in Ray
actors, a shard each (ray_executor.py). `config.executor.kind` picks one; the stages never know
which one runs them.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence

from rich.console import Console

from tread_local.config import RunConfig, absolute_paths
from tread_local.engine import engine_spec
from tread_local.errors import TreadError
from tread_local.executors.local import LocalExecutor
from tread_local.executors.plan import BackendFactory, Executor, RunPlan
from tread_local.executors.ray_executor import RayExecutor
from tread_local.finish import RunSummary, finish_run
from tread_local.labels import LABELS_FILE, STAGES, LabelStore, Stage
from tread_local.lock import output_lock
from tread_local.sources import check_output, config_source, run_episodes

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
    registry (tests, benchmarks); the registry's engines need their weights here."""
    executor = EXECUTORS[config.executor.kind]()
    if executor.elsewhere:
        config = absolute_paths(config)
    spec = engine_spec(config, where)  # the engine's settings checked before anything starts
    source = config_source(config, where)  # a wrong dataset path creates no output folder
    check_output(config, source)
    executor.check(config)
    out, console = config.output_dir, console or Console(stderr=True)
    fresh = not out.exists()
    with output_lock(out):  # held to the end, the exports included
        try:
            LabelStore(out / LABELS_FILE).compact()  # what a killed run left in the journal
            episodes = run_episodes(config, source)  # an RLDS source makes its copy of D here
            if make_backend is None and not executor.elsewhere:  # Ray workers may hold weights this machine lacks
                spec.check_weights()  # at once, not at the first request
        except TreadError:
            if fresh:  # made by this call, for a run that cannot start: nothing of it is left
                shutil.rmtree(out)
            raise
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
