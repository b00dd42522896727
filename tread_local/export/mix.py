"""Training mixtures of D with D_A or D_H: sampling weights, one materialised dataset, one DoReMi-style update.

What a ratio means. ``D:D_X = a:b`` (``tread mix --ratio 1:2``) is a proportion of **frames**
(transitions): a training batch drawn from the mixture holds, in expectation, a/(a+b) frames from D
and b/(a+b) from D_X. That is what the paper's mixtures and Octo's ``make_interleaved_dataset``
sample (per frame, with the weights normalised; pass ``balance_weights=False`` or it multiplies them
by the datasets' sizes again), so the ratio does not depend on how long D_X's sub-episodes are.

The mixture is given two ways (both described in ``mixture.json``):

* **weights**, for loaders that take several datasets and per-dataset weights: ``weight`` is the
  probability that a sampled frame comes from that dataset (a/(a+b), b/(a+b)); ``frame_weight``
  = weight / frames is the per-frame weight for a sampler over the concatenated datasets (torch's
  ``WeightedRandomSampler`` over ``ConcatDataset([D, D_X])``).
* **one materialised LeRobot v3.0 dataset**, for loaders that take one dataset (lerobot, openpi's
  ``create_torch_dataset``): D's episodes whole with their own instruction, then D_X's
  sub-episodes, each repeated so that uniform sampling over its frames gives the ratio. It is
  written by ``write_subepisodes`` from D, so every repetition points into the same mp4 files
  (hard-linked, never re-encoded); only the data parquet rows are repeated.

Rounding of the materialised mixture. The dataset that would need fewer copies is included once,
the other ``m`` = (its share / the other's share) * (the other's frames / its frames) >= 1 times:
``floor(m)`` whole copies plus one more copy of some of its episodes, chosen in episode order so
that the extra frames stay nearest to ``(m - floor(m)) * frames`` (each episode is added when that
brings the running total closer to the running target). The extra frames are then within half the
longest episode ``L`` of the target, so the achieved frame share of each dataset is within
``L / (2 N)`` of the requested one (``N``: the mixture's frames). ``mixture.json`` reports the
requested and achieved ratio and share and that bound.

One DoReMi-style update from given losses (``tread mix --losses``; not Re-Mix itself, which is ``tread remix``,
tread_local/remix: it trains the reference and proxy policies and updates the weights at every step). A training
run that trained a reference and a proxy model writes their
per-domain losses (mean loss per frame of each domain) as JSON::

    {"domains": {"D": {"reference": 1.20, "proxy": 1.40},
                 "D_A": {"reference": 0.90, "proxy": 0.95}}}

``remix_weights`` makes one DoReMi / Re-Mix step from the ratio's weights ``w``: excess loss
``e = max(proxy - reference, 0)`` per domain, exponentiated-gradient step ``w' ∝ w * exp(step * e)``,
then smoothing toward the initial weights ``w'' = (1 - smoothing) * w' / sum(w') + smoothing * w``
(``step`` 0.2 and ``smoothing`` 0.05 as in jhejna/remix). The domains must be exactly D and the
variant; anything else is an error and nothing is written.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from tread_local.atomic import FolderKind, dump_json
from tread_local.config import RunConfig, SelectSection
from tread_local.errors import TreadError, first_problem
from tread_local.export.datasets import VARIANTS, sub_episodes
from tread_local.formats.lerobot_v3 import INFO_PATH, EpisodeMeta, LeRobotV3Dataset, SubEpisode, write_subepisodes
from tread_local.hooks.settings import REMIX_SMOOTHING, REMIX_STEP_SIZE
from tread_local.labels import EpisodeLabels
from tread_local.sources import SUMMARY_FILE, recorded_selection, run_episodes
from tread_local.sources.base import Source

MIXTURE_FILE = "mixture.json"
# mixture.json's format: /2 records D's episodes (`datasets[D].episode_indices`); /1, which did not, is still read
MIXTURE_FORMAT = "tread-mixture/2"
# What a materialised mixture replaces: a mixture's folder (mixture.json, the hooks' files beside it), or a dataset
MIXTURE = FolderKind("a tread mixture", (MIXTURE_FILE, INFO_PATH))


class MixError(TreadError, ValueError):
    """Bad mixture input (ratio, variant, loss file, nothing to mix); one line naming the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class MixRatio(_Model):
    """D:D_X as two positive numbers; only their proportion matters (1:2 == 2:4)."""

    d: float = Field(gt=0)  # D's share, before the colon
    augmented: float = Field(gt=0)  # D_A's or D_H's share, after it

    @property
    def text(self) -> str:
        return f"{_num(self.d)}:{_num(self.augmented)}"

    @property
    def slug(self) -> str:  # for folder names: "1-1.5"
        return self.text.replace(":", "-")

    def shares(self) -> tuple[float, float]:
        total = self.d + self.augmented
        return self.d / total, self.augmented / total


