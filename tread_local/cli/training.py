"""`tread mix`, `tread remix`, `tread finetune`: the mixtures and the VLM's fine-tuning."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tread_local.cli.common import (
    CardOpt,
    ConfigOpt,
    DatasetOpt,
    OutputOpt,
    SetOpt,
    _config,
    _labelled,
    _say,
    _user_errors,
    app,
    console,
    finetune_app,
)
from tread_local.config import parse_override
from tread_local.hooks.settings import REMIX_SMOOTHING, REMIX_STEP_SIZE


@app.command("mix")
@_user_errors
def mix_cmd(
    config: ConfigOpt = None,
    dataset: DatasetOpt = None,
    output: OutputOpt = None,
    set_: SetOpt = None,
    with_: Annotated[str, typer.Option("--with", help="D_A or D_H: the relabelled dataset mixed with D.")] = "D_A",
    ratio: Annotated[str, typer.Option(help="D:D_X as a proportion of frames, e.g. 1:2, 1:1.5 or 1:1.1.")] = "1:2",
    materialise: Annotated[
        bool, typer.Option("--materialise/--no-materialise", help="Also write the mixture as one LeRobot v3.0 dataset.")
    ] = True,
    losses: Annotated[
        Path | None,
        typer.Option(
            help="Mean reference/proxy loss per domain (JSON) that you supply: ONE DoReMi-style update of the "
            "weights from them (not Re-Mix, which trains and updates at every step: tread remix)."
        ),
    ] = None,
    step: Annotated[float, typer.Option(help="Step size of the --losses update.")] = REMIX_STEP_SIZE,
    smoothing: Annotated[
        float, typer.Option(help="Smoothing of the --losses update toward the ratio's weights.")
    ] = REMIX_SMOOTHING,
) -> None:
    """Build the training mixture of D with D_A or D_H: weights (mixture.json) and one dataset (no VLM calls)."""
    from tread_local.export.mix import build_mixture
    from tread_local.sources import config_source

    cfg = _config(config, dataset, output, None, set_)
    source = config_source(cfg, str(config or "config"))
    with _labelled(cfg, "mix") as store:
        result = build_mixture(
            cfg,
            source,
            list(store.records()),
            with_,
            ratio,
            materialise=materialise,
            losses=losses,
            step=step,
            smoothing=smoothing,
        )
    _say(result)


@app.command("remix")
@_user_errors
def remix_cmd(
    mixture: Annotated[Path, typer.Option("--mixture", "-m", help="A mixture folder written by `tread mix`.")],
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            "-c",
            help="Re-Mix YAML, e.g. finetune/remix-smoke.yaml or finetune/remix-gpu.yaml (default: smoke's).",
        ),
    ] = None,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Run folder (default: <mixture>/../remix_<mixture name>).")
    ] = None,
    set_: SetOpt = None,
    materialise: Annotated[
        bool | None,
        typer.Option(
            "--materialise/--no-materialise",
            help="Also write the new mixture as one LeRobot v3.0 dataset (default: if the initial mixture is one).",
        ),
    ] = None,
) -> None:
    """Re-Mix: train a reference and a proxy policy on the mixture, updating its domain weights at every step; write
    the step-averaged weights as a new mixture (<output>/mixture/). A rerun continues from the checkpoints."""
    from tread_local.remix.train import default_output, load_remix_config, run_remix

    cfg = load_remix_config(config, dict(parse_override(s) for s in set_ or []))
    out = output or default_output(mixture)
    result = run_remix(mixture, cfg, out, materialise=materialise, console=console)
    _say(result)


@finetune_app.command("train")
@_user_errors
def finetune_train_cmd(
    config: Annotated[
        Path, typer.Option("--config", "-c", help="Finetune YAML, e.g. finetune/lora.yaml or finetune/tiny-smoke.yaml.")
    ],
    labels: Annotated[
        Path | None, typer.Option("--labels", "-l", help="A labels.jsonl (overrides data.labels).")
    ] = None,
    captions: Annotated[
        Path | None, typer.Option("--captions", help="A captions JSONL (overrides data.captions).")
    ] = None,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="Output folder (default: <labels or captions folder>/finetune/<config name>)."
        ),
    ] = None,
    set_: SetOpt = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in the output folder from its latest saved state.")
    ] = False,
) -> None:
    """Train a LoRA adapter on the done episodes of a labels.jsonl and/or a captions JSONL; writes adapter/, checkpoints and metrics.jsonl."""  # noqa: E501 - typer help text: a line break would show in --help
    from tread_local.finetune.train import (
        data_file,
        default_output,
        load_finetune_config,
        train,
    )

    overrides = dict(parse_override(s) for s in set_ or [])
    cfg = load_finetune_config(config, overrides | ({"data.captions": str(captions)} if captions else {}))
    path = labels or cfg.data.labels
    result = train(cfg, path, output or default_output(cfg, data_file(cfg, path), config.stem), log=_say, resume=resume)
    if not result.main_process:  # accelerate launch: the main process reports
        return
    _say(
        f"adapter: {result.adapter} ({result.train_examples} train / {result.eval_examples} eval examples); "
        f"metrics: {result.output_dir / 'metrics.jsonl'}; use it with --set model.adapter={result.adapter}"
    )
    for example, why in result.skipped:
        _say(f"[yellow]skipped[/yellow] {example}: {why}")


@finetune_app.command("merge")
@_user_errors
def finetune_merge_cmd(
    adapter: Annotated[Path, typer.Argument(help="An adapter folder written by `tread finetune train`.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the merged checkpoint.")],
    card: CardOpt = None,
) -> None:
    """Write a full checkpoint with the adapter merged into its base weights (for vLLM or the transformers backend)."""
    from tread_local.finetune.train import adapter_card, merge

    path = merge(adapter, output, adapter_card(adapter, card))
    _say(f"merged checkpoint: {path}; relabel with it: --set model.weights={path}")
