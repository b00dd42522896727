"""LoRA fine-tuning (peft) of the card's Qwen2.5-VL on examples from a labels.jsonl (or, with
train.method full, of all its language-model weights).

Settings come from one YAML file (finetune/*.yaml) validated by `FinetuneConfig`. Every input is
checked and every example built and tokenised before the model is loaded, so bad input fails in
seconds. The output folder holds the final adapter (`adapter/`), checkpoints (`checkpoint-<step>/`),
`metrics.jsonl` (one line per optimiser step and per evaluation) and the resolved config.
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field

from tread_local.atomic import dump_json
from tread_local.cards import CardError, ModelCard, load_card, weights_error
from tread_local.config import RunConfig, load_config, load_settings
from tread_local.errors import ConfigError, MissingInput
from tread_local.finetune.data import (
    IGNORE,
    Encoded,
    Example,
    ExampleSet,
    FinetuneDataError,
    captions_examples,
    collate,
    encode,
    labels_examples,
    split_episodes,
)
from tread_local.labels import STAGES, Stage

ADAPTER_DIR = "adapter"  # the final adapter inside the output folder
MODEL_DIR = "model"  # train.method full: the final checkpoint inside the output folder (load it as a card's weights)
METRICS_FILE = "metrics.jsonl"
INFO_FILE = "tread_adapter.json"  # beside adapter_config.json: which card and examples it was trained for
STATE_FILE = "training_state.pt"  # optimiser, schedule and random state, for --resume
CONFIG_FILE = "finetune.yaml"  # the run's resolved settings, in its output folder
TRAINABLE_MODEL_TYPE = "qwen2_5_vl"  # config.json model_type of the weights this trains (Qwen2.5-VL)

# The language model's linear layers. Names are matched under model.language_model only, unless
# lora.train_vision is set: the vision tower's MLP uses the same names (gate/up/down_proj).
TEXT_MODULES = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
VISION_MODULES = ["qkv", "proj"]  # Qwen2.5-VL vision blocks' attention (their MLP: TEXT_MODULES' names)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModelSettings(_Section):
    card: str = "tiny-qwen2.5-vl"  # a name in model_cards/ or a path to a card YAML: base weights, pixels, video fps
    weights: str | None = None  # overrides the card's weights


class DataSettings(_Section):
    labels: Path | None = None  # a labels.jsonl (`--labels` overrides)
    # A captions JSONL (`--captions` overrides): one {"media", "frames", "text"} per line
    # (tread_local/finetune/data.py, CaptionLine). labels, captions or both; eval_fraction of its
    # lines is held out (whole lines) like episodes.
    captions: Path | None = None
    # The run's config YAML: its stage settings (few-shot set, k, max_subtasks, time grid, camera)
    # and dataset render the examples. Default: the defaults, with `dataset` below.
    run_config: Path | None = None
    dataset: Path | None = (
        None  # the labels' source dataset; default: the run config's, else "<x>" for "<x>.tread/labels.jsonl"
    )
    stages: list[Stage] = Field(default_factory=lambda: list(STAGES))  # which stages' examples to train on
    eval_fraction: float = Field(
        0.1, ge=0.0, lt=1.0
    )  # of the done episodes (and caption lines), held out whole for eval loss


class LoraSettings(_Section):
    r: int = Field(16, ge=1)  # rank
    alpha: float = Field(32.0, gt=0.0)  # scaling = alpha / r
    dropout: float = Field(0.05, ge=0.0, lt=1.0)
    target_modules: list[str] = Field(default_factory=lambda: list(TEXT_MODULES))  # linear layer names (last name part)
    train_vision: bool = False  # also put adapters on the vision tower (the same names, plus qkv/proj if listed)


class TrainSettings(_Section):
    # lora: adapters (the lora section). full: every language-model weight (the tied embedding too),
    # the vision tower frozen; for a random base (the tiny model) that LoRA cannot reach. Writes a
    # whole checkpoint (model/) instead of an adapter.
    method: Literal["lora", "full"] = "lora"
    steps: int = Field(100, ge=1)  # optimiser steps
    batch_size: int = Field(1, ge=1)  # examples per micro-batch
    grad_accum: int = Field(8, ge=1)  # micro-batches per optimiser step
    lr: float = Field(1e-4, gt=0.0)
    warmup_steps: int = Field(0, ge=0)  # linear warm-up, then constant (schedule: constant) or cosine to 0
    schedule: Literal["constant", "cosine"] = "cosine"
    weight_decay: float = Field(0.0, ge=0.0)
    max_grad_norm: float | None = Field(1.0, gt=0.0)  # None: no clipping
    dtype: Literal["float32", "bfloat16", "float16", "card"] = (
        "bfloat16"  # weights' dtype while training; card: the card's
    )
    # cuda: this process's GPU, or one per process under `accelerate launch` (data parallel: each
    # optimiser step takes grad_accum micro-batches per process). cpu: the smoke path.
    device: Literal["cuda", "cpu"] = "cuda"
    threads: int | None = Field(None, ge=1)  # torch CPU threads (None: torch's default)
    eval_every: int = Field(50, ge=1)  # steps between evaluations (also at step 0 and at the end)
    save_every: int | None = Field(None, ge=1)  # steps between checkpoints (None: only the final adapter)
    seed: int = 0  # adapter init, example order, eval split


class FinetuneConfig(_Section):
    model: ModelSettings = ModelSettings()
    data: DataSettings = DataSettings()
    lora: LoraSettings = LoraSettings()
    train: TrainSettings = TrainSettings()
    output_dir: Path | None = None  # default: <labels folder>/finetune/<config file name>


def load_finetune_config(path: Path | None, overrides: dict[str, Any] | None = None) -> FinetuneConfig:
    """A finetune YAML (relative paths in it resolve against its folder) with dotted overrides."""
    return load_settings(FinetuneConfig, path, overrides, "finetune config")


def training_card(cfg: FinetuneConfig) -> ModelCard:
    card = load_card(cfg.model.card)
    card = card.model_copy(update={"weights": cfg.model.weights}) if cfg.model.weights else card
    if card.adapter is not None:
        raise CardError(
            f"card {card.name!r} already names an adapter ({card.adapter}); train on a card without one (or a merged "
            "checkpoint)"
        )
    model_type = _model_type(card)
    if model_type != TRAINABLE_MODEL_TYPE:
        raise CardError(
            f"card {card.name!r}: weights at {card.weights_path()} are a {model_type} model; tread finetune trains "
            f"Qwen2.5-VL (config.json model_type {TRAINABLE_MODEL_TYPE!r}, Qwen2_5_VLForConditionalGeneration)"
        )
    return card


def _model_type(card: ModelCard) -> str:
    """The model_type of the card's weights (their config.json; no weights are read)."""
    from transformers import PretrainedConfig

    try:
        config, _ = PretrainedConfig.get_config_dict(card.weights_path(), revision=card.revision, local_files_only=True)
    except (OSError, ValueError) as e:
        raise CardError(weights_error(card, e)) from e
    return str(config.get("model_type", "unknown (no model_type in config.json)"))