class MixSpec(_Model):
    variant: Literal["D_A", "D_H"]
    ratio: MixRatio
    step: float = Field(REMIX_STEP_SIZE, gt=0)
    smoothing: float = Field(REMIX_SMOOTHING, ge=0, le=1)


_RATIO_FIELDS = {"d": "ratio.D (before the colon)", "augmented": "ratio.D_X (after the colon)"}


def parse_ratio(text: str) -> MixRatio:
    """'1:2' -> MixRatio(d=1, augmented=2); 0, negative, non-finite or malformed -> MixError."""
    parts = str(text).split(":")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise MixError(f"ratio {text!r}: field 'ratio': need two numbers D:D_X, such as 1:2, 1:1.5 or 1:1.1")
    try:
        return MixRatio(d=parts[0].strip(), augmented=parts[1].strip())
    except ValidationError as e:
        err = e.errors()[0]
        name = _RATIO_FIELDS.get(str(err["loc"][0]), "ratio")
        raise MixError(f"ratio {text!r}: field '{name}': {err['msg']}") from None


def mix_spec(
    variant: str, ratio: str | MixRatio, step: float = REMIX_STEP_SIZE, smoothing: float = REMIX_SMOOTHING
) -> MixSpec:
    try:
        return MixSpec(
            variant=variant,
            ratio=parse_ratio(ratio) if isinstance(ratio, str) else ratio,
            step=step,
            smoothing=smoothing,
        )
    except ValidationError as e:
        raise MixError(first_problem(e, "mixture")) from None


def sampling_weights(variant: str, ratio: MixRatio) -> dict[str, float]:
    """Per-dataset frame-sampling probabilities: {"D": a/(a+b), variant: b/(a+b)}."""
    d, x = ratio.shares()
    return {"D": d, variant: x}


# --------------------------------------------------------------------------------------------
# Re-Mix / DoReMi
# --------------------------------------------------------------------------------------------


class DomainLosses(_Model):
    reference: float = Field(ge=0)
    proxy: float = Field(ge=0)


class LossFile(_Model):
    domains: dict[str, DomainLosses]


def read_losses(path: Path, domains: Sequence[str]) -> tuple[dict[str, float], dict[str, float]]:
    """(reference, proxy) per domain from a loss file (format in the module doc); MixError if bad."""
    path = Path(path)
    try:
        data = LossFile.model_validate_json(path.read_text())
    except FileNotFoundError:
        raise MixError(f"{path}: loss file not found") from None
    except ValidationError as e:
        raise MixError(first_problem(e, str(path), "(the file)")) from None
    _check_domains(f"{path}: field 'domains'", data.domains, domains)
    return {k: v.reference for k, v in data.domains.items()}, {k: v.proxy for k, v in data.domains.items()}


def _check_domains(where: str, got: Mapping[str, object], want: Sequence[str]) -> None:
    unknown, missing = sorted(set(got) - set(want)), sorted(set(want) - set(got))
    if unknown or missing:
        parts = ([f"unknown domain(s) {', '.join(unknown)}"] if unknown else []) + (
            [f"missing domain(s) {', '.join(missing)}"] if missing else []
        )
        raise MixError(f"{where}: {'; '.join(parts)} (this mixture's domains: {', '.join(want)})")


