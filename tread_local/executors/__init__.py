"""Executors: where a run's stages run. Each is one module with a `run(config, stages, *, where,
export, retry_failed, console)` that resolves the run's engine once (tread_local.engine.engine_spec;
`where` names the config file in its errors), calls tread_local.runner.run_stages (in this process,
or in workers on parts of the episode list, each handed that engine) and then
tread_local.finish.finish_run once; the stages never know which one runs them.
`config.executor.kind` picks one."""

from __future__ import annotations

from collections.abc import Sequence
from importlib import import_module

from rich.console import Console

from tread_local.config import RunConfig
from tread_local.finish import RunSummary
from tread_local.labels import STAGES, Stage

EXECUTORS: dict[str, str] = {
    "local": "tread_local.executors.local",
    "ray": "tread_local.executors.ray_executor",
}


def relabel(
    config: RunConfig,
    stages: Sequence[Stage] = STAGES,
    *,
    where: str = "config",
    export: bool = True,
    retry_failed: bool = False,
    console: Console | None = None,
) -> RunSummary:
    """Run the stages with the config's executor, then finish the run (labels, exports, summary)."""
    executor = import_module(EXECUTORS[config.executor.kind])
    return executor.run(config, stages, where=where, export=export, retry_failed=retry_failed, console=console)