def run_config(cfg: FinetuneConfig, labels: Path) -> RunConfig:
    """The relabel run's settings that render the examples (stage settings, camera, dataset)."""
    overrides: dict[str, Any] = {"dataset": str(cfg.data.dataset)} if cfg.data.dataset else {}
    if cfg.data.run_config is None and not overrides:
        if labels.parent.suffix != ".tread":
            raise ConfigError(
                f"{labels}: cannot tell its source dataset; set data.dataset (or data.run_config) in the finetune "
                "config"
            )
        overrides["dataset"] = str(labels.parent.with_suffix(""))
    return load_config(cfg.data.run_config, overrides)


@dataclass(frozen=True)
class PreparedData:
    card: ModelCard
    examples: ExampleSet
    train: list[Encoded]
    eval: list[Encoded]
    processor: Any


def data_file(cfg: FinetuneConfig, labels: Path | None) -> Path:
    """The labels file, else the captions file (the default output folder is beside it)."""
    path = labels or cfg.data.captions
    if path is None:
        raise ConfigError(
            "no training data: give --labels or --captions (or set data.labels / data.captions in the finetune config)"
        )
    return path


def prepare(cfg: FinetuneConfig, labels: Path | None) -> PreparedData:
    """Every check and every example, tokenised; no model weights are loaded. The eval split holds
    out whole done episodes of the labels and, separately, whole lines of the captions."""
    from transformers import AutoProcessor

    data_file(cfg, labels)
    card = training_card(cfg)
    splits: list[tuple[ExampleSet, list[Example], list[Example]]] = []
    if labels is not None:
        labelled = labels_examples(labels, run_config(cfg, labels), card, cfg.data.stages)
        splits.append((labelled, *_split(labelled.examples, labelled.episodes, cfg, "done episode")))
    if cfg.data.captions is not None:
        captioned = captions_examples(cfg.data.captions, card)
        splits.append(
            (captioned, *_split(captioned.examples, [e.episode for e in captioned.examples], cfg, "caption line"))
        )
    try:
        processor = AutoProcessor.from_pretrained(card.weights_path(), revision=card.revision, local_files_only=True)
    except (OSError, ValueError) as e:
        raise CardError(weights_error(card, e)) from e
    train = [encode(e, processor, card) for _, part, _ in splits for e in part]
    held_out = [encode(e, processor, card) for _, _, part in splits for e in part]
    if not train:
        raise FinetuneDataError(
            f"{data_file(cfg, labels)}: no training examples left after holding out {len(held_out)} for eval"
        )
    sets = [s for s, _, _ in splits]
    examples = ExampleSet(
        [e for s in sets for e in s.examples],
        [w for s in sets for w in s.skipped],
        [i for s in sets for i in s.episodes],
    )
    return PreparedData(card, examples, train, held_out, processor)


