"""What every `tread` command shares: the app and its command groups, the common options, how a config is
read from them, one-line errors, and running the stages."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, ParamSpec, TypeVar

import typer
from rich.console import Console, RichCast

from tread_local.backends.base import BackendStopped
from tread_local.config import RunConfig, load_config, parse_override
from tread_local.errors import ConfigError, MissingInput, TreadError
from tread_local.labels import LABELS_FILE, LabelStore, Stage

P = ParamSpec("P")
R = TypeVar("R")

app = typer.Typer(
    help="Relabel robot demonstration datasets with a local vision-language model (TREAD).", no_args_is_help=True
)
model_app = typer.Typer(help="Model cards and the tiny test model.", no_args_is_help=True)
app.add_typer(model_app, name="model")
cache_app = typer.Typer(help="The request cache of an output folder.", no_args_is_help=True)
app.add_typer(cache_app, name="cache")
convert_app = typer.Typer(help="Convert other dataset formats to LeRobot v3.0.", no_args_is_help=True)
app.add_typer(convert_app, name="convert")
hooks_app = typer.Typer(help="Training commands for a materialised mixture.", no_args_is_help=True)
app.add_typer(hooks_app, name="hooks")
finetune_app = typer.Typer(help="LoRA fine-tuning of the VLM on labels.jsonl (peft).", no_args_is_help=True)
app.add_typer(finetune_app, name="finetune")
console = Console(stderr=True)

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="Run config YAML.")]
DatasetOpt = Annotated[
    Path | None, typer.Option("--dataset", "-d", help="Source dataset folder (overrides the config).")
]
OutputOpt = Annotated[Path | None, typer.Option("--output", "-o", help="Output folder (default: <dataset>.tread).")]
CardOpt = Annotated[str | None, typer.Option("--card", help="Model card name or YAML path.")]
SetOpt = Annotated[
    list[str] | None, typer.Option("--set", "-s", help="Override a setting: KEY=VALUE (dotted keys, YAML values).")
]
RetryOpt = Annotated[bool, typer.Option("--retry-failed", help="Run failed episodes again.")]
GroundTruthOpt = Annotated[
    Path | None,
    typer.Option("--ground-truth", "-g", help="Segments JSONL (default: <dataset>/ground_truth.jsonl if present)."),
]
ParaphrasesOpt = Annotated[
    bool, typer.Option("--paraphrases/--no-paraphrases", help="Score paraphrases with all-MiniLM-L6-v2.")
]


def _config(
    config: Path | None, dataset: Path | None, output: Path | None, card: str | None, sets: list[str] | None
) -> RunConfig:
    overrides: dict[str, Any] = dict(parse_override(s) for s in sets or [])
    for key, value in (("dataset", dataset), ("output", output), ("model.card", card)):
        if value is not None:
            overrides[key] = str(value)
    if config is None and "dataset" not in overrides and output is not None and output.name.endswith(".tread"):
        beside = output.with_name(output.name.removesuffix(".tread"))  # the default <dataset>.tread layout
        if not beside.exists():
            raise ConfigError(
                f"{beside}: no dataset there, where --output {output} says its dataset is; give --dataset"
            )
        overrides["dataset"] = str(beside)
    if config is None and "dataset" not in overrides:
        raise ConfigError("no dataset: give --dataset or a --config that names one")
    return load_config(config, overrides)


def _say(text: str | RichCast) -> None:
    """Print a message (or a result whose __rich__ gives one) as it is: paths and numbers not recoloured, long
    lines not broken."""
    console.print(text, highlight=False, soft_wrap=True)


def _fail(e: Exception) -> typer.Exit:
    _say(f"[red]error:[/red] {e}")
    return typer.Exit(2)


def _user_errors(command: Callable[P, R]) -> Callable[P, R]:
    """A command whose TreadError (bad input, configuration, an output in use...) is printed as one
    line with exit code 2; any other exception is a bug and shows its traceback."""

    @functools.wraps(command)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except TreadError as e:
            raise _fail(e) from None

    return run


# A run that stopped because its backend stopped answering (BackendStopped: a server down for longer
# than backend.options.server_wait_s, a dead engine): what was finished is kept, the same command resumes.
EXIT_STOPPED = 3
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports a command SIGINT stopped


def _run(
    cfg: RunConfig, stages: tuple[Stage, ...], export: bool, retry_failed: bool = False, where: str = "config"
) -> None:
    from tread_local.cache import CACHE_FILE
    from tread_local.executors import (
        relabel,  # heavy imports only for commands that run stages
    )

    labels = cfg.output_dir / LABELS_FILE
    try:  # executor.kind picks where the stages run (tread_local/executors)
        summary = relabel(cfg, stages, where=where, export=export, retry_failed=retry_failed, console=console)
    except BackendStopped as e:  # other BackendErrors (no weights, wrong model...) are bad configuration: exit 2
        _say(f"[red]error:[/red] {e}")
        _say(
            f"stopped: everything finished so far is kept in {labels} and the request cache "
            f"{cfg.output_dir / CACHE_FILE}; run the same command again to resume"
        )
        raise typer.Exit(EXIT_STOPPED) from None
    except KeyboardInterrupt:
        _say(
            f"interrupted: everything finished so far is kept in {labels} and the request cache "
            f"{cfg.output_dir / CACHE_FILE}; run the same command again to resume"
        )
        raise typer.Exit(EXIT_INTERRUPTED) from None
    _say(f"labels: {labels}")
    if summary.failed:
        raise typer.Exit(1)


@contextlib.contextmanager
def _labelled(cfg: RunConfig, what: str) -> Iterator[LabelStore]:
    """The run's labels, compacted, with the output folder's lock held, for commands that work from
    finished labels (their source opened first): an output folder without labels is an error before
    anything is created in it."""
    from tread_local.lock import output_lock

    store = LabelStore(cfg.output_dir / LABELS_FILE)
    missing = MissingInput(f"{store.path}: no labels to {what} (run tread relabel first)")
    if not (store.path.exists() or store.journal.exists()):
        raise missing
    with output_lock(cfg.output_dir):
        store.compact()  # a journal of nothing but a cut-short line leaves no labels
        if not store.path.exists():
            raise missing
        yield store
