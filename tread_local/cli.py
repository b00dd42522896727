"""The `tread` command line."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from tread_local.backends.base import BackendStopped
from tread_local.cards import TINY_CARD, ModelCard, all_cards, card_rows, load_card
from tread_local.config import RunConfig, load_config, parse_override
from tread_local.errors import ConfigError, MissingInput, TreadError
from tread_local.hooks.settings import REMIX_SMOOTHING, REMIX_STEP_SIZE, OctoSettings, TrainSettings
from tread_local.labels import LABELS_FILE, STAGES, LabelStore, Stage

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


def _say(text: str) -> None:
    """Print a message as it is: paths and numbers not recoloured, long lines not broken."""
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


app.command("relabel")(_stage_command(STAGES, True, "Run all three stages and write labels.jsonl, D_A and D_H."))
app.command("decompose")(_stage_command(("decompose",), False, "Stage 1 only: sub-task plans."))
app.command("segment")(_stage_command(("segment",), False, "Stage 2 only: sub-task start/end times (needs stage 1)."))
app.command("diversify")(_stage_command(("diversify",), False, "Stage 3 only: paraphrases (needs stage 2)."))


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


@app.command("export")
@_user_errors
def export_cmd(
    config: ConfigOpt = None, dataset: DatasetOpt = None, output: OutputOpt = None, set_: SetOpt = None
) -> None:
    """Write D_A and D_H from an existing labels.jsonl (no VLM calls)."""
    from tread_local.export.datasets import export_datasets
    from tread_local.sources import open_source

    cfg = _config(config, dataset, output, None, set_)
    source = open_source(cfg.dataset, cfg.source.options, str(config or "config"))
    with _labelled(cfg, "export") as store:
        results = export_datasets(cfg, source, store.records())
    for x in results:
        console.print(
            f"{x.name}: {x.path} ({x.episodes} episodes, {x.frames} frames, {x.size_ratio:.1%} of source size)"
        )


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
    from tread_local.sources import open_source

    cfg = _config(config, dataset, output, None, set_)
    source = open_source(cfg.dataset, cfg.source.options, str(config or "config"))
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
    mixture = result.mixture
    weights = ", ".join(f"{k} {v:.4f}" for k, v in mixture.weights.items())
    _say(f"mixture: {result.mixture_file} (ratio {mixture.ratio} of frames; weights {weights})")
    if not (cfg.output_dir / with_ / "meta" / "info.json").is_file():
        _say(f"note: {cfg.output_dir / with_} is not written yet; run `tread export` for the weights' datasets")
    if (m := mixture.materialised) is not None:
        _say(
            f"dataset: {m.path} ({m.episodes} episodes, {m.frames} frames; effective ratio "
            f"{m.effective_ratio} vs requested {m.requested_ratio}, share error {m.share_error:.4f} <= bound "
            f"{m.share_error_bound:.4f})"
        )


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
    m, run = result.mixture, result.mixture.remix
    weights = ", ".join(f"{k} {v:.4f}" for k, v in m.weights.items())
    initial = ", ".join(f"{k} {v:.4f}" for k, v in run.initial_weights.items())
    seconds = ", ".join(f"{k} {v:.1f} s" for k, v in run.seconds.items())
    _say(f"Re-Mix weights: {weights} (initial {initial}; {run.reference_steps} + {run.proxy_steps} steps; {seconds})")
    _say(f"mixture: {result.mixture_dir / 'mixture.json'}; trajectory: {run.trajectory}")
    if m.materialised is not None:
        _say(
            f"dataset: {m.materialised.path} ({m.materialised.episodes} episodes, {m.materialised.frames} frames; "
            f"share error {m.materialised.share_error:.4f} <= bound {m.materialised.share_error_bound:.4f}); "
            f"train on it: tread hooks lerobot --mixture {result.mixture_dir}"
        )


@app.command("eval")
@_user_errors
def eval_cmd(
    config: ConfigOpt = None,
    dataset: DatasetOpt = None,
    output: OutputOpt = None,
    set_: SetOpt = None,
    ground_truth: GroundTruthOpt = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Where to write the record (default: <output>/eval.json).")
    ] = None,
    paraphrases: ParaphrasesOpt = True,
) -> None:
    """Measure a run's labels against ground truth, beside uniform and kinematic baselines (no VLM calls)."""
    from tread_local.eval.run import run_eval
    from tread_local.eval.tables import (
        paraphrase_table,
        repairs_table,
        segmentation_table,
        summary_lines,
    )
    from tread_local.sources import open_source

    cfg = _config(config, dataset, output, None, set_)
    source = open_source(cfg.dataset, cfg.source.options, str(config or "config"))
    record, path = run_eval(cfg, source, ground_truth, json_out, paraphrases=paraphrases)
    out = Console()
    out.print(segmentation_table(record))
    for line in summary_lines(record):
        out.print(line, highlight=False, soft_wrap=True)
    out.print(repairs_table(record))
    if (table := paraphrase_table(record)) is not None:
        out.print(table)
    _say(f"eval: {path}")