def _split(
    examples: list[Example], units: list[int], cfg: FinetuneConfig, what: str
) -> tuple[list[Example], list[Example]]:
    """(train, eval) examples: `units` (episodes or caption lines) split by `split_episodes`."""
    train_units, eval_units = split_episodes(units, cfg.data.eval_fraction, cfg.train.seed, what)
    return [e for e in examples if e.episode in train_units], [e for e in examples if e.episode in eval_units]


def load_model(card: ModelCard, dtype: str, device: str) -> Any:
    from transformers import Qwen2_5_VLForConditionalGeneration

    try:
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            card.weights_path(),
            revision=card.revision,
            dtype=getattr(torch, card.dtype if dtype == "card" else dtype),
            local_files_only=True,
        )
    except (OSError, ValueError) as e:
        raise CardError(weights_error(card, e)) from e
    return model.to(device)


def target_pattern(lora: LoraSettings) -> str:
    """peft's target_modules as one regex over full module names (the vision tower excluded unless asked)."""
    names = "|".join(sorted(set(lora.target_modules)))
    where = r"model\.(language_model|visual)" if lora.train_vision else r"model\.language_model"
    return rf"^{where}\..*\.({names})$"


def with_lora(model: Any, lora: LoraSettings, seed: int) -> Any:
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)  # LoRA's A matrices start random; B starts at 0, so step 0 is the base model
    config = LoraConfig(
        r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=target_pattern(lora), bias="none"
    )
    try:
        return get_peft_model(model, config)
    except ValueError as e:  # no module matched
        raise ConfigError(f"field 'lora.target_modules' {lora.target_modules}: {e}") from None


def language_model_only(model: Any) -> Any:
    """train.method full: the language model's weights (and the output layer) trainable, the vision tower frozen."""
    model.requires_grad_(False)
    model.model.language_model.requires_grad_(True)
    model.lm_head.requires_grad_(True)  # tied to the embedding in the tiny model; its own weight otherwise
    return model


def batch_loss(model: Any, batch: dict[str, torch.Tensor], device: str) -> tuple[torch.Tensor, int]:
    """Mean cross-entropy over the batch's answer tokens, and how many there are.

    Logits are computed only where some row predicts an answer token (`logits_to_keep`): the
    prompt, most of a stage-2 sequence, would otherwise cost a vocabulary-wide row per token."""
    batch = {k: v.to(device) for k, v in batch.items()}
    target = batch.pop("labels")[:, 1:]  # position k predicts token k + 1
    keep = (target != IGNORE).any(dim=0).nonzero().squeeze(1)
    logits = model(**batch, logits_to_keep=keep).logits
    target = target[:, keep]
    loss = torch.nn.functional.cross_entropy(logits.float().flatten(0, 1), target.flatten(), ignore_index=IGNORE)
    return loss, int((target != IGNORE).sum())


