"""`tread remix`: Re-Mix's domain weights for a mixture written by `tread mix`, by training two small policies.

1. **reference**: a BCPolicy (tread_local/remix/policy.py) trained on the initial mixture (batches drawn with its
   weights) for `train.reference_steps` steps, mean per-sample loss;
2. **proxy**: a fresh BCPolicy trained for `train.proxy_steps` steps on batches drawn the same way, updating the
   domain weights at every step and weighting its loss by them (tread_local/remix/update.py: the rule, step by
   step, and where it follows jhejna/remix);
3. the weights averaged over the proxy's steps become a new mixture (`<output>/mixture/mixture.json`, the initial
   mixture's datasets with the learned weights and a record of the run, `remix`), materialised as one LeRobot
   v3.0 dataset (as `tread mix` does) when the initial mixture was.

The output folder holds `config.yaml` (the resolved settings), `reference.pt` and `proxy.pt` (each phase's
checkpoint: weights, optimiser, schedule, sampler state and, for the proxy, the weights' trajectory; written
atomically every `train.save_every` steps and at the end of the phase), `trajectory.jsonl` and `mixture/`. A rerun
with the same settings continues where the checkpoints stop (a finished phase is not trained again); other
settings are refused.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tread_local.atomic import atomic_writer, write_atomic
from tread_local.config import load_settings
from tread_local.errors import ConfigError
from tread_local.export.mix import (
    MIXTURE_FILE,
    Mixture,
    MixtureDataset,
    RemixRun,
    replan,
    write_materialised,
)
from tread_local.hooks.settings import REMIX_SMOOTHING, REMIX_STEP_SIZE
from tread_local.remix.data import DataSettings, Encoder, MixtureData, load_mixture_data
from tread_local.remix.policy import BCPolicy, PolicySettings
from tread_local.remix.update import normalised, proxy_objective, running_mean, update_weights

CONFIG_FILE = "config.yaml"
TRAJECTORY_FILE = "trajectory.jsonl"
MIXTURE_DIR = "mixture"
PHASES = ("reference", "proxy")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class TrainSettings(_Section):
    reference_steps: int = Field(300, ge=1)
    proxy_steps: int = Field(300, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-3, gt=0)  # AdamW peak; linear warm-up then cosine to lr_end (upstream's optax schedule)
    lr_end: float = Field(1e-5, ge=0)
    warmup_steps: int = Field(20, ge=0)
    weight_decay: float = Field(1e-4, ge=0)  # optax.adamw's default
    clip_gradient: float | None = Field(1.0, gt=0)  # global norm; None: none
    device: Literal["cpu", "cuda"] = "cpu"
    threads: int | None = Field(None, ge=1)  # torch CPU threads
    save_every: int = Field(100, ge=1)  # checkpoint every N steps of a phase (and at its end)
    seed: int = 0  # both policies' init (the proxy's: seed + 1) and the batches (a generator per phase)


class RemixSettings(_Section):
    step_size: float = Field(REMIX_STEP_SIZE, gt=0)
    smoothing: float = Field(REMIX_SMOOTHING, ge=0, le=1)


class OutputSettings(_Section):
    video_mode: Literal["hardlink", "symlink", "copy"] = "hardlink"  # the materialised mixture's mp4 files


class RemixConfig(_Section):
    data: DataSettings = DataSettings()
    policy: PolicySettings = PolicySettings()
    train: TrainSettings = TrainSettings()
    remix: RemixSettings = RemixSettings()
    output: OutputSettings = OutputSettings()


def load_remix_config(path: Path | None, overrides: dict[str, Any] | None = None) -> RemixConfig:
    return load_settings(RemixConfig, path, overrides, "remix config")


def default_output(mixture_dir: Path) -> Path:
    return mixture_dir.parent / f"remix_{mixture_dir.name}"


@dataclass(frozen=True)
class RemixResult:
    output: Path
    mixture_dir: Path  # <output>/mixture
    mixture: Mixture
    trajectory: list[dict[str, Any]]

    def __rich__(self) -> str:
        """What `tread remix` prints: console markup, one line each (print it with soft_wrap=True)."""
        m, run = self.mixture, self.mixture.remix
        weights = ", ".join(f"{k} {v:.4f}" for k, v in m.weights.items())
        initial = ", ".join(f"{k} {v:.4f}" for k, v in run.initial_weights.items())
        seconds = ", ".join(f"{k} {v:.1f} s" for k, v in run.seconds.items())
        lines = [
            f"Re-Mix weights: {weights} (initial {initial}; {run.reference_steps} + {run.proxy_steps} steps; "
            f"{seconds})",
            f"mixture: {self.mixture_dir / 'mixture.json'}; trajectory: {run.trajectory}",
        ]
        if m.materialised is not None:
            lines.append(
                f"dataset: {m.materialised.path} ({m.materialised.episodes} episodes, {m.materialised.frames} frames; "
                f"share error {m.materialised.share_error:.4f} <= bound {m.materialised.share_error_bound:.4f}); "
                f"train on it: tread hooks lerobot --mixture {self.mixture_dir}"
            )
        return "\n".join(lines)


def _lr(step: int, s: TrainSettings, total: int) -> float:
    if step < s.warmup_steps:
        return s.lr * (step + 1) / s.warmup_steps
    progress = (step - s.warmup_steps) / max(1, total - s.warmup_steps)
    return s.lr_end + (s.lr - s.lr_end) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


class _Phase:
    """One policy's training state: model, optimiser, batch generator, step; saved and restored as one file."""

    def __init__(self, name: str, cfg: RemixConfig, data: MixtureData, path: Path, device: str) -> None:
        self.name, self.path, self.cfg = name, path, cfg
        torch.manual_seed(cfg.train.seed + PHASES.index(name))
        self.model = BCPolicy(cfg.policy, data.state_dim, data.action_dim).to(device)
        self.optimiser = torch.optim.AdamW(
            self.model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay
        )
        self.generator = torch.Generator().manual_seed(cfg.train.seed + 100 * (1 + PHASES.index(name)))
        self.step, self.seconds, self.extra = 0, 0.0, {}
        if path.is_file():
            state = torch.load(path, map_location=device, weights_only=False)
            self.model.load_state_dict(state["model"])
            self.optimiser.load_state_dict(state["optimiser"])
            self.generator.set_state(state["generator"])
            self.step, self.seconds, self.extra = state["step"], state["seconds"], state["extra"]

    def save(self) -> None:
        state = {
            "model": self.model.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "seconds": self.seconds,
            "extra": self.extra,
        }
        with atomic_writer(self.path, "wb") as f:
            torch.save(state, f)

    def optimise(self, loss: torch.Tensor, total: int) -> None:
        for group in self.optimiser.param_groups:
            group["lr"] = _lr(self.step, self.cfg.train, total)
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.train.clip_gradient is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.clip_gradient)
        self.optimiser.step()


