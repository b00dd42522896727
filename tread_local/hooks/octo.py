"""Octo fine-tuning hook: `tread hooks octo --mixture MIXDIR`.

Writes, next to the mixture (``MIXDIR`` holds mixture.json from ``tread mix``):

* ``MIXDIR/rlds/tread_d/1.0.0`` and ``MIXDIR/rlds/tread_d_a/1.0.0`` (or ``tread_d_h``): the RLDS exports
  of D's episodes in the mixture (``Mixture.episodes_in``: the run's selection) and of the mixture's variant
  (tread_local/hooks/rlds.py), replaced as a whole, atomically. Their
  ``val`` splits are held out: ``val_fraction`` (5%) of the source episodes both datasets hold, drawn
  with ``val_seed``, each with all its sub-episodes, so nothing validated on was trained on in either;
* ``MIXDIR/octo_finetune_config.py``: an Octo config file in the style of octo's
  ``scripts/configs/finetune_config.py`` whose ``interleaved_dataset_kwargs`` go to
  ``make_interleaved_dataset(dataset_kwargs_list, sample_weights=mixture.json's weights,
  balance_weights=False)`` (the weights already are frame shares; balancing would multiply them by
  the datasets' sizes again, see mix.py), with the paper's settings (``OctoSettings`` in
  tread_local/hooks/settings.py): Octo-Small 1.5
  (``hf://rail-berkeley/octo-small-1.5``), 50k steps, batch 256, linear warm-up (2000 steps) then
  cosine decay from a peak lr of 3e-4, primary + wrist images, proprio (a new LowdimObsTokenizer,
  as octo's examples/02_finetune_new_observation_action.py adds one), ``language_key`` glob
  ``language_instruction*`` (with ``all_paraphrases``, D_H's paraphrases are sampled; by default D_H
  holds the chosen one, as the paper's D_H does);
* ``MIXDIR/octo_report.json`` (``OctoReport``): what was written, and every instruction longer than Octo's
  text limit.

Octo's text limit. Octo encodes instructions with the t5-base tokenizer at ``max_length=16``
(``truncation=True``; the count includes T5's end-of-sequence token), so a longer instruction is cut.
No PyPI package ships t5-base's ``spiece.model`` (checked: ``t5``, ``flan-t5-hf`` and the t5-small
fine-tuning wrappers carry none) and the hubs are out of reach here, so the counts come from, in order:
a tokenizer given with ``--t5-tokenizer`` (a ``spiece.model``, a ``tokenizer.json`` or a saved
tokenizer folder), a t5-base already in the Hugging Face cache (``local_files_only``), else a
deliberately high estimate (``estimate_t5_tokens``) that warns rather than misses.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict

from tread_local.atomic import FolderKind, dump_json, staged_dir, write_atomic
from tread_local.export.mix import MIXTURE_FILE, Mixture
from tread_local.hooks.render import render
from tread_local.hooks.rlds import (
    RldsError,
    RldsResult,
    build_rlds,
    prepare_rlds,
    split_validation,
)
from tread_local.hooks.settings import OctoHookError, OctoSettings
from tread_local.labels import EpisodeLabels, read_labels

OCTO_MAX_TOKENS = 16  # octo's text_processor: HFTokenizer("t5-base", max_length=16, truncation=True)
CONFIG_FILE = "octo_finetune_config.py"
REPORT_FILE = "octo_report.json"
RLDS_DIR = "rlds"
RLDS_EXPORT = FolderKind("an RLDS export", ("*/*/dataset_info.json",))  # <name>/<version>/, as TFDS writes them


# --------------------------------------------------------------------------------------------
# T5 token counts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TokenCounter:
    method: str  # "sentencepiece:<file>", "tokenizers:<file>", "transformers:<name or folder>" or "estimate"
    count: Callable[[str], int]  # tokens with the end-of-sequence token, as octo's tokenizer call counts them


_PIECE = re.compile(r"[A-Za-z]+|[0-9]|[^\sA-Za-z0-9]")


def estimate_t5_tokens(text: str) -> int:
    """A high estimate of t5-base tokens (with </s>): a letter run of n letters counts 1 + (n - 1) // 6
    (t5's 32k English pieces hold most words of up to 6-8 letters whole), each digit and each other
    non-space character 1 (ASCII punctuation is usually its own piece), plus 1 for </s>."""
    return 1 + sum(1 + (len(p) - 1) // 6 if p[0].isalpha() and p.isascii() else 1 for p in _PIECE.findall(text))


def t5_counter(tokenizer: str | Path | None = None) -> TokenCounter:
    """The best T5 token counter available offline; see the module doc for the order tried."""
    if tokenizer is not None:
        path = Path(tokenizer)
        if not path.exists():
            raise OctoHookError(
                f"{path}: T5 tokenizer not found (give a spiece.model, a tokenizer.json or a tokenizer folder)"
            )
        if path.is_file() and path.suffix == ".model":
            import sentencepiece

            sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
            return TokenCounter(f"sentencepiece:{path}", lambda t: len(sp.encode(t)) + 1)  # + </s>, as T5Tokenizer adds
        if path.is_file() and path.suffix == ".json":
            from tokenizers import Tokenizer

            tok = Tokenizer.from_file(str(path))  # t5's tokenizer.json appends </s> in its post-processor
            return TokenCounter(f"tokenizers:{path}", lambda t: len(tok.encode(t).ids))
        return _transformers_counter(str(path))
    try:
        return _transformers_counter("t5-base")
    except OctoHookError:
        return TokenCounter("estimate", estimate_t5_tokens)


def _transformers_counter(name: str) -> TokenCounter:
    try:
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(name, local_files_only=True)
    except Exception as e:  # OSError, hub errors, missing sentencepiece...: all mean "not available offline"
        raise OctoHookError(f"{name}: cannot load a T5 tokenizer offline ({' '.join(str(e).split())[:200]})") from None
    return TokenCounter(f"transformers:{name}", lambda t: len(tok(t)["input_ids"]))


# --------------------------------------------------------------------------------------------
# The hook
# --------------------------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OverLimit(_Model):
    """An instruction longer than Octo's text limit, and where it is."""

    dataset: str  # the TFDS name
    episode: int
    source_episode: int
    segment: int | None
    frames: tuple[int, int]  # [start, end) in the source episode
    key: str  # the step key that holds it
    text: str
    tokens: int

    def __rich__(self) -> str:  # the warning `tread hooks octo` prints
        where = f"episode {self.episode}" + (
            f" (source episode {self.source_episode}, segment {self.segment})" if self.segment is not None else ""
        )
        return (
            f"[yellow]warning:[/yellow] {self.dataset} {where} {self.key}: {self.tokens} T5 tokens > Octo's "
            f"{OCTO_MAX_TOKENS} (cut when training): {self.text!r}"
        )


class OctoDataset(_Model):
    """One RLDS export of the report: RldsResult's fields, its domain and its sample weight."""

    domain: str
    name: str
    data_dir: Path
    episodes: int
    steps: int
    val_steps: int
    val_episodes: int
    language_keys: list[str]
    padded: int
    bytes: int
    seconds: float
    builder_dir: Path
    weight: float


class OctoReport(_Model):
    """What octo_report.json holds."""

    format: Literal["tread-octo-hook/1"] = "tread-octo-hook/1"
    mixture: Path
    config: Path
    data_dir: Path
    datasets: list[OctoDataset]
    sample_weights: list[float]
    balance_weights: Literal[False] = False
    # D_H's instructions: "chosen", one per segment (the paper's D_H), or "all" the paraphrases (Octo draws one)
    paraphrases: Literal["chosen", "all"]
    val_source_episodes: list[int]  # held out: their episodes and sub-episodes make every dataset's val split
    export_seconds: float
    token_limit: int = OCTO_MAX_TOKENS
    token_counter: str  # TokenCounter.method
    instructions_over_limit: list[OverLimit]


@dataclass(frozen=True)
class OctoHookResult:
    mixdir: Path
    config_file: Path
    report_file: Path
    report: OctoReport

    @property
    def too_long(self) -> list[OverLimit]:
        return self.report.instructions_over_limit

    def __rich__(self) -> str:
        """What `tread hooks octo` prints to stderr after the run instructions: console markup, one line each
        (print it with soft_wrap=True)."""
        report = self.report
        lines = [
            f"RLDS {d.domain}: {d.builder_dir} ({d.episodes} episodes, {d.steps} train steps, {d.val_episodes} "
            f"episode{'s' * (d.val_episodes != 1)} and {d.val_steps} steps held out as val, {d.bytes} "
            f"bytes, weight {d.weight:.4f}; language keys {', '.join(d.language_keys)})"
            for d in report.datasets
        ]
        lines.append(
            f"written: {self.config_file}, {self.report_file} ({len(self.too_long)} instructions over "
            f"{OCTO_MAX_TOKENS} tokens by {report.token_counter}; export {report.export_seconds} s)"
        )
        return "\n".join(lines)


def _too_long(counter: TokenCounter, name: str, episodes: Sequence, keys: Sequence[str]) -> list[OverLimit]:
    found, seen = [], {}
    for e in episodes:
        for key, text in zip(keys, e.instructions, strict=False):
            n = seen.setdefault(text, counter.count(text))
            if n > OCTO_MAX_TOKENS:
                found.append(
                    OverLimit(
                        dataset=name,
                        episode=e.episode,
                        source_episode=e.source_episode,
                        segment=e.segment,
                        frames=(e.start_frame, e.end_frame),
                        key=key,
                        text=text,
                        tokens=n,
                    )
                )
    return found


def write_octo_hook(
    mixdir: str | Path,
    settings: OctoSettings = OctoSettings(),
    *,
    tokenizer: str | Path | None = None,
    image_format: str = "png",
    primary: str | None = None,
    wrist: str | None = None,
    all_paraphrases: bool = False,
) -> OctoHookResult:
    """Write the RLDS exports, the Octo config and the report for the mixture at `mixdir` (see the module doc)."""
    mixdir = Path(mixdir).absolute()
    mixture = Mixture.load(mixdir / MIXTURE_FILE, OctoHookError)
    variant = mixture.variant
    labels_path = mixture.dataset(variant).path.parent / "labels.jsonl"
    if not labels_path.is_file():
        raise OctoHookError(f"{labels_path}: the run's labels (paraphrases for {variant}) are missing")
    records: list[EpisodeLabels] = list(read_labels(labels_path).values())
    counter = t5_counter(tokenizer)

    # Everything that can be checked without TensorFlow, before anything is written.
    jobs, too_long = {}, []
    for k in mixture.domains:
        entry = mixture.dataset(k)
        root = entry.path
        if not (root / "meta" / "info.json").is_file():
            hint = "run `tread export`" if k != "D" else "the source dataset moved?"
            raise OctoHookError(f"{root}: {k} is not a LeRobot v3.0 dataset ({hint})")
        name = f"tread_{k.lower()}"
        only = None  # D_A / D_H: every episode, checked against the labels; D: the mixture's (the run's selection)
        if k == "D":
            only = {meta.index for meta in mixture.episodes_in(k, mixdir / MIXTURE_FILE, OctoHookError)}
        try:
            jobs[k] = prepare_rlds(
                root,
                name,
                k,
                records,
                labels_path=labels_path,
                primary=primary,
                wrist=wrist,
                image_format=image_format,
                only=only,
                all_paraphrases=all_paraphrases,
                origin=mixture.dataset("D").path,
            )
        except ValueError as e:  # RldsError, DatasetError, EpisodeError: already one line
            raise OctoHookError(str(e)) from None
        episodes = jobs[k].episodes
        frames = sum(e.end_frame - e.start_frame for e in episodes)
        if frames != entry.frames:
            raise OctoHookError(
                f"{mixdir / MIXTURE_FILE}: field 'datasets[{k}].frames' = {entry.frames}, but {root} "
                f"has {frames} frames in the episodes it mixes (rerun `tread mix` after `tread export`)"
            )
        too_long += _too_long(counter, name, episodes, jobs[k].spec["keys"])

    # Held out from the source episodes every dataset has, so each keeps a train and a val split.
    shared = set.intersection(*({e.source_episode for e in job.episodes} for job in jobs.values()))
    try:
        val = split_validation(shared, settings.val_fraction, settings.val_seed)
    except RldsError as e:
        raise OctoHookError(f"{mixdir / MIXTURE_FILE}: {e}") from None

    t0 = time.monotonic()
    target = mixdir / RLDS_DIR
    with staged_dir(target, RLDS_EXPORT) as stage:  # the whole rlds/ folder is replaced, or kept as it was
        try:
            built = build_rlds(list(jobs.values()), stage, val)
        except RldsError as e:
            raise OctoHookError(str(e)) from None
    seconds = time.monotonic() - t0
    results = {k: replace(r, data_dir=target) for k, r in zip(jobs, built, strict=True)}

    weights = [mixture.weights[k] for k in mixture.domains]
    kwargs_list = [_dataset_kwargs(results[k], target, jobs[k].octo_keys) for k in mixture.domains]
    config_file = mixdir / CONFIG_FILE
    write_atomic(config_file, config_source(mixdir, mixture, kwargs_list, weights, settings))
    report = OctoReport(
        mixture=mixdir / MIXTURE_FILE,
        config=config_file,
        data_dir=target,
        datasets=[OctoDataset(domain=k, **results[k].to_dict(), weight=mixture.weights[k]) for k in mixture.domains],
        sample_weights=weights,
        paraphrases="all" if all_paraphrases else "chosen",
        val_source_episodes=sorted(val),
        export_seconds=round(seconds, 2),
        token_counter=counter.method,
        instructions_over_limit=too_long,
    )
    report_file = mixdir / REPORT_FILE
    dump_json(report_file, report.model_dump(mode="json"))
    return OctoHookResult(mixdir, config_file, report_file, report)


def _dataset_kwargs(result: RldsResult, data_dir: Path, octo_keys: dict) -> dict[str, object]:
    return {
        "name": result.name,
        "data_dir": str(data_dir),
        **octo_keys,
        "action_proprio_normalization_type": "normal",
    }


def run_instructions(mixdir: Path) -> str:
    """How to run Octo on the config (templates/octo_run_instructions.txt.j2), without a final newline (print
    adds it)."""
    text = render(
        "octo_run_instructions.txt.j2", config=Path(mixdir) / CONFIG_FILE, save_dir=Path(mixdir) / "octo_runs"
    )
    return text.removesuffix("\n")


def config_source(
    mixdir: Path, mixture: Mixture, kwargs_list: list[dict], weights: list[float], s: OctoSettings
) -> str:
    """The text of octo_finetune_config.py (templates/octo_finetune_config.py.j2: values are Python literals; the
    structure follows octo's finetune_config)."""
    text = render(
        "octo_finetune_config.py.j2",
        mixdir=mixdir,
        variant=mixture.variant,
        ratio=mixture.ratio,
        run_instructions=run_instructions(mixdir),
        data_dir=str(mixdir / RLDS_DIR),
        kwargs_list=kwargs_list,
        weights=weights,
        s=s,
    )
    compile(text, str(mixdir / CONFIG_FILE), "exec")  # a syntax error here is a bug of this writer
    return text


def effective_shares(
    sample_weights: Sequence[float], num_transitions: Sequence[int], balance_weights: bool = False
) -> list[float]:
    """Octo's per-dataset frame-sampling probabilities (make_interleaved_dataset's normalisation)."""
    w = (
        [x * n for x, n in zip(sample_weights, num_transitions, strict=True)]
        if balance_weights
        else list(sample_weights)
    )
    total = math.fsum(w)
    return [x / total for x in w]
