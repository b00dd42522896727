"""`tread eval` without the command line: read a run's labels, its source and the ground truth,
evaluate, write eval.json atomically."""

from __future__ import annotations

from pathlib import Path

from tread_local.config import RunConfig
from tread_local.eval.evaluate import evaluate
from tread_local.eval.ground_truth import load_truth
from tread_local.eval.paraphrase import minilm_encoder
from tread_local.labels import LabelsError, dump_json, read_labels
from tread_local.sources import open_source

EVAL_FILE = "eval.json"


def run_eval(cfg: RunConfig, ground_truth: Path | None = None, json_out: Path | None = None, *, paraphrases: bool = True) -> tuple[dict, Path]:
    """The eval record of cfg's output folder against `ground_truth` (default: the dataset's
    ground_truth.jsonl), written to `json_out` (default: <output>/eval.json)."""
    labels_path = cfg.output_dir / "labels.jsonl"
    records = read_labels(labels_path)
    if not records:
        raise LabelsError(f"{labels_path}: no labels to evaluate")
    episodes = {ep.index: ep for ep in open_source(cfg.dataset, cfg.camera)}
    truth = load_truth(ground_truth or cfg.dataset)
    truth.check_against({i: ep.length for i, ep in episodes.items()}, cfg.dataset)
    for rec in records.values():
        if rec.episode_index not in episodes or episodes[rec.episode_index].length != rec.length:
            raise LabelsError(
                f"{labels_path}: episode {rec.episode_index} ({rec.length} frames) is not an episode of {cfg.dataset}; "
                "give the run's --dataset (or --config)"
            )
    record = evaluate(
        records,
        truth,
        lambda i: episodes[i].arrays(),
        min_segment_s=cfg.segment.min_segment_s,
        window_s=cfg.refine.window_s,
        encode=minilm_encoder() if paraphrases else None,
    )
    record = {"labels": str(labels_path), "dataset": str(cfg.dataset), **record}
    path = json_out or cfg.output_dir / EVAL_FILE
    dump_json(path, record)
    return record, path