def _check_output(output: Path, cfg: RemixConfig, mixture_file: Path) -> None:
    """A new output folder, or one holding a run of the same settings and mixture (then it is continued)."""
    saved = {"mixture": str(mixture_file.absolute()), **cfg.model_dump(mode="json")}
    path = output / CONFIG_FILE
    if path.is_file():
        before = yaml.safe_load(path.read_text())
        if before != saved:
            raise ConfigError(
                f"{path}: this folder holds a Re-Mix run of other settings or another mixture; give another --output"
            )
    elif output.exists() and any(p.suffix == ".pt" for p in output.iterdir()):
        raise ConfigError(f"{output}: holds checkpoints but no {CONFIG_FILE}; give another --output")
    else:
        write_atomic(path, yaml.safe_dump(saved, sort_keys=False))


def _progress(console: Console | None) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console or Console(stderr=True),
        transient=False,
        disable=console is None,
    )


def run_remix(
    mixture_dir: Path,
    cfg: RemixConfig,
    output: Path,
    *,
    materialise: bool | None = None,
    encoder: Encoder | None = None,
    console: Console | None = None,
    on_step: Callable[[str, int], None] = lambda phase, step: None,
) -> RemixResult:
    """Train (or continue) the reference and the proxy and write `<output>/mixture/`; see the module doc.

    `materialise`: None as the initial mixture (a dataset if it has one). `encoder`: the instruction embedding
    (default all-MiniLM-L6-v2, tread_local.eval.paraphrase.minilm_encoder). `on_step(phase, step)` after each step."""
    mixture_file = Path(mixture_dir) / MIXTURE_FILE
    initial = Mixture.load(mixture_file)
    materialise = initial.materialised is not None if materialise is None else materialise
    if materialise:
        replan(initial, initial.weights)  # a mixture that cannot be materialised: an error before any training
    device = cfg.train.device
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("field 'train.device' is cuda but no CUDA device is available; use train.device=cpu")
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    _check_output(output, cfg, mixture_file)
    if encoder is None:
        from tread_local.eval.paraphrase import minilm_encoder

        encoder = minilm_encoder()

    names = [d.name for d in initial.datasets]
    alpha0 = normalised(torch.tensor([initial.weights[n] for n in names], dtype=torch.float64))
    with _progress(console) as progress:
        started = time.perf_counter()
        task = progress.add_task("data", total=sum(d.episodes for d in initial.datasets), info="decoding frames")
        data = load_mixture_data(initial, mixture_file, cfg.data, encoder, lambda n: progress.advance(task, n))
        data_seconds = time.perf_counter() - started
        progress.update(
            task, info=f"{sum(len(d.actions) for d in data.domains)} frames, {len(data.texts)} instructions"
        )
        data = _to(data, device)
        sampling = alpha0.float().to(device)

        reference = _Phase("reference", cfg, data, output / "reference.pt", device)
        total = cfg.train.reference_steps
        task = progress.add_task("reference", total=total, completed=reference.step, info="")
        while reference.step < total:
            began = time.perf_counter()
            batch = _batch(data, sampling, cfg.train.batch_size, reference.generator, device)
            loss = reference.model.losses(batch).mean()
            reference.optimise(loss, total)
            reference.step += 1
            reference.seconds += time.perf_counter() - began
            progress.update(task, advance=1, info=f"loss {float(loss.detach()):.3f}")
            if reference.step % cfg.train.save_every == 0 or reference.step == total:
                reference.save()
            on_step("reference", reference.step)
        reference.model.eval()
        for p in reference.model.parameters():
            p.requires_grad_(False)

        proxy = _Phase("proxy", cfg, data, output / "proxy.pt", device)
        state = proxy.extra or {"alpha": alpha0.tolist(), "average": alpha0.tolist(), "trajectory": []}
        alpha, average = (
            torch.tensor(state["alpha"], dtype=torch.float64),
            torch.tensor(state["average"], dtype=torch.float64),
        )
        trajectory: list[dict[str, Any]] = state["trajectory"]
        total = cfg.train.proxy_steps
        task = progress.add_task("proxy", total=total, completed=proxy.step, info="")
        while proxy.step < total:
            began = time.perf_counter()
            batch = _batch(data, sampling, cfg.train.batch_size, proxy.generator, device)
            domains = batch["domain"]
            proxy_losses = proxy.model.losses(batch)
            with torch.no_grad():
                reference_losses = reference.model.losses(batch)
            alpha, excess = update_weights(
                alpha.to(device),
                alpha0.to(device),
                proxy_losses.double(),
                reference_losses.double(),
                domains,
                cfg.remix.step_size,
                cfg.remix.smoothing,
            )
            alpha, excess = alpha.cpu(), excess.cpu()
            proxy.optimise(proxy_objective(proxy_losses, reference_losses, domains, alpha.to(device).float()), total)
            average = running_mean(average, alpha, proxy.step)
            proxy.step += 1
            proxy.seconds += time.perf_counter() - began
            trajectory.append(
                {
                    "step": proxy.step,
                    "alpha": dict(zip(names, alpha.tolist(), strict=True)),
                    "excess": dict(zip(names, excess.tolist(), strict=True)),
                }
            )
            proxy.extra = {"alpha": alpha.tolist(), "average": average.tolist(), "trajectory": trajectory}
            progress.update(
                task, advance=1, info=" ".join(f"{n} {a:.3f}" for n, a in zip(names, alpha.tolist(), strict=True))
            )
            if proxy.step % cfg.train.save_every == 0 or proxy.step == total:
                proxy.save()
            on_step("proxy", proxy.step)

    write_atomic(output / TRAJECTORY_FILE, "".join(json.dumps(t) + "\n" for t in trajectory))
    weights = dict(zip(names, average.tolist(), strict=True))
    folder = output / MIXTURE_DIR
    run = RemixRun(
        initial_mixture=mixture_file.absolute(),
        config=(output / CONFIG_FILE).absolute(),
        reference_steps=cfg.train.reference_steps,
        proxy_steps=cfg.train.proxy_steps,
        batch_size=cfg.train.batch_size,
        step_size=cfg.remix.step_size,
        smoothing=cfg.remix.smoothing,
        initial_weights=dict(zip(names, alpha0.tolist(), strict=True)),
        final_weights=trajectory[-1]["alpha"],
        weight_range={
            n: (min(t["alpha"][n] for t in trajectory), max(t["alpha"][n] for t in trajectory)) for n in names
        },
        trajectory=(output / TRAJECTORY_FILE).absolute(),
        seconds={
            "data": round(data_seconds, 3),
            "reference": round(reference.seconds, 3),
            "proxy": round(proxy.seconds, 3),
        },
    )
    mixture = Mixture(
        variant=initial.variant,
        ratio=initial.ratio,
        weights=weights,
        datasets=[
            MixtureDataset(**{**d.model_dump(), "weight": weights[d.name], "frame_weight": weights[d.name] / d.frames})
            for d in initial.datasets
        ],
        remix=run,
        materialised=None,
    )
    if materialise:
        root, plan = replan(initial, weights)
        mixture.materialised = write_materialised(root, folder, plan, cfg.output.video_mode)
    mixture.write(folder / MIXTURE_FILE)
    return RemixResult(output, folder, mixture, trajectory)


def _to(data: MixtureData, device: str) -> MixtureData:
    if device == "cpu":
        return data
    for d in data.domains:
        d.images, d.states, d.actions = d.images.to(device), d.states.to(device), d.actions.to(device)
    data.embeddings = data.embeddings.to(device)
    return data


def _batch(data: MixtureData, weights: torch.Tensor, size: int, generator: torch.Generator, device: str):
    return {k: v.to(device) for k, v in data.batch(weights.cpu(), size, generator).items()}