@app.command("report")
@_user_errors
def report_cmd(
    config: ConfigOpt = None,
    dataset: DatasetOpt = None,
    output: OutputOpt = None,
    set_: SetOpt = None,
    report_dir: Annotated[
        Path | None, typer.Option("--report-dir", "-r", help="Report folder (default: <output>/report).")
    ] = None,
    ground_truth: GroundTruthOpt = None,
    paraphrases: ParaphrasesOpt = True,
    previews: Annotated[
        bool, typer.Option("--previews/--no-previews", help="Write an mp4 preview of every segment.")
    ] = True,
) -> None:
    """Write a static HTML report of a run: film strips, timelines, paraphrases, repairs, failures, eval metrics (no VLM calls)."""  # noqa: E501 - typer help text: a line break would show in --help
    from tread_local.report.build import report_run
    from tread_local.report.media import MediaSettings
    from tread_local.sources import open_source

    cfg = _config(config, dataset, output, None, set_)
    source = open_source(cfg.dataset, cfg.source.options, str(config or "config"))
    result = report_run(
        cfg, source, report_dir, ground_truth, paraphrases=paraphrases, media=MediaSettings(previews=previews)
    )
    for index, why in result.media_errors.items():
        _say(f"[yellow]warning:[/yellow] episode {index}: no pictures: {why}")
    _say(
        f"report: {result.index} ({result.episodes} episodes, {result.files} files, {result.bytes} bytes, "
        f"{result.seconds:.1f} s); open it in a browser from disk"
    )


@app.command("sample-data")
@_user_errors
def sample_data_cmd(
    root: Annotated[
        Path,
        typer.Argument(
            help="Folder to write the LeRobot v3.0 sample dataset into: new, empty, or sample data to replace."
        ),
    ],
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 8,
    seed: Annotated[int | None, typer.Option(help="Random seed (procedural data; default 0).")] = None,
    physics: Annotated[
        str | None,
        typer.Option(
            help="Simulate robosuite demos of this split instead (dev, val, heldout: its tasks and seed; "
            "needs scripts/setup.sh's .venv/robosuite)."
        ),
    ] = None,
    image_size: Annotated[int, typer.Option(help="Physics data: camera image size, pixels.")] = 128,
) -> None:
    """Generate a sample dataset with ground-truth segments: procedural, or physics-simulated (--physics)."""
    if physics is None:
        from tread_local.sample_data import generate_sample_dataset

        generate_sample_dataset(root, episodes=episodes, seed=seed or 0)
    else:
        from tread_local.physics_data import PhysicsError, generate_physics_dataset

        if seed is not None:
            raise PhysicsError(f"--seed {seed}: physics splits fix their seeds; choose one with --physics")
        generate_physics_dataset(root, split=physics, episodes=episodes, image_size=image_size)
    _say(f"sample dataset: {root}")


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
    title = f"{path}: {stats.entries} stored answers ({stats.resent} sent more than once), {path.stat().st_size} B"
    table = Table("run started", "hits", "misses")
    for started, hits, misses in stats.runs:
        table.add_row(started, str(hits), str(misses))
    out = Console()
    out.print(title, highlight=False, soft_wrap=True)  # a path stays one line, whatever the terminal's width
    out.print(table)


@convert_app.command("libero")
@_user_errors
def convert_libero_cmd(
    source: Annotated[Path, typer.Argument(help="A LIBERO / robomimic HDF5 demo file, or a folder of them.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the LeRobot v3.0 dataset.")],
    fps: Annotated[
        int | None, typer.Option(help="Frames per second (default: the files' control rate, 20 in LIBERO).")
    ] = None,
    unflip: Annotated[
        bool, typer.Option(help="Rotate LIBERO's upside-down images 180 degrees, as openvla and lerobot/libero.")
    ] = True,
) -> None:
    """Write LIBERO HDF5 demos as a LeRobot v3.0 dataset (two cameras, state, action; task = instruction)."""
    from tread_local.sources.copy import SOURCE_MAP_PATH
    from tread_local.sources.libero_hdf5 import convert_libero

    result = convert_libero(source, output, fps=fps, unflip=unflip)
    for _, error in result.skipped:
        _say(f"[red]skipped[/red] {error}")
    _say(
        f"LeRobot v3.0 dataset: {result.root} ({len(result.source_episodes)} episodes, {result.frames} frames, "
        f"{len(result.skipped)} skipped; which demo each episode is: {result.root / SOURCE_MAP_PATH})"
    )
    if result.skipped:
        raise typer.Exit(1)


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
        default = " (the default card)" if c.name == TINY_CARD else ""
        table = Table(title=f"{c.name}{default}", title_justify="left", show_header=False)
        table.add_column(no_wrap=True)
        table.add_column(overflow="fold")
        for name, value in card_rows(c):
            table.add_row(name, value)
        out.print(table)