def evaluate(
    model: Any, data: Sequence[Encoded], batch_size: int, pad_token_id: int, device: Any, accelerator: Any = None
) -> float:
    """Token-weighted mean loss over `data` (dropout off); under `accelerator`, each process
    scores its share of the batches and the sums are added up."""
    rank, world = (0, 1) if accelerator is None else (accelerator.process_index, accelerator.num_processes)
    was_training = model.training
    model.eval()
    total, tokens = 0.0, 0
    with torch.no_grad():
        for i in range(rank * batch_size, len(data), world * batch_size):
            loss, n = batch_loss(model, collate(data[i : i + batch_size], pad_token_id), device)
            total, tokens = total + float(loss) * n, tokens + n
    model.train(was_training)
    if accelerator is not None:
        total, tokens = accelerator.reduce(
            torch.tensor([total, float(tokens)], device=device), reduction="sum"
        ).tolist()
    return total / max(tokens, 1)


def _batches(data: Sequence[Encoded], size: int, rng: random.Random) -> Iterator[list[Encoded]]:
    """Endless micro-batches: a fresh shuffle each pass; at most len(data) examples per batch."""
    while True:
        order = list(data)
        rng.shuffle(order)
        for i in range(0, len(order), size):
            yield order[i : i + size]


def _lr_factor(step: int, settings: TrainSettings) -> float:
    if step < settings.warmup_steps:
        return (step + 1) / settings.warmup_steps
    if settings.schedule == "constant":
        return 1.0
    progress = (step - settings.warmup_steps) / max(1, settings.steps - settings.warmup_steps)
    return 0.5 * (1 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class TrainResult:
    output_dir: Path
    adapter: Path  # the final adapter; with train.method full, the final checkpoint (model/)
    train_examples: int
    eval_examples: int
    skipped: list[tuple[str, str]]
    metrics: list[dict[str, Any]]
    model: Any  # the trained peft model, in eval mode
    main_process: bool = True  # False in the other processes of `accelerate launch` (the main one wrote everything)


def default_output(cfg: FinetuneConfig, labels: Path, name: str) -> Path:
    return cfg.output_dir or labels.parent / "finetune" / name


def train(
    cfg: FinetuneConfig,
    labels: Path | None,
    output_dir: Path,
    log: Callable[[str], None] = lambda _: None,
    resume: bool = False,
) -> TrainResult:
    """Train a LoRA adapter and write it, its checkpoints and metrics into `output_dir`.

    `resume`: continue from the folder's latest saved state (a checkpoint or the final adapter:
    weights, optimiser, schedule, random state, position in the example order), with the same
    settings except, possibly, more `train.steps`. A folder holding a run is refused otherwise."""
    from accelerate import Accelerator

    settings = cfg.train
    if settings.threads is not None:
        torch.set_num_threads(settings.threads)
    if settings.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "field 'train.device' is cuda but no CUDA device is available; use train.device=cpu for the smoke path"
        )
    accelerator = Accelerator(cpu=settings.device == "cpu")  # one process, or one of `accelerate launch`'s
    main, world, device = accelerator.is_main_process, accelerator.num_processes, accelerator.device
    if not main:

        def log(_: str) -> None:  # the main process speaks and writes for all
            return None

    saved = _latest_state(output_dir, cfg) if resume else None
    if not resume and (output_dir / METRICS_FILE).exists():
        raise ConfigError(
            f"{output_dir}: already holds a training run; continue it with --resume, or choose another --output"
        )
    data = prepare(cfg, labels)
    log(
        f"examples: {len(data.train)} train, {len(data.eval)} eval, {len(data.examples.skipped)} skipped "
        f"(from {len(data.examples.episodes)} done episodes)"
    )
    metrics_path = output_dir / METRICS_FILE
    first = 1 if saved is None else saved[1] + 1
    metrics = [] if saved is None else [m for m in _read_metrics(metrics_path) if m["step"] < first]
    if main:
        output_dir.mkdir(parents=True, exist_ok=True)
        (output_dir / CONFIG_FILE).write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
        metrics_path.write_text(
            "".join(json.dumps(m) + "\n" for m in metrics)
        )  # what came after the saved state is redone

    def record(entry: dict[str, Any]) -> None:
        metrics.append(entry)
        if main:
            with metrics_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")

    pad = data.processor.tokenizer.pad_token_id
    base = load_model(data.card, settings.dtype, device)
    model = with_lora(base, cfg.lora, settings.seed) if settings.method == "lora" else language_model_only(base)
    model.train()
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(trainable, lr=settings.lr, weight_decay=settings.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda step: _lr_factor(step, settings)
    )  # stepped here, once per step
    # Every process draws the same micro-batch stream; process r takes every world-th of each
    # step's grad_accum * world micro-batches, so N processes train as one with N times grad_accum.
    batches = _batches(data.train, settings.batch_size, random.Random(settings.seed))
    if saved is not None:
        _restore(saved[0], model, optimiser, schedule, device, settings.method, world)
        for _ in range(saved[1] * settings.grad_accum * world):  # the same example order as an uninterrupted run
            next(batches)
        log(f"resumed from {saved[0]} (step {saved[1]})")
    log(
        f"trainable parameters: {sum(p.numel() for p in trainable)} of {sum(p.numel() for p in model.parameters())}"
        + (f"; {world} processes" if world > 1 else "")
    )
    model, optimiser = accelerator.prepare(model, optimiser)  # data parallel under accelerate launch; as is otherwise
    if data.eval and saved is None:
        record({"step": 0, "eval_loss": evaluate(model, data.eval, settings.batch_size, pad, device, accelerator)})
        log(f"step 0: eval loss {metrics[-1]['eval_loss']:.4f}")
    for step in range(first, settings.steps + 1):
        started = time.perf_counter()
        mine = [next(batches) for _ in range(settings.grad_accum * world)][accelerator.process_index :: world]
        sums = torch.zeros(2, device=device)  # this process's micro-batch losses and answer tokens
        for k, batch in enumerate(mine):
            with (
                contextlib.nullcontext() if k == len(mine) - 1 else accelerator.no_sync(model)
            ):  # gradients meet once per step
                loss, n = batch_loss(model, collate(batch, pad), device)
                accelerator.backward(loss / settings.grad_accum)
            sums += torch.tensor([float(loss.detach()), n], device=device)
        loss_sum, tokens = accelerator.reduce(sums, reduction="sum").tolist()
        norm = accelerator.clip_grad_norm_(trainable, settings.max_grad_norm or float("inf"))
        lr = schedule.get_last_lr()[0]
        optimiser.step()
        schedule.step()
        optimiser.zero_grad(set_to_none=True)
        # loss: before this step's update (the mean of its micro-batches, over every process)
        entry = {
            "step": step,
            "loss": loss_sum / (settings.grad_accum * world),
            "lr": lr,
            "grad_norm": float(norm),
            "answer_tokens": int(tokens),
            "seconds": time.perf_counter() - started,
        }
        record(entry)
        log(f"step {step}/{settings.steps}: loss {entry['loss']:.4f}, lr {lr:.2e}, {entry['seconds']:.2f} s")
        if data.eval and (step % settings.eval_every == 0 or step == settings.steps):
            record(
                {"step": step, "eval_loss": evaluate(model, data.eval, settings.batch_size, pad, device, accelerator)}
            )
            log(f"step {step}: eval loss {metrics[-1]['eval_loss']:.4f}")
        if settings.save_every and step % settings.save_every == 0 and step != settings.steps:
            _save(accelerator, model, output_dir / f"checkpoint-{step}", data, step, optimiser, schedule)
    final = output_dir / (ADAPTER_DIR if settings.method == "lora" else MODEL_DIR)
    adapter = _save(accelerator, model, final, data, settings.steps, optimiser, schedule)
    model = accelerator.unwrap_model(model)
    return TrainResult(
        output_dir, adapter, len(data.train), len(data.eval), data.examples.skipped, metrics, model.eval(), main
    )


