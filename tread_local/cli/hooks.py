"""`tread hooks lerobot | openpi | octo`: what trains a policy on a materialised mixture."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tread_local.cli.common import (
    _say,
    _user_errors,
    hooks_app,
)
from tread_local.hooks.settings import OctoSettings, TrainSettings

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
        "--lr",
        help="Peak learning rate (default: the policy's own: 2.5e-5 for pi0, pi0_fast and pi05, 1e-4 for smolvla).",
    ),
]
WarmupStepsOpt = Annotated[int, typer.Option(help="Linear warm-up steps.")]
DecayLrOpt = Annotated[float, typer.Option(help="Learning rate at the end of the cosine decay.")]


@hooks_app.command("lerobot")
@_user_errors
def hooks_lerobot_cmd(
    mixture: MixtureOpt,
    policy: Annotated[str, typer.Option(help="pi0_fast, pi0, smolvla or pi05 (lerobot's --policy.type).")] = "pi0_fast",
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
    """Write <mixture>/train_<policy>.sh (lerobot-train) and eval_<policy>.sh (lerobot-eval on LIBERO); print both."""
    from tread_local.hooks.lerobot import write_eval_script, write_train_script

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
    evaluate = write_eval_script(mixture, policy, settings, output_dir)
    print(path.read_text(), end="")
    print(evaluate.read_text(), end="")
    _say(f"written: {path}, {evaluate}")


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
    print(result.instructions, end="")
    _say(result)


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
    from tread_local.hooks.octo import run_instructions, write_octo_hook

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
    for w in result.too_long:
        _say(w)
    print(run_instructions(result.mixdir))
    _say(result)