def _print_budgets(cards: list[ModelCard]) -> None:
    from tread_local.budget import CONTEXT_MARGIN, BudgetCounter

    counter = BudgetCounter()
    sheets = BudgetCounter(RunConfig(dataset=Path("budget"), segment={"input": "sheets"}), counter.processor)
    out = Console()
    misfits = []
    for card in cards:
        table = Table(
            "episode",
            "decompose",
            "segment",
            "diversify",
            "free context",
            "fits",
            "segment, sheets",
            title=f"{card.name}: max_model_len {card.max_model_len:,}, max_tokens {card.sampling.max_tokens:,}",
            title_justify="left",
        )
        budgets = counter.measure(card)
        for shape in dict.fromkeys(b.shape for b in budgets):
            row = [b for b in budgets if b.shape == shape]
            free = min(b.context_left for b in row)
            fits = all(b.fits for b in row)
            misfits += [] if fits else [card.name]
            table.add_row(
                str(shape),
                *(
                    f"{b.prompt_tokens:,} + {b.answer_tokens:,}" + ("" if b.answer_fits else " [red](> max_tokens)[/]")
                    for b in row
                ),
                f"{free:,} ({free / card.max_model_len:.0%})",
                "yes" if fits else "[red]NO[/]",
                f"{sheets.prompt_tokens(card, shape, 'segment'):,}",
            )
        out.print(table)
    out.print(
        "Tokens of each stage's prompt + its longest answer. A card fits when every answer the schemas allow ends "
        f"within max_tokens and every prompt with its longest answer leaves {CONTEXT_MARGIN:.0%} of max_model_len "
        "free. Labels are the costliest the schema allows (80 tokens each); run settings are the defaults. "
        "'segment, sheets': stage 2's prompt tokens with segment.input: sheets (contact sheets instead of video)."
    )
    if misfits:
        _say(f"[red]does not fit:[/red] {', '.join(dict.fromkeys(misfits))}")
        raise typer.Exit(1)


@app.command("doctor")
def doctor_cmd() -> None:
    """What this machine can do: GPUs, the torch and vLLM builds, ffmpeg, TensorFlow, each card's
    weights and whether they fit the GPUs. Exit code 1 when no relabel run can work here."""
    from tread_local.doctor import run_checks

    rows = run_checks()
    table = Table("check", "state", "detail", title="tread doctor", title_justify="left")
    table.columns[0].no_wrap = True
    table.columns[2].overflow = "fold"
    colour = {"ok": "green", "missing": "yellow", "problem": "red", "info": "blue"}
    for r in rows:
        table.add_row(r.what, f"[{colour[r.state]}]{r.state}[/]", r.detail)
    Console().print(table)
    raise typer.Exit(1 if any(r.blocking for r in rows) else 0)