def _save(
    accelerator: Any, model: Any, folder: Path, data: PreparedData, step: int, optimiser: Any, schedule: Any
) -> Path:
    """save_adapter by the main process, the others waiting for it."""
    if accelerator.is_main_process:
        save_adapter(
            accelerator.unwrap_model(model), folder, data, step, optimiser, schedule, accelerator.num_processes
        )
    accelerator.wait_for_everyone()
    return folder


def save_adapter(
    model: Any, folder: Path, data: PreparedData, step: int, optimiser: Any, schedule: Any, processes: int = 1
) -> Path:
    """The adapter (peft's files), the processor it was trained with, what it was trained on, and
    the training state a resumed run starts from (`processes`: how many trained it side by side)."""
    model.save_pretrained(str(folder))
    data.processor.save_pretrained(str(folder))
    torch.save(
        {
            "step": step,
            "optimiser": optimiser.state_dict(),
            "schedule": schedule.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "processes": processes,
        },
        folder / STATE_FILE,
    )
    dump_json(
        folder / INFO_FILE,
        {
            "card": data.card.name,
            "weights": data.card.weights_path(),
            "step": step,
            "train_examples": len(data.train),
            "eval_examples": len(data.eval),
            "stages": sorted({e.stage for e in data.examples.examples}),
        },
    )
    return folder


