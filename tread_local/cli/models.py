"""`tread model`, `tread serve`, `tread doctor`: the model cards, the server, what this machine runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from tread_local.cards import TINY_CARD, ModelCard, all_cards, load_card
from tread_local.cli.common import (
    _fail,
    _say,
    _user_errors,
    app,
    console,
    model_app,
)
from tread_local.errors import TreadError


@app.command("serve", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def serve_cmd(
    ctx: typer.Context,
    card: Annotated[str, typer.Option("--card", help="Model card name or YAML path.")] = "tiny-qwen2.5-vl",
    weights: Annotated[
        str | None, typer.Option(help="Overrides the card's weights (local folder or cached hub id).")
    ] = None,
    adapter: Annotated[
        str | None, typer.Option(help="A LoRA adapter folder (tread finetune train) to serve beside the base model.")
    ] = None,
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 8000,
    ready_timeout: Annotated[float, typer.Option(help="Seconds to wait for the server to be ready.")] = 900.0,
) -> None:
    """Start vLLM's OpenAI-compatible server with the card's settings; arguments after `--` go to vLLM."""
    import signal

    from tread_local.backends.vllm_server import server_command, start_server

    def interrupt(*_: object) -> None:  # SIGTERM (systemd, Kubernetes, kill) stops it as Ctrl-C does
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: stopping is under way
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)  # from the start: a server still starting is stopped too
    try:
        c = load_card(card)
        c = c.model_copy(update={k: v for k, v in (("weights", weights), ("adapter", adapter)) if v})
        _say(" ".join(server_command(c, host, port, ctx.args)))
        server = start_server(c, host, port, ctx.args, ready_timeout_s=ready_timeout)
    except TreadError as e:
        raise _fail(e) from None
    except KeyboardInterrupt:  # start_server stopped it
        raise typer.Exit(0) from None
    adapter_set = "" if c.adapter is None else f" --set model.adapter={c.adapter_path()}"
    _say(
        f"serving card {c.name!r} at {server.url} (PID {server.pid}); relabel through it with "
        f"--set backend.name=openai --set backend.options.url={server.url}{adapter_set}"
    )
    try:
        server.process.wait()
    except KeyboardInterrupt:
        server.stop()
    raise typer.Exit(0 if server.process.returncode in (0, -signal.SIGTERM) else 1)


@model_app.command("list")
@_user_errors
def model_list(
    budget: Annotated[
        bool,
        typer.Option(
            "--budget",
            help=(
                "Instead: each card's token budget on LIBERO-like episodes (128x128 and 256x256 frames, 20 fps, "
                "10/30/60 s): every stage's prompt tokens and longest possible answer against max_model_len and "
                "max_tokens. No weights needed. Exit code 1 when a card does not fit."
            ),
        ),
    ] = False,
) -> None:
    """Show the model cards in model_cards/, every setting, one table per card."""
    cards = all_cards()
    if budget:
        _print_budgets(cards)
        return
    out = Console()
    for c in cards:
        out.print(c)


def _print_budgets(cards: list[ModelCard]) -> None:
    from tread_local.budget import budget_report

    report = budget_report(cards)
    Console().print(report)
    if report.misfits:
        _say(f"[red]does not fit:[/red] {', '.join(report.misfits)}")
        raise typer.Exit(1)


@app.command("doctor")
def doctor_cmd() -> None:
    """What this machine can do: GPUs, the torch and vLLM builds, ffmpeg, TensorFlow, each card's
    weights and whether they fit the GPUs. Exit code 1 when no relabel run can work here."""
    from tread_local.doctor import run_checks

    report = run_checks()
    Console().print(report)
    raise typer.Exit(1 if report.blocking else 0)


@model_app.command("build-tiny")
@_user_errors
def model_build_tiny(
    out_dir: Annotated[
        Path | None,
        typer.Argument(
            help="Folder for the checkpoint (default: the card's weights path); empty, or a build to replace."
        ),
    ] = None,
    card: Annotated[
        str, typer.Option("--card", help="The tiny card whose model to build: tiny-qwen2.5-vl or tiny-qwen3-vl.")
    ] = TINY_CARD,
    seed: Annotated[int, typer.Option(help="Random seed of the weights.")] = 0,
) -> None:
    """Write a tiny random model of a tiny card's family (real vocabulary, chat template and processors);
    nothing is downloaded."""
    from tread_local.tiny import build_tiny, tiny_model

    tiny_model(card)  # a card with no tiny model: one line, before its weights path is looked at
    target = out_dir or Path(load_card(card).weights_path())
    console.print(f"tiny model: {build_tiny(target, seed=seed, card=card)}")
