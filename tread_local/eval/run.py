"""`tread eval` without the command line: read a run's labels, its source and the ground truth,
evaluate, write eval.json atomically."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rich.console import Console, ConsoleOptions, RenderResult
from rich.table import Table

from tread_local.atomic import dump_json
from tread_local.config import RunConfig
from tread_local.episodes import Episode
from tread_local.eval.evaluate import evaluate
from tread_local.eval.ground_truth import Truth, load_truth
from tread_local.eval.metrics import TOLERANCES_S
from tread_local.eval.paraphrase import Encoder, minilm_encoder
from tread_local.eval.tables import LABELS, num, summary_lines
from tread_local.labels import EpisodeLabels, LabelsError, read_labels
from tread_local.show import unwrapped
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


@dataclass(frozen=True)
class EvalResult:
    """An eval record and where it was written; printed, the tables and lines `tread eval` shows (print it
    with crop=False: the lines are never cut)."""

    record: dict
    path: Path

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        yield self._segmentation_table()
        for line in summary_lines(self.record):
            yield unwrapped(line)
        yield self._repairs_table()
        if (table := self._paraphrase_table()) is not None:
            yield table

    def _segmentation_table(self) -> Table:
        record = self.record
        ep = record["episodes"]
        title = f"segmentation vs {record['ground_truth']} ({ep['evaluated']} episodes)"
        taus = [f"{t:g}" for t in TOLERANCES_S]
        table = Table(
            "method",
            "parts",
            "err fr",
            "err s",
            *(f"F1@{t}" for t in taus),
            "IoU",
            title=title,
            caption="err: boundary error (frames, seconds), ordered matching; F1 at tolerance (s); IoU: ordered "
            "segment matching",
        )
        for name, m in record["methods"].items():
            table.add_row(
                LABELS.get(name, name),
                num(m["mean_parts"], ".1f"),
                num(m["boundary_error_frames"]),
                num(m["boundary_error_s"], ".3f"),
                *(num(m["f1"][t], ".3f") for t in taus),
                num(m["iou"], ".3f"),
            )
        return table

    def _repairs_table(self) -> Table:
        record = self.record
        table = Table(
            "stage", "answers", "repaired", "asked again", "share needing either", title="answers that needed repair"
        )
        for stage, c in record["repairs"].items():
            table.add_row(stage, str(c["answers"]), str(c["repaired"]), str(c["retried"]), num(c["share"], ".3f"))
        return table

    def _paraphrase_table(self) -> Table | None:
        record = self.record
        p = record["paraphrases"]
        if p is None:
            return None
        table = Table(
            show_header=False,
            title=f"paraphrases (all-MiniLM-L6-v2; {p['paraphrases']} paraphrases of {p['segments']} segments)",
        )
        rows = [
            ("fidelity: cosine to the label (mean)", num(p["fidelity"], ".3f")),
            ("diversity: pairwise cosine (mean, lower = more varied)", num(p["diversity"], ".3f")),
            ("distinct-1 / distinct-2", f"{num(p['distinct_1'], '.3f')} / {num(p['distinct_2'], '.3f')}"),
            (
                f"near-duplicate pairs (cosine >= {record['settings']['near_duplicate_cosine']:g})",
                f"{p['near_duplicate_pairs']} ({num(p['near_duplicate_share'], '.1%')})",
            ),
            ("lost the action", num(p["lost_action_share"], ".1%")),
            ("lost the object", num(p["lost_object_share"], ".1%")),
        ]
        for k, v in rows:
            table.add_row(k, v)
        return table


def run_eval(
    cfg: RunConfig,
    source: Source,
    ground_truth: Path | None = None,
    json_out: Path | None = None,
    *,
    paraphrases: bool = True,
) -> EvalResult:
    """The eval record of cfg's output folder against `ground_truth` (default: the dataset's
    ground_truth.jsonl), written to `json_out` (default: <output>/eval.json)."""
    record = evaluate_run(cfg, source, load_truth(ground_truth or cfg.dataset), paraphrases=paraphrases).record
    path = json_out or cfg.output_dir / EVAL_FILE
    dump_json(path, record)
    return EvalResult(record, path)
