"""Model cards: named, complete model settings stored as YAML in model_cards/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from rich.table import Table

from tread_local.backends.options import CardBackend
from tread_local.errors import TreadError
from tread_local.families import FamilyName, family
from tread_local.paths import MODEL_CARDS_DIR, home
from tread_local.query import SamplingSettings


class PixelBudget(BaseModel):
    """Pixels per image or frame given to the vision tower (sizes round to multiples of 28 for Qwen2.5-VL,
    32 for Qwen3-VL)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_pixels: int = Field(ge=28 * 28)
    max_pixels: int = Field(ge=28 * 28)

    @model_validator(mode="after")
    def _ordered(self) -> PixelBudget:
        if self.min_pixels > self.max_pixels:
            raise ValueError("min_pixels must not exceed max_pixels")
        return self


class VideoSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    # 2.0 fps: Qwen2.5-VL's training rate; fps > 2 truncates second_per_grid_t (field-notes, lmms-eval #1393)
    fps: float = Field(2.0, gt=0.0, le=30.0)
    min_frames: int = Field(4, ge=2)
    max_frames: int = Field(768, ge=2)  # longer episodes are subsampled uniformly (recorded in the labels)
    pixels: PixelBudget


class MediaPerPrompt(BaseModel):
    """The most images and videos one prompt may hold (vLLM reserves memory for that many).
    Stage 2 sends one video per few-shot example plus the query's; stages 1 and 3 one image."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    images: int = Field(1, ge=1)
    videos: int = Field(4, ge=1)


class StructuredOutputs(BaseModel):
    """Grammar-constrained decoding settings for the engines that take them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Literal["xgrammar", "guidance", "outlines", "lm-format-enforcer"] = "xgrammar"
    disable_any_whitespace: bool = True  # a random model otherwise loops on whitespace


