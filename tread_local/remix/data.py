"""Samples (frame, state, instruction, action) of each domain of a mixture.json, held in memory.

D's episodes are those the mixture holds (`Mixture.episodes_in`: `datasets[D].episode_indices`, the run's selection,
materialised or not). D_A / D_H are their own datasets (every episode). Each episode's frames of
one camera are decoded once (every `frame_stride`-th frame), resized to `image_size` x `image_size` and kept as
uint8; each episode's instruction is its first task, embedded once per distinct text. Actions (and states) are
normalised per domain to mean 0, std 1 (upstream: each dataset by its own statistics, NormalizationType.GAUSSIAN).
A batch draws each sample's domain with the given weights, then a frame of it uniformly (as upstream's interleaved
loader does per frame).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from tread_local.errors import DatasetError, TreadError
from tread_local.export.mix import Mixture
from tread_local.formats.features import either, feature_for
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset

Encoder = Callable[[Sequence[str]], np.ndarray]  # texts -> (N, 384), as tread_local.eval.paraphrase.minilm_encoder


class RemixDataError(TreadError, ValueError):
    """A mixture whose datasets cannot be trained on (episodes, camera, features); one line naming the file."""


class DataSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    camera: str | None = None  # a video feature of every domain; None: D's first camera
    image_size: int = Field(64, ge=8)  # frames resized to image_size x image_size
    use_state: bool = True  # observation.state as an input, where every domain has it
    frame_stride: int = Field(1, ge=1)  # keep every k-th frame of each episode (memory)


@dataclass
class Domain:
    name: str
    images: torch.Tensor  # uint8 (N, 3, H, W)
    states: torch.Tensor  # float32 (N, S), normalised; S = 0 without state
    actions: torch.Tensor  # float32 (N, A), normalised
    instructions: torch.Tensor  # int64 (N,): index into MixtureData.texts
    episodes: int


@dataclass
class MixtureData:
    domains: list[Domain]  # D, then the variant
    texts: list[str]  # distinct instructions
    embeddings: torch.Tensor  # float32 (len(texts), 384)
    camera: str

    @property
    def state_dim(self) -> int:
        return self.domains[0].states.shape[1]

    @property
    def action_dim(self) -> int:
        return self.domains[0].actions.shape[1]

    def batch(self, weights: torch.Tensor, size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """`size` samples: a domain per sample drawn with `weights`, then one of its frames uniformly."""
        domains = torch.multinomial(weights.float(), size, replacement=True, generator=generator)
        picks = [torch.randint(len(d.actions), (size,), generator=generator) for d in self.domains]
        out: dict[str, torch.Tensor] = {"domain": domains}
        for key in ("images", "states", "actions", "instructions"):
            rows = torch.stack([getattr(d, key)[p] for d, p in zip(self.domains, picks, strict=True)])  # (D, size,..)
            out[key] = rows[domains, torch.arange(size)]
        return {
            "domain": domains,
            "image": out["images"],
            "state": out["states"],
            "action": out["actions"],
            "instruction": self.embeddings[out["instructions"]],
        }


def domain_episodes(mixture: Mixture, mixture_file: Path) -> dict[str, list[tuple[int, int, int]]]:
    """Per domain: (episode index in its dataset, start frame, end frame) of the episodes the mixture holds."""
    return {
        entry.name: [(m.index, 0, m.length) for m in mixture.episodes_in(entry.name, mixture_file, RemixDataError)]
        for entry in mixture.datasets
    }


def _resize(frames: np.ndarray, size: int) -> torch.Tensor:
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    if x.shape[-2:] != (size, size):
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8)


def _normalise(values: np.ndarray) -> torch.Tensor:
    values = values.astype(np.float64)
    mean, std = values.mean(0), values.std(0)
    return torch.from_numpy((values - mean) / np.where(std > 1e-6, std, 1.0)).float()


def load_mixture_data(
    mixture: Mixture,
    mixture_file: Path,
    settings: DataSettings,
    encoder: Encoder,
    advance: Callable[[int], None] = lambda _: None,
) -> MixtureData:
    """Every domain's samples; `advance(n)` after each episode (progress). RemixDataError / DatasetError if bad."""
    episodes = domain_episodes(mixture, mixture_file)
    datasets = {e.name: LeRobotV3Dataset(e.path) for e in mixture.datasets}
    camera = settings.camera or (datasets["D"].video_keys[:1] or ("",))[0]
    for name, ds in datasets.items():
        if camera not in ds.video_keys:
            raise DatasetError(
                f"{ds.root}: field 'data.camera': {camera!r} is not a camera of domain {name} "
                f"(its cameras: {', '.join(ds.video_keys) or 'none'})"
            )
        if feature_for("action", ds.numeric_keys) is None:
            raise RemixDataError(f"{ds.root}: no {either('action')} feature in meta/info.json, so nothing to imitate")
    use_state = settings.use_state and all(feature_for("state", ds.numeric_keys) for ds in datasets.values())
    texts: dict[str, int] = {}
    domains = []
    for entry in mixture.datasets:
        ds = datasets[entry.name]
        action, state = feature_for("action", ds.numeric_keys), feature_for("state", ds.numeric_keys)
        images, states, actions, instructions = [], [], [], []
        for index, start, end in episodes[entry.name]:
            meta = ds.episode(index)
            frames = list(range(start, end, settings.frame_stride))
            if not frames or not meta.tasks:
                raise RemixDataError(f"{ds.root}: episode {index}: no frames or no task to train on")
            arrays = ds.read_arrays(index)
            images.append(_resize(ds.decode_frames(index, camera, frames), settings.image_size))
            actions.append(arrays[action].reshape(meta.length, -1)[frames])
            states.append(arrays[state].reshape(meta.length, -1)[frames] if use_state else np.zeros((len(frames), 0)))
            instructions.append(np.full(len(frames), texts.setdefault(meta.tasks[0], len(texts))))
            advance(1)
        domains.append(
            Domain(
                entry.name,
                torch.cat(images),
                _normalise(np.concatenate(states)),
                _normalise(np.concatenate(actions)),
                torch.from_numpy(np.concatenate(instructions)).long(),
                len(episodes[entry.name]),
            )
        )
    shapes = {(d.states.shape[1], d.actions.shape[1]) for d in domains}
    if len(shapes) != 1:
        raise RemixDataError(f"{mixture_file}: the domains' state/action sizes differ ({sorted(shapes)})")
    embeddings = torch.from_numpy(np.asarray(encoder(list(texts)), dtype=np.float32))
    return MixtureData(domains, list(texts), embeddings, camera)