def remix_weights(
    initial: Mapping[str, float],
    reference_losses: Mapping[str, float],
    proxy_losses: Mapping[str, float],
    step: float = REMIX_STEP_SIZE,
    smoothing: float = REMIX_SMOOTHING,
) -> dict[str, float]:
    """One DoReMi-style domain-weight update from mean losses (`initial` normalised here); not Re-Mix's per-step
    training (tread_local/remix); see the module doc."""
    domains = list(initial)
    _check_domains("reference losses", reference_losses, domains)
    _check_domains("proxy losses", proxy_losses, domains)
    if not step > 0 or not 0 <= smoothing <= 1:
        raise MixError(f"Re-Mix: need step > 0 and 0 <= smoothing <= 1, got step={step}, smoothing={smoothing}")
    values = {**reference_losses, **{f"proxy {k}": v for k, v in proxy_losses.items()}, **initial}
    bad = [k for k, v in values.items() if not math.isfinite(v) or v < 0]
    if bad or sum(initial.values()) <= 0:
        raise MixError(
            "Re-Mix: weights and losses must be finite and >= 0, weights not all 0 (bad: "
            f"{', '.join(bad) or 'weights'})"
        )
    total = sum(initial.values())
    w0 = {k: initial[k] / total for k in domains}
    excess = {k: max(proxy_losses[k] - reference_losses[k], 0.0) for k in domains}
    top = max(excess.values())  # subtracting the largest exponent changes nothing after normalising
    stepped = {k: w0[k] * math.exp(step * (excess[k] - top)) for k in domains}
    norm = sum(stepped.values())
    return {k: (1 - smoothing) * stepped[k] / norm + smoothing * w0[k] for k in domains}


# --------------------------------------------------------------------------------------------
# The materialised mixture
# --------------------------------------------------------------------------------------------


def repeat_to(items: Sequence[SubEpisode], multiplier: float) -> list[SubEpisode]:
    """`items` repeated `multiplier` (>= 0) times in frames: floor(multiplier) whole copies, then one
    more copy of the episodes that keep the extra frames nearest (within half the longest episode)
    to (multiplier - floor) * frames, chosen in order."""
    whole = math.floor(multiplier)
    fraction = multiplier - whole
    out = list(items) * whole
    target = extra = 0.0
    for item in items:
        n = item.end - item.start
        target += fraction * n
        if abs(extra + n - target) < abs(extra - target):
            out.append(item)
            extra += n
    return out


def _frames(items: Sequence[SubEpisode]) -> int:
    return sum(item.end - item.start for item in items)


@dataclass(frozen=True)
class MixturePlan:
    """Which episodes the materialised mixture holds, in order, and how close it gets to the ratio."""

    variant: str
    ratio: MixRatio  # the ratio realised (the requested one, or Re-Mix's weights as a ratio)
    items: list[SubEpisode]
    domains: list[str]  # per item: "D" or the variant
    source_frames: dict[str, int]  # frames of D and D_X before repetition
    longest: int  # frames of the longest episode of the repeated dataset (for the bound)

    @property
    def frames(self) -> dict[str, int]:
        counts = dict.fromkeys(("D", self.variant), 0)
        for item, domain in zip(self.items, self.domains, strict=True):
            counts[domain] += item.end - item.start
        return counts

    def effective(self) -> dict[str, object]:
        frames = self.frames
        total = sum(frames.values())
        want_d, want_x = self.ratio.shares()
        got_x = frames[self.variant] / total
        return {
            "requested_ratio": self.ratio.text,
            "effective_ratio": f"{_num(self.ratio.d)}:{_num(self.ratio.d * frames[self.variant] / frames['D'], 4)}",
            "requested_share": {"D": want_d, self.variant: want_x},
            "effective_share": {"D": 1 - got_x, self.variant: got_x},
            "share_error": abs(got_x - want_x),
            "share_error_bound": self.longest / (2 * total),  # see the module doc
            "repeats": {d: frames[d] / self.source_frames[d] for d in frames},
        }


def plan_mixture(
    d_items: Sequence[SubEpisode], x_items: Sequence[SubEpisode], variant: str, ratio: MixRatio
) -> MixturePlan:
    f_d, f_x = _frames(d_items), _frames(x_items)
    if not f_d or not f_x:
        raise MixError(f"mixture: nothing to mix ({f_d} frames of D, {f_x} of {variant}; run `tread relabel` first)")
    m_x = (ratio.augmented / ratio.d) * f_d / f_x  # copies of D_X needed with D once
    if m_x >= 1:
        ds, xs, longest = list(d_items), repeat_to(x_items, m_x), max(i.end - i.start for i in x_items)
    else:
        ds, xs, longest = repeat_to(d_items, 1 / m_x), list(x_items), max(i.end - i.start for i in d_items)
    return MixturePlan(
        variant, ratio, ds + xs, ["D"] * len(ds) + [variant] * len(xs), {"D": f_d, variant: f_x}, longest
    )