class ModelCard(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str
    family: FamilyName = "qwen2_5_vl"  # tread_local.families: processors, chat template, transformers class
    weights: str  # a hub id (resolved from the local hub cache only) or a local folder; "~" and $TREAD_HOME expand
    revision: str | None = None
    # A LoRA adapter folder (peft; what `tread finetune train` writes) applied on top of `weights`:
    # the transformers backend merges it in memory, the vLLM engine and `tread serve` load it with
    # vLLM's LoRA support (or merge it into a checkpoint with `tread finetune merge`).
    adapter: str | None = None
    dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16"
    max_model_len: int = Field(ge=512)
    image: PixelBudget
    video: VideoSettings
    media_per_prompt: MediaPerPrompt = MediaPerPrompt()
    backend: CardBackend = "vllm"
    structured_outputs: StructuredOutputs = StructuredOutputs()
    sampling: SamplingSettings = SamplingSettings()
    # GPUs one engine spans (vLLM tensor parallel): the Ray executor's default gpus_per_worker. It
    # does not change answers, so the request cache leaves it out of the model's identity.
    tensor_parallel: int = Field(1, ge=1)
    # The KV cache vLLM's CPU build reserves for the model (GiB). Left to itself it reserves
    # 0.92 x the machine's memory and refuses to start when less is free; a run's kv_cache_memory_bytes,
    # gpu_memory_utilization or VLLM_CPU_KVCACHE_SPACE wins. Unused on a GPU; not in the model's identity.
    cpu_kv_cache_gib: float = Field(4.0, gt=0.0)

    def weights_path(self) -> str:
        """The weights as a local path when they look like one, else the hub id unchanged."""
        w = self.weights.replace("$TREAD_HOME", str(home()))
        if w.startswith(("/", "~", ".")):
            return str(Path(w).expanduser())
        return w

    def weights_folder(self) -> Path | None:
        """The weights on this machine: their local folder, or the hub id's snapshot in the local
        Hugging Face cache (nothing is downloaded); None when they are not here."""
        weights = self.weights_path()
        if weights.startswith("/"):
            folder = Path(weights)
            return folder if (folder / "config.json").is_file() else None
        from huggingface_hub import try_to_load_from_cache

        found = try_to_load_from_cache(weights, "config.json", revision=self.revision)
        return Path(found).parent if isinstance(found, str) else None

    def adapter_path(self) -> Path | None:
        return None if self.adapter is None else Path(self.adapter.replace("$TREAD_HOME", str(home()))).expanduser()

    def adapter_config(self) -> dict[str, Any]:
        """The adapter's peft settings (adapter_config.json); a clear CardError when there is none."""
        path = self.adapter_path()
        config = None if path is None else path / "adapter_config.json"
        if config is None or not config.is_file():
            raise CardError(
                f"card {self.name!r}: no LoRA adapter at {path} (field 'adapter'; no adapter_config.json there)"
            )
        try:
            return json.loads(config.read_text())
        except json.JSONDecodeError as e:
            raise CardError(f"card {self.name!r}: {config} is not JSON ({e})") from None

    def __rich__(self) -> Table:
        """The card's settings, one table, as `tread model list` shows it."""

        def pixels(p: PixelBudget) -> str:
            return f"{p.min_pixels:,}-{p.max_pixels:,} pixels per frame"

        v, s, o = self.video, self.sampling, self.structured_outputs
        rows = [
            ("description", self.description),
            ("family", family(self.family).title),
            ("weights", self.weights + (f" @ {self.revision}" if self.revision else "")),
            ("adapter", self.adapter or "none"),
            ("backend", f"{self.backend}, tensor parallel {self.tensor_parallel}"),
            ("dtype", self.dtype),
            ("context", f"{self.max_model_len:,} tokens"),
            ("image", pixels(self.image)),
            ("video", f"{v.fps:g} fps, {v.min_frames}-{v.max_frames} frames, {pixels(v.pixels)}"),
            ("per prompt", f"images {self.media_per_prompt.images}, videos {self.media_per_prompt.videos}"),
            ("decoding", f"temperature {s.temperature:g}, top_p {s.top_p:g}, max_tokens {s.max_tokens}, seed {s.seed}"),
            ("grammar", f"{o.backend}" + (", no whitespace outside strings" if o.disable_any_whitespace else "")),
        ]
        default = " (the default card)" if self.name == TINY_CARD else ""
        table = Table(title=f"{self.name}{default}", title_justify="left", show_header=False)
        table.add_column(no_wrap=True)
        table.add_column(overflow="fold")
        for name, value in rows:
            table.add_row(name, value)
        return table


TINY_CARD = "tiny-qwen2.5-vl"
TINY_CARDS = (TINY_CARD, "tiny-qwen3-vl")  # the cards whose random models tread builds (tread_local/tiny.py)


class CardError(TreadError, ValueError):
    pass


def card_files() -> dict[str, Path]:
    return {p.stem: p for p in sorted(MODEL_CARDS_DIR.glob("*.yaml"))}


def load_card(name_or_path: str) -> ModelCard:
    """A card by name (a file in model_cards/) or by path to a YAML file."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        files = card_files()
        if name_or_path not in files:
            raise CardError(f"unknown model card {name_or_path!r}; known: {', '.join(files)}")
        path = files[name_or_path]
    try:
        data = yaml.safe_load(path.read_text())
        return ModelCard.model_validate(data)
    except FileNotFoundError:
        raise CardError(f"{path}: model card file not found") from None
    except (yaml.YAMLError, ValidationError) as e:
        raise CardError(f"{path}: invalid model card: {e}") from None


def all_cards() -> list[ModelCard]:
    return [load_card(str(p)) for p in card_files().values()]


def weights_error(card: ModelCard, error: Exception) -> str:
    """Why an engine could not load the card's weights, and how to get them (nothing is downloaded)."""
    weights = card.weights_path()
    if Path(weights).exists():
        problem = f"cannot load the model in {weights} ({type(error).__name__}: {error})"
    else:  # the engines' own messages talk about repo ids and connections here
        problem = f"no model at {weights}"
    if card.name in TINY_CARDS:
        hint = f"(re)build it with `tread model build-tiny --card {card.name} {weights}` (seconds, offline)"
    else:
        hint = (
            f"put a {family(card.family).title} checkpoint (config.json, *.safetensors, tokenizer and processor "
            "files) there or "
            "point the card's `weights` at one; a hub id must already be in the local Hugging Face cache "
            "($HF_HOME/hub), as nothing is downloaded"
        )
    return f"card {card.name!r}: {problem}; {hint}"
