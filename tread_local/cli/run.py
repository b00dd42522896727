"""`tread relabel` and its stages, `tread export`, `tread demo`, `tread cache stats`: running and resuming a
relabelling."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from tread_local.cards import load_card
from tread_local.cli.common import (
    CardOpt,
    ConfigOpt,
    DatasetOpt,
    OutputOpt,
    RetryOpt,
    SetOpt,
    _config,
    _fail,
    _labelled,
    _run,
    _user_errors,
    app,
    cache_app,
    console,
)
from tread_local.config import load_config
from tread_local.errors import MissingInput
from tread_local.labels import STAGES, Stage


def _stage_command(stages: tuple[Stage, ...], export: bool, doc: str):  # typer command factory
    @_user_errors
    def command(
        config: ConfigOpt = None,
        dataset: DatasetOpt = None,
        output: OutputOpt = None,
        card: CardOpt = None,
        set_: SetOpt = None,
        retry_failed: RetryOpt = False,
    ) -> None:
        _run(_config(config, dataset, output, card, set_), stages, export, retry_failed, str(config or "config"))

    command.__doc__ = doc
    return command


app.command("relabel")(_stage_command(STAGES, True, "Run all three stages and write labels.jsonl, D_A, D_H and D_L."))
app.command("decompose")(_stage_command(("decompose",), False, "Stage 1 only: sub-task plans."))
app.command("segment")(_stage_command(("segment",), False, "Stage 2 only: sub-task start/end times (needs stage 1)."))
app.command("diversify")(_stage_command(("diversify",), False, "Stage 3 only: paraphrases (needs stage 2)."))


@app.command("export")
@_user_errors
def export_cmd(
    config: ConfigOpt = None, dataset: DatasetOpt = None, output: OutputOpt = None, set_: SetOpt = None
) -> None:
    """Write D_A, D_H and D_L from an existing labels.jsonl (no VLM calls)."""
    from tread_local.export.datasets import export_datasets
    from tread_local.sources import config_source

    cfg = _config(config, dataset, output, None, set_)
    source = config_source(cfg, str(config or "config"))
    with _labelled(cfg, "export") as store:
        results = export_datasets(cfg, source, store.records())
    for x in results:
        console.print(x)


@app.command("demo")
@_user_errors
def demo_cmd(
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the sample data and the results.")] = Path(
        "tread-demo"
    ),
    episodes: Annotated[int, typer.Option(help="Number of sample episodes.")] = 8,
) -> None:
    """Build the tiny model and the sample data (if absent) and relabel it end to end on the CPU."""
    from tread_local.sample_data import generate_sample_dataset
    from tread_local.tiny import build_tiny

    card = load_card("tiny-qwen2.5-vl")
    console.print(f"tiny model: {build_tiny(Path(card.weights_path()))}")
    dataset = output / "sample"
    if not (dataset / "meta" / "info.json").exists():
        generate_sample_dataset(dataset, episodes=episodes)
    console.print(f"sample dataset: {dataset}")
    _run(load_config(None, {"dataset": str(dataset), "model": {"card": card.name}}), STAGES, True)


@cache_app.command("stats")
@_user_errors
def cache_stats(
    config: ConfigOpt = None, dataset: DatasetOpt = None, output: OutputOpt = None, set_: SetOpt = None
) -> None:
    """Stored answers and each run's hits (answered from the cache) and misses (sent to the model)."""
    from tread_local.cache import CACHE_FILE, RequestCache

    cfg = _config(config, dataset, output, None, set_)
    path = cfg.output_dir / CACHE_FILE
    if not path.exists():
        raise _fail(MissingInput(f"{path}: no request cache (nothing was relabelled into {cfg.output_dir} yet)"))
    cache = RequestCache(path)
    stats = cache.stats()
    cache.close()
    Console().print(stats, crop=False)