# --------------------------------------------------------------------------------------------
# mixture.json
# --------------------------------------------------------------------------------------------


class MixtureDataset(_Model):
    name: str  # "D" or the variant
    path: Path  # the LeRobot v3.0 dataset
    episodes: int
    # The episodes of `path` the mixture holds, as that dataset numbers them (D: the run's selected episodes, as
    # `tread mix` writes it); None: every episode of `path` (D_A / D_H, each written for its run)
    episode_indices: list[NonNegativeInt] | None = None
    frames: int
    weight: float = Field(gt=0)  # the probability that a sampled frame comes from this dataset
    frame_weight: float = Field(gt=0)  # weight / frames: per frame, over the concatenated datasets

    @field_validator("episode_indices")
    @classmethod
    def _one_each(cls, value: list[int] | None, info: ValidationInfo) -> list[int] | None:
        if value is not None and len(set(value)) != len(value):
            raise ValueError("an episode is listed twice")
        if value is not None and "episodes" in info.data and len(value) != info.data["episodes"]:
            raise ValueError(f"{len(value)} episodes, but field 'episodes' says {info.data['episodes']}")
        return value


class Remix(_Model):
    """The Re-Mix update that gave the weights."""

    losses: Path  # the loss file
    step: float
    smoothing: float
    initial_weights: dict[str, float]  # the ratio's
    reference_losses: dict[str, float]
    proxy_losses: dict[str, float]


class RemixRun(_Model):
    """The Re-Mix training run (`tread remix`, tread_local/remix) that learned the weights."""

    kind: Literal["trained"] = "trained"
    method: str = (
        "jhejna/remix scripts/train_remix.py: a reference policy trained on the initial mixture, then a proxy "
        "policy with an exponentiated-gradient step on the domain weights from the clipped per-domain excess loss "
        "at every step, smoothed toward the initial weights; the weights are the mean over the proxy's steps"
    )
    initial_mixture: Path  # the mixture.json it started from
    config: Path  # the run's resolved settings
    reference_steps: int
    proxy_steps: int
    batch_size: int
    step_size: float
    smoothing: float
    initial_weights: dict[str, float]
    final_weights: dict[str, float]  # alpha after the last step (the result is the mean over steps)
    weight_range: dict[str, tuple[float, float]]  # per domain: min and max of alpha over the steps
    trajectory: Path  # JSON lines: step, alpha and clipped per-domain excess loss of every proxy step
    seconds: dict[str, float]  # data, reference, proxy (summed over resumed runs)


class Materialised(_Model):
    """The mixture as one LeRobot v3.0 dataset, and how close it gets to the ratio (see the module doc)."""

    path: Path
    episodes: int
    frames: int
    requested_ratio: str
    effective_ratio: str
    requested_share: dict[str, float]
    effective_share: dict[str, float]
    share_error: float
    share_error_bound: float
    repeats: dict[str, float]  # per domain: its frames in the mixture / its own frames
    order: str = (
        "D's episodes (and their copies) first, then the variant's; episodes as [domain, source "
        "episode, start frame, end frame) in `episodes_of`"
    )
    episodes_of: list[tuple[str, int, int, int]]


class MixtureUsage(_Model):
    weights: str = (
        "per-dataset loaders: sample dataset i with probability datasets[i].weight, then a frame "
        "uniformly (Octo make_interleaved_dataset(sample_weights=[...], balance_weights=False)); over the "
        "concatenation of the datasets, weight each frame by datasets[i].frame_weight (torch "
        "WeightedRandomSampler)"
    )
    materialised: str = (
        "one-dataset loaders: LeRobotDataset(repo_id, root=materialised.path) and sample "
        "frames uniformly; the repetition already gives the ratio"
    )


