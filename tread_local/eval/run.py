"""`tread eval` without the command line: read a run's labels, its source and the ground truth,
evaluate, write eval.json atomically."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tread_local.atomic import dump_json
from tread_local.config import RunConfig
from tread_local.episodes import Episode
from tread_local.eval.evaluate import evaluate
from tread_local.eval.ground_truth import Truth, load_truth
from tread_local.eval.paraphrase import Encoder, minilm_encoder
from tread_local.labels import EpisodeLabels, LabelsError, read_labels
from tread_local.sources.base import Source

EVAL_FILE = "eval.json"


@dataclass(frozen=True)
class EvaluatedRun:
    """A run's labels, its source episodes and their eval record (what `tread eval` writes)."""

    records: dict[int, EpisodeLabels]
    episodes: dict[int, Episode]  # the source's, by index
    record: dict  # the eval record, with the labels' and dataset's paths first
    encode: Encoder | None  # the paraphrase encoder the record was scored with


def evaluate_run(cfg: RunConfig, source: Source, truth: Truth | None, *, paraphrases: bool) -> EvaluatedRun:
    """Read cfg's labels.jsonl and its source's episodes, check they belong together (and to `truth`), and
    evaluate; without ground truth only the label-side metrics are scored (`ground_truth`: None)."""
    labels_path = cfg.output_dir / "labels.jsonl"
    records = read_labels(labels_path)
    if not records:
        raise LabelsError(f"{labels_path}: no labels to evaluate")
    episodes = {ep.index: ep for ep in source.episodes(cfg.camera, cfg.output_dir)}
    if truth is not None:
        truth.check_against({i: ep.length for i, ep in episodes.items()}, cfg.dataset)
    for rec in records.values():
        if rec.episode_index not in episodes or episodes[rec.episode_index].length != rec.length:
            raise LabelsError(
                f"{labels_path}: episode {rec.episode_index} ({rec.length} frames) is not an episode of {cfg.dataset}; "
                "give the run's --dataset (or --config)"
            )
    encode = minilm_encoder() if paraphrases else None
    record = evaluate(
        records,
        truth or Truth(Path(), {}, {}),
        lambda i: episodes[i].arrays(),
        min_segment_s=cfg.segment.min_segment_s,
        window_s=cfg.refine.window_s,
        layout=cfg.refine.state,
        encode=encode,
    )
    record = {"labels": str(labels_path), "dataset": str(cfg.dataset), **record}
    if truth is None:
        record["ground_truth"] = None
    return EvaluatedRun(records, episodes, record, encode)


def run_eval(
    cfg: RunConfig,
    source: Source,
    ground_truth: Path | None = None,
    json_out: Path | None = None,
    *,
    paraphrases: bool = True,
) -> tuple[dict, Path]:
    """The eval record of cfg's output folder against `ground_truth` (default: the dataset's
    ground_truth.jsonl), written to `json_out` (default: <output>/eval.json)."""
    record = evaluate_run(cfg, source, load_truth(ground_truth or cfg.dataset), paraphrases=paraphrases).record
    path = json_out or cfg.output_dir / EVAL_FILE
    dump_json(path, record)
    return record, path