@model_app.command("build-tiny")
@_user_errors
def model_build_tiny(
    out_dir: Annotated[
        Path | None,
        typer.Argument(
            help="Folder for the checkpoint (default: the tiny card's weights path); empty, or a build to replace."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed of the weights.")] = 0,
) -> None:
    """Write a tiny random Qwen2.5-VL (real Qwen2 vocabulary and processors); nothing is downloaded."""
    from tread_local.tiny import build_tiny

    target = out_dir or Path(load_card("tiny-qwen2.5-vl").weights_path())
    console.print(f"tiny model: {build_tiny(target, seed=seed)}")


@app.command("stats")
@_user_errors
def stats_cmd(
    dataset: Annotated[
        Path, typer.Argument(help="A LeRobot v3.0 dataset folder (D, D_A, D_H or a materialised mixture).")
    ],
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Where to write (default: <dataset>/norm_stats.json).")
    ] = None,
) -> None:
    """Write openpi's norm_stats.json (state, actions: mean, std, q01, q99 per dimension) and print it."""
    from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
    from tread_local.formats.openpi_norm import openpi_features
    from tread_local.hooks.norm_stats import write_norm_stats

    path, stats = write_norm_stats(dataset, output)
    sources = ", ".join(
        f"{k} = {v}" for k, v in (openpi_features(LeRobotV3Dataset(dataset).numeric_keys) or {}).items()
    )
    table = Table("key", "dim", "mean", "std", "q01", "q99")
    for key, s in stats.items():
        for i in range(len(s.mean)):
            table.add_row(key, str(i), *(f"{float(getattr(s, n)[i]):.6g}" for n in ("mean", "std", "q01", "q99")))
    out = Console()
    out.print(f"{path} ({stats['state'].count} frames; {sources})", highlight=False, soft_wrap=True)
    out.print(table)


hooks_app = typer.Typer(help="Training commands for a materialised mixture.", no_args_is_help=True)
app.add_typer(hooks_app, name="hooks")

# The hooks' shared options. Their defaults are the settings models' (tread_local/hooks/settings.py).
TRAIN_DEFAULTS, OCTO_DEFAULTS = TrainSettings(), OctoSettings()
MixtureOpt = Annotated[
    Path,
    typer.Option("--mixture", "-m", help="A mixture folder written by `tread mix` (lerobot, openpi: materialised)."),
]
StepsOpt = Annotated[int, typer.Option(help="Training steps (the cosine decays over all of them).")]
BatchSizeOpt = Annotated[int, typer.Option(help="Batch size.")]
LrOpt = Annotated[float, typer.Option(help="Peak learning rate.")]
PolicyLrOpt = Annotated[
    float | None,
    typer.Option(
        "--lr", help="Peak learning rate (default: the policy's own: 2.5e-5 for pi0 and pi0_fast, 1e-4 for smolvla)."
    ),
]
WarmupStepsOpt = Annotated[int, typer.Option(help="Linear warm-up steps.")]
DecayLrOpt = Annotated[float, typer.Option(help="Learning rate at the end of the cosine decay.")]


@hooks_app.command("lerobot")
@_user_errors
def hooks_lerobot_cmd(
    mixture: MixtureOpt,
    policy: Annotated[str, typer.Option(help="pi0_fast, pi0 or smolvla (lerobot's --policy.type).")] = "pi0_fast",
    steps: StepsOpt = TRAIN_DEFAULTS.steps,
    batch_size: BatchSizeOpt = TRAIN_DEFAULTS.batch_size,
    lr: PolicyLrOpt = TRAIN_DEFAULTS.lr,
    warmup_steps: WarmupStepsOpt = TRAIN_DEFAULTS.warmup_steps,
    decay_lr: DecayLrOpt = TRAIN_DEFAULTS.decay_lr,
    save_freq: Annotated[int, typer.Option(help="Checkpoint every N steps.")] = TRAIN_DEFAULTS.save_freq,
    device: Annotated[str, typer.Option(help="--policy.device for lerobot.")] = TRAIN_DEFAULTS.device,
    output_dir: Annotated[
        Path | None, typer.Option(help="lerobot's --output_dir (default: <mixture>/../train/<name>_<policy>).")
    ] = None,
    pretrained_path: Annotated[
        str | None, typer.Option(help="Base weights: hub id or local folder (default: the policy's lerobot base).")
    ] = None,
) -> None:
    """Write <mixture>/train_<policy>.sh: the lerobot-train (lerobot 0.4.4) command for the mixture, and print it."""
    from tread_local.hooks.lerobot import write_train_script

    settings = TrainSettings(
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        decay_lr=decay_lr,
        save_freq=save_freq,
        device=device,
    )
    path, _ = write_train_script(mixture, policy, settings, output_dir, pretrained_path)
    print(path.read_text(), end="")
    _say(f"written: {path}")


@hooks_app.command("openpi")
@_user_errors
def hooks_openpi_cmd(
    mixture: MixtureOpt,
    policy: Annotated[
        str, typer.Option(help="pi0_fast or pi0 (openpi's pi0_fast_libero / pi0_libero settings).")
    ] = "pi0_fast",
    repo_id: Annotated[
        str | None, typer.Option(help="openpi's repo_id (default: tread/<mixture folder name>).")
    ] = None,
    config_name: Annotated[
        str | None, typer.Option(help="The TrainConfig name (default: <policy>_<mixture folder name>).")
    ] = None,
    video: Annotated[
        str,
        typer.Option(help="h264 (lossy, yuv420p CRF 18) or lossless (libx264rgb CRF 0: the source frames exactly)."),
    ] = "h264",
    image_key: Annotated[
        str | None, typer.Option(help="Camera feature for openpi's image (default: the non-wrist one).")
    ] = None,
    wrist_key: Annotated[
        str | None, typer.Option(help="Camera feature for openpi's wrist_image (default: the one named *wrist*).")
    ] = None,
    steps: StepsOpt = TRAIN_DEFAULTS.steps,
    batch_size: BatchSizeOpt = TRAIN_DEFAULTS.batch_size,
    lr: PolicyLrOpt = TRAIN_DEFAULTS.lr,
    warmup_steps: WarmupStepsOpt = TRAIN_DEFAULTS.warmup_steps,
    decay_lr: DecayLrOpt = TRAIN_DEFAULTS.decay_lr,
) -> None:
    """Write <mixture>/openpi/: the mixture as LeRobot v2.1, openpi norm stats and a TrainConfig block; print the steps."""  # noqa: E501 - typer help text: a line break would show in --help
    from tread_local.hooks.openpi import export_openpi

    settings = TrainSettings(steps=steps, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps, decay_lr=decay_lr)
    result = export_openpi(
        mixture,
        policy,
        repo_id=repo_id,
        config_name=config_name,
        video=video,
        image_key=image_key,
        wrist_key=wrist_key,
        settings=settings,
    )
    d = result.dataset
    print(result.instructions, end="")
    _say(
        f"written: {d.root} ({d.episodes} episodes, {d.frames} frames, {d.videos_encoded} videos encoded, "
        f"{d.videos_linked} hard-linked, {d.bytes} bytes, {d.seconds:.1f} s), {result.norm_stats}, {result.config_file}"
    )


@hooks_app.command("octo")
@_user_errors
def hooks_octo_cmd(
    mixture: MixtureOpt,
    steps: StepsOpt = OCTO_DEFAULTS.steps,
    batch_size: BatchSizeOpt = OCTO_DEFAULTS.batch_size,
    lr: LrOpt = OCTO_DEFAULTS.lr,
    warmup_steps: WarmupStepsOpt = OCTO_DEFAULTS.warmup_steps,
    pretrained: Annotated[str, typer.Option(help="Octo base weights.")] = OCTO_DEFAULTS.pretrained,
    val_fraction: Annotated[
        float, typer.Option(help="Share of the source episodes held out, with their sub-episodes, as the val split.")
    ] = OCTO_DEFAULTS.val_fraction,
    t5_tokenizer: Annotated[
        Path | None, typer.Option(help="t5-base spiece.model, tokenizer.json or folder, for exact token counts.")
    ] = None,
    image_format: Annotated[str, typer.Option(help="png (lossless: the decoded frames exactly) or jpeg.")] = "png",
    all_paraphrases: Annotated[
        bool,
        typer.Option(
            "--all-paraphrases",
            help="D_H with every paraphrase as a language key, Octo drawing one per trajectory (the paper's D_H, "
            "the default, holds each segment's chosen one).",
        ),
    ] = False,
) -> None:
    """Write <mixture>/rlds/ (D and D_A/D_H as RLDS), octo_finetune_config.py and octo_report.json; print how to run Octo."""  # noqa: E501 - typer help text: a line break would show in --help
    from tread_local.hooks.octo import OCTO_MAX_TOKENS, run_instructions, write_octo_hook

    settings = OctoSettings(
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        pretrained=pretrained,
        val_fraction=val_fraction,
    )
    result = write_octo_hook(
        mixture, settings, tokenizer=t5_tokenizer, image_format=image_format, all_paraphrases=all_paraphrases
    )
    report = result.report
    for w in result.too_long:
        where = f"episode {w.episode}" + (
            f" (source episode {w.source_episode}, segment {w.segment})" if w.segment is not None else ""
        )
        _say(
            f"[yellow]warning:[/yellow] {w.dataset} {where} {w.key}: {w.tokens} T5 tokens > Octo's "
            f"{OCTO_MAX_TOKENS} (cut when training): {w.text!r}"
        )
    print(run_instructions(result.mixdir))
    for d in report.datasets:
        _say(
            f"RLDS {d.domain}: {d.builder_dir} ({d.episodes} episodes, {d.steps} train steps, {d.val_episodes} "
            f"episode{'s' * (d.val_episodes != 1)} and {d.val_steps} steps held out as val, {d.bytes} "
            f"bytes, weight {d.weight:.4f}; language keys {', '.join(d.language_keys)})"
        )
    _say(
        f"written: {result.config_file}, {result.report_file} ({len(result.too_long)} instructions over "
        f"{OCTO_MAX_TOKENS} tokens by {report.token_counter}; export {report.export_seconds} s)"
    )


finetune_app = typer.Typer(help="LoRA fine-tuning of the VLM on labels.jsonl (peft).", no_args_is_help=True)
app.add_typer(finetune_app, name="finetune")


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