class Mixture(_Model):
    """What mixture.json holds: written by `build_mixture`, read by the training hooks (`Mixture.load`)."""

    format: Literal["tread-mixture/1", "tread-mixture/2"] = MIXTURE_FORMAT
    variant: Literal["D_A", "D_H"]
    unit: Literal["frames"] = "frames"
    ratio: str  # the requested D:D_X
    weights: dict[str, Annotated[float, Field(gt=0)]]  # per domain, as the datasets' weight
    datasets: list[MixtureDataset]  # D, then the variant
    remix: Remix | RemixRun | None  # `tread mix --losses`' one update, or `tread remix`'s training run
    materialised: Materialised | None
    usage: MixtureUsage = MixtureUsage()

    @field_validator("weights", "datasets")
    @classmethod
    def _d_and_variant(cls, value: dict | list, info: ValidationInfo) -> dict | list:
        names = sorted(value) if isinstance(value, dict) else sorted(d.name for d in value)
        if "variant" in info.data and names != ["D", info.data["variant"]]:
            raise ValueError(f"need D and {info.data['variant']}, got {', '.join(names) or 'none'}")
        return value

    @field_validator("materialised")
    @classmethod
    def _same_d(cls, value: Materialised | None, info: ValidationInfo) -> Materialised | None:
        d = next((x for x in info.data.get("datasets", ()) if x.name == "D"), None)
        if value is not None and d is not None and d.episode_indices is not None:
            held = [e for domain, e, _, _ in value.episodes_of if domain == "D"][: d.episodes]
            if held != d.episode_indices:
                raise ValueError(
                    f"its D episodes {held[:8]} are not datasets[D].episode_indices {d.episode_indices[:8]}"
                )
        return value

    @model_validator(mode="after")
    def _d_of_format_1(self) -> Mixture:
        """tread-mixture/1 kept D's episodes only in a materialised mixture (`episodes_of`, the copies after them)."""
        d = self.dataset("D")
        if d.episode_indices is None and self.materialised is not None:
            d.episode_indices = [e for domain, e, _, _ in self.materialised.episodes_of if domain == "D"][: d.episodes]
        return self

    @property
    def domains(self) -> tuple[str, str]:
        return "D", self.variant

    def dataset(self, name: str) -> MixtureDataset:
        return next(d for d in self.datasets if d.name == name)

    def episodes_in(self, name: str, where: Path, error: type[TreadError] = MixError) -> list[EpisodeMeta]:
        """The episodes of dataset `name` that the mixture holds, in order: its `episode_indices`, else every episode
        of the dataset. What every reader of a mixture trains on; `error` (a one-line message naming `where`, the
        mixture file, and the field) where the dataset lacks one of them or their count or frames are not the
        mixture's (a weights-only tread-mixture/1 file of some of D's episodes does not say which)."""
        entry = self.dataset(name)
        field = f"{where}: field 'datasets[{name}]"
        dataset = LeRobotV3Dataset(entry.path)
        indices = entry.episode_indices
        if indices is None:
            held = list(dataset.episodes)
            if len(held) != entry.episodes:
                raise error(
                    f"{field}.episode_indices': missing, and the mixture's {entry.episodes} episodes are not the "
                    f"{len(held)} of {entry.path}: run `tread mix` again (it records them)"
                )
        else:
            known = {meta.index for meta in dataset.episodes}
            if missing := [i for i in indices if i not in known]:
                raise error(f"{field}.episode_indices': episodes {missing[:5]} are not in {entry.path}")
            held = [dataset.episode(i) for i in indices]
        if (frames := sum(meta.length for meta in held)) != entry.frames:
            raise error(
                f"{field}.frames': {entry.frames}, but its episodes of {entry.path} hold {frames} frames (has {name} "
                "changed since `tread mix`? run it again)"
            )
        return held

    @classmethod
    def load(cls, path: Path, error: type[TreadError] = MixError) -> Mixture:
        """The mixture file at `path`; `error` (a hook gives its own) with a one-line message where it is
        missing or not a mixture file."""
        if not path.is_file():
            raise error(f"{path}: no mixture file (give the folder `tread mix` wrote, e.g. <output>/mix_D_A_1-2)")
        try:
            return cls.model_validate_json(path.read_text())
        except ValidationError as e:
            raise error(first_problem(e, str(path), "(the file)")) from None

    def write(self, path: Path) -> None:
        dump_json(path, self.model_dump(mode="json"))  # Python's json text, as every JSON file tread writes


