"""The local executor: the stages in this process with one engine, then the run finished."""

from __future__ import annotations

from collections.abc import Sequence

from rich.console import Console

from tread_local.backends.base import Backend
from tread_local.config import RunConfig
from tread_local.engine import Engine, engine_spec
from tread_local.finish import RunSummary, finish_run
from tread_local.labels import STAGES, Stage
from tread_local.lock import output_lock
from tread_local.runner import run_stages
from tread_local.sources import config_source, run_episodes


def run(
    config: RunConfig,
    stages: Sequence[Stage] = STAGES,
    *,
    where: str = "config",
    export: bool = True,
    retry_failed: bool = False,
    console: Console | None = None,
    backend: Backend | None = None,
) -> RunSummary:
    """Relabel holding the output folder's lock (a second run on it is refused). `backend`: an
    engine to use instead of the config's (tests); it is not closed here. `where`: the config file,
    as errors in its engine settings name it."""
    engine = Engine(engine_spec(config, where), None if backend is None else lambda _: backend)
    source = config_source(config, where)  # a wrong dataset path creates no output folder
    console = console or Console(stderr=True)
    with output_lock(config.output_dir):
        episodes = run_episodes(config, source)
        try:
            report = run_stages(
                config, source, episodes, stages, engine=engine, retry_failed=retry_failed, console=console
            )
        finally:
            if backend is None:
                engine.close()
        return finish_run(config, source, episodes, [report], report.seconds, export=export, console=console)
