"""`tread eval`, `tread report`, `tread sample-data`, `tread convert`, `tread stats`: data in, labels measured."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from tread_local.cli.common import (
    ConfigOpt,
    DatasetOpt,
    GroundTruthOpt,
    OutputOpt,
    ParaphrasesOpt,
    SetOpt,
    _config,
    _say,
    _user_errors,
    app,
    convert_app,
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
    from tread_local.sources import config_source

    cfg = _config(config, dataset, output, None, set_)
    source = config_source(cfg, str(config or "config"))
    result = run_eval(cfg, source, ground_truth, json_out, paraphrases=paraphrases)
    Console().print(result, crop=False)
    _say(f"eval: {result.path}")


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
    from tread_local.sources import config_source

    cfg = _config(config, dataset, output, None, set_)
    source = config_source(cfg, str(config or "config"))
    result = report_run(
        cfg, source, report_dir, ground_truth, paraphrases=paraphrases, media=MediaSettings(previews=previews)
    )
    _say(result)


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
    from tread_local.sources.libero_hdf5 import convert_libero

    result = convert_libero(source, output, fps=fps, unflip=unflip)
    _say(result)
    if result.skipped:
        raise typer.Exit(1)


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
    from tread_local.hooks.norm_stats import write_norm_stats

    Console().print(write_norm_stats(dataset, output), crop=False)