@dataclass(frozen=True)
class MixResult:
    path: Path  # the mixture's folder: mixture.json, and the dataset when materialised
    mixture: Mixture  # what mixture.json holds
    warning: str | None = None  # one line: D's episodes may not be the run's (`run_selection`)

    @property
    def mixture_file(self) -> Path:
        return self.path / MIXTURE_FILE

    def __rich__(self) -> str:
        """What `tread mix` prints: console markup, one line each (print it with soft_wrap=True)."""
        mixture, augmented = self.mixture, self.path.parent / self.mixture.variant  # the run's D_A or D_H
        weights = ", ".join(f"{k} {v:.4f}" for k, v in mixture.weights.items())
        lines = [f"[yellow]warning:[/yellow] {self.warning}"] if self.warning else []
        lines.append(f"mixture: {self.mixture_file} (ratio {mixture.ratio} of frames; weights {weights})")
        if not (augmented / "meta" / "info.json").is_file():
            lines.append(f"note: {augmented} is not written yet; run `tread export` for the weights' datasets")
        if (m := mixture.materialised) is not None:
            lines.append(
                f"dataset: {m.path} ({m.episodes} episodes, {m.frames} frames; effective ratio "
                f"{m.effective_ratio} vs requested {m.requested_ratio}, share error {m.share_error:.4f} <= bound "
                f"{m.share_error_bound:.4f})"
            )
        return "\n".join(lines)


def _d_of(config: RunConfig, source: Source, out: Path):  # -> (LeRobot v3.0 root of D, source episode -> index there)
    copy = source.d_copy(out, config.export.video_mode)  # as export_datasets: D_A/D_H point into <out>/D, or the source
    if copy is not None:
        return copy.root, copy.index_of
    return source.path, lambda i: i


def run_selection(
    config: RunConfig, source: Source, out: Path, labelled: Collection[int]
) -> tuple[RunConfig, str | None]:
    """The config whose episodes are D: `config` where it chooses episodes (`episodes`, `select`), else one choosing
    them as the run in `out` did, by what its summary.json records (so `tread mix --dataset ... --output ...` mixes
    what `--config` does); with a one-line warning where nothing records it and the `labelled` episodes (source
    numbering) are not all of D."""
    if config.episodes is not None or config.select != SelectSection():
        return config, None
    recorded = recorded_selection(out)
    if recorded is not None:
        return recorded.applied(config), None
    unlabelled = [ep.index for ep in run_episodes(config, source) if ep.index not in labelled]
    if not unlabelled:
        return config, None
    return config, (
        f"{out / SUMMARY_FILE}: no record of the run's episode selection, so D is every episode of {config.dataset}, "
        f"{len(unlabelled)} of them unlabelled (e.g. {unlabelled[:3]}); give the run's --config (or --set "
        "episodes=[...]) to mix only the relabelled ones"
    )


def build_mixture(
    config: RunConfig,
    source: Source,
    records: Sequence[EpisodeLabels],
    variant: str,
    ratio: str | MixRatio,
    *,
    materialise: bool = True,
    losses: Path | None = None,
    step: float = REMIX_STEP_SIZE,
    smoothing: float = REMIX_SMOOTHING,
    out: Path | None = None,
) -> MixResult:
    """Write `<out>/mix_<variant>_<ratio>[_remix]/` (mixture.json, and the dataset if `materialise`).

    D is every episode of `source` that the run relabels (`config.episodes`, `config.select`; where `config` chooses
    none, the run's own choice: `run_selection`), each with its first task as instruction, recorded in
    mixture.json (`datasets[D].episode_indices`); D_X is `sub_episodes(records, variant)`. With `losses`, the
    weights (and the materialised dataset) are Re-Mix's update of the ratio's weights. Everything
    is checked before anything is written; the dataset and mixture.json are each written atomically.
    """
    if variant not in VARIANTS:
        raise MixError(f"mixture: field 'variant': {variant!r} is not one of {', '.join(VARIANTS)}")
    spec = mix_spec(variant, ratio, step, smoothing)
    out = Path(out or config.output_dir)
    initial = sampling_weights(variant, spec.ratio)
    weights, remix = initial, None
    if losses is not None:
        reference, proxy = read_losses(losses, list(initial))
        weights = remix_weights(initial, reference, proxy, spec.step, spec.smoothing)
        remix = Remix(
            losses=losses,
            step=spec.step,
            smoothing=spec.smoothing,
            initial_weights=initial,
            reference_losses=reference,
            proxy_losses=proxy,
        )
    realised = spec.ratio if remix is None else MixRatio(d=1.0, augmented=weights[variant] / weights["D"])

    x_items = sub_episodes(records, variant)
    if not x_items:
        raise MixError(
            f"{out / 'labels.jsonl'}: no finished episodes, so no {variant} to mix (run `tread relabel` first)"
        )
    config, warning = run_selection(config, source, out, {rec.episode_index for rec in records})
    root, index_of = _d_of(config, source, out)
    x_items = [replace(item, source_episode=index_of(item.source_episode)) for item in x_items]
    wanted = set(_indices([ep.index for ep in run_episodes(config, source)], index_of))
    d_items = []
    for meta in LeRobotV3Dataset(root).episodes:
        if meta.index not in wanted:
            continue
        if not meta.tasks or not meta.tasks[0].strip():
            raise MixError(
                f"{root}: episode {meta.index}: field 'tasks': no instruction, so it cannot join the mixture as D"
            )
        d_items.append(SubEpisode(meta.index, 0, meta.length, meta.tasks[0]))
    plan = plan_mixture(d_items, x_items, variant, realised)

    name = f"mix_{variant}_{spec.ratio.slug}" + ("_remix" if remix else "")
    folder = out / name
    frames = {"D": _frames(d_items), variant: _frames(x_items)}
    episodes = {"D": len(d_items), variant: len(x_items)}
    paths = {"D": root.absolute(), variant: (out / variant).absolute()}
    mixture = Mixture(
        variant=variant,
        ratio=spec.ratio.text,
        weights=weights,
        datasets=[
            MixtureDataset(
                name=k,
                path=paths[k],
                episodes=episodes[k],
                episode_indices=[item.source_episode for item in d_items] if k == "D" else None,
                frames=frames[k],
                weight=weights[k],
                frame_weight=weights[k] / frames[k],
            )
            for k in ("D", variant)
        ],
        remix=remix,
        materialised=None,
    )
    if materialise:
        mixture.materialised = write_materialised(root, folder, plan, config.export.video_mode)
    mixture.write(folder / MIXTURE_FILE)
    return MixResult(folder, mixture, warning)