def _latest_state(output_dir: Path, cfg: FinetuneConfig) -> tuple[Path, int]:
    """The saved folder with the highest step, after checking the run's settings are the same."""
    if not (output_dir / CONFIG_FILE).is_file():
        raise ConfigError(f"{output_dir}: no training run to resume (no {CONFIG_FILE})")
    before = FinetuneConfig.model_validate(yaml.safe_load((output_dir / CONFIG_FILE).read_text()))
    if before.model_dump(exclude={"train": {"steps"}}) != cfg.model_dump(exclude={"train": {"steps"}}):
        raise ConfigError(
            f"{output_dir}: its run had other settings ({output_dir / CONFIG_FILE}); only train.steps may change on "
            "--resume"
        )
    states = [
        (json.loads((f / INFO_FILE).read_text())["step"], f) for f in output_dir.iterdir() if (f / STATE_FILE).is_file()
    ]
    if not states:
        raise ConfigError(f"{output_dir}: no saved state to resume from (set train.save_every for checkpoints)")
    step, folder = max(states)
    if step > cfg.train.steps:
        raise ConfigError(f"{output_dir}: already trained {step} steps, more than train.steps = {cfg.train.steps}")
    return folder, step


def _restore(folder: Path, model: Any, optimiser: Any, schedule: Any, device: Any, method: str, processes: int) -> None:
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    state = torch.load(folder / STATE_FILE, map_location=device, weights_only=False)
    if state.get("processes", 1) != processes:  # the example order depends on it
        raise ConfigError(
            f"{folder}: saved by a run of {state.get('processes', 1)} processes; resume it with as many, not "
            f"{processes}"
        )
    if method == "full":
        missing, unexpected = model.load_state_dict(
            load_file(str(folder / "model.safetensors"), device=str(device)), strict=False
        )
        if unexpected or any(k != "lm_head.weight" for k in missing):  # a tied output layer is not saved
            raise ConfigError(
                f"{folder}: checkpoint does not match the model ({missing[:3]} missing, {unexpected[:3]} unexpected)"
            )
    else:
        set_peft_model_state_dict(model, load_file(str(folder / "adapter_model.safetensors"), device=str(device)))
    optimiser.load_state_dict(state["optimiser"])
    schedule.load_state_dict(state["schedule"])
    torch.set_rng_state(state["torch_rng"].cpu())


def _read_metrics(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def merge(adapter: Path, output: Path, card: ModelCard) -> Path:
    """A full checkpoint with the adapter merged into the card's weights (what the transformers
    backend does in memory), written with the card's processor."""
    from transformers import AutoProcessor

    from tread_local.backends.hf import with_adapter

    adapted = card.model_copy(update={"adapter": str(adapter)})
    adapted.adapter_config()  # no adapter there: a CardError before the weights load
    merged = with_adapter(load_model(card, "card", "cpu"), adapted)
    merged.save_pretrained(str(output))
    AutoProcessor.from_pretrained(card.weights_path(), revision=card.revision, local_files_only=True).save_pretrained(
        str(output)
    )
    return output


def adapter_card(adapter: Path, card: str | None = None) -> ModelCard:
    """The card an adapter was trained on (from its tread_adapter.json), or the one named."""
    info = adapter / INFO_FILE
    if card is None:
        if not info.is_file():
            raise MissingInput(f"{adapter}: no {INFO_FILE}; name the base model with --card")
        data = json.loads(info.read_text())
        return load_card(data["card"]).model_copy(update={"weights": data["weights"]})
    return load_card(card)