def write_materialised(
    root: Path, folder: Path, plan: MixturePlan, video_mode: Literal["hardlink", "symlink", "copy"]
) -> Materialised:
    """The plan's episodes of source `root` as one LeRobot v3.0 dataset at `folder` (atomically)."""
    report = write_subepisodes(root, folder, plan.items, video_mode=video_mode, kind=MIXTURE)
    return Materialised(
        path=folder.absolute(),
        episodes=report.episodes,
        frames=report.frames,
        **plan.effective(),
        episodes_of=[(d, i.source_episode, i.start, i.end) for d, i in zip(plan.domains, plan.items, strict=True)],
    )


def replan(mixture: Mixture, weights: Mapping[str, float]) -> tuple[Path, MixturePlan]:
    """(D's root, the plan) of a materialised `mixture` realised with other `weights`: its D and D_X items are the
    first `datasets[...].episodes` entries of each domain in `episodes_of` (the copies come after them), their
    instructions those of its dataset's episodes."""
    m = mixture.materialised
    if m is None:
        raise MixError(
            f"{mixture.dataset('D').path}: field 'materialised': the initial mixture has no dataset to re-mix "
            "(run `tread mix` without --no-materialise, or give --no-materialise)"
        )
    tasks = [meta.tasks[0] if meta.tasks else "" for meta in LeRobotV3Dataset(m.path).episodes]
    if len(tasks) != len(m.episodes_of):
        raise MixError(f"{m.path}: {len(tasks)} episodes, but mixture.json's 'episodes_of' lists {len(m.episodes_of)}")
    items: dict[str, list[SubEpisode]] = {"D": [], mixture.variant: []}
    for (domain, episode, start, end), task in zip(m.episodes_of, tasks, strict=True):
        if len(items[domain]) < mixture.dataset(domain).episodes:
            items[domain].append(SubEpisode(episode, start, end, task))
    ratio = MixRatio(d=1.0, augmented=weights[mixture.variant] / weights["D"])
    return mixture.dataset("D").path, plan_mixture(items["D"], items[mixture.variant], mixture.variant, ratio)


def _indices(episodes: Sequence[int], index_of) -> list[int]:  # index_of: Conversion.index_of or identity
    """The D episodes of `episodes` (source numbering); an episode the copy left out (LIBERO HDF5,
    LeRobot v2.x) is not in D."""
    found = []
    for i in episodes:
        try:
            found.append(index_of(i))
        except ValueError:  # DatasetError: the demo could not be read, so D has no such episode
            continue
    return found


def _num(x: float, digits: int = 6) -> str:
    return f"{round(x, digits):g}"
