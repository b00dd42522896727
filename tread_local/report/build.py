"""`tread report` without the command line: a static HTML report of a run, one folder that opens
from disk (file://) with nothing fetched from a network.

Layout of the report folder:
    index.html                  overview: eval metrics, plots, the episode table (paged in the browser)
    episodes.js                 the table's rows (one small record per episode; a script, since
                                file:// pages may not fetch JSON)
    episodes/episode_NNNNNN.html  one page per episode: film strip, timeline, paraphrases, repairs
    media/episode_NNNNNN/sKK.jpg  the first frame of segment KK; sKK.mp4 its preview
    plots/*.svg                 matplotlib plots
    eval.json                   the eval record the metrics were read from (eval/evaluate.py)
    report.json                 what was built (marks the folder as a report: only such a folder is replaced)
The folder is built beside its destination and renamed into place (tread_local.atomic.staged_dir),
so a reader sees the old report or the complete new one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jinja2

from tread_local.atomic import FolderKind, check_replaceable, staged_dir
from tread_local.config import RunConfig
from tread_local.episodes import Episode, EpisodeError
from tread_local.errors import TreadError
from tread_local.eval.ground_truth import GROUND_TRUTH_FILE, Truth, load_truth
from tread_local.eval.metrics import TOLERANCES_S
from tread_local.eval.paraphrase import Encoder, score_segment
from tread_local.eval.run import evaluate_run
from tread_local.eval.tables import LABELS, num, summary_lines
from tread_local.labels import EpisodeLabels
from tread_local.repair import seconds_to_frame
from tread_local.report import plots
from tread_local.report.media import (
    DEFAULT_MEDIA,
    MediaSettings,
    SegmentMedia,
    episode_media,
)
from tread_local.sources import run_camera
from tread_local.sources.base import Source

REPORT_MARK = "report.json"
REPORT = FolderKind("a tread report", (REPORT_MARK,))  # what `tread report` replaces
TEMPLATES = Path(__file__).parent / "templates"


class ReportError(TreadError, ValueError):
    """Bad input for a report (one line)."""


@dataclass(frozen=True)
class ReportResult:
    path: Path  # the report folder
    index: Path  # its index.html
    episodes: int
    files: int
    bytes: int
    seconds: float
    media_errors: dict[int, str] = field(default_factory=dict)  # episode -> why its frames are missing

    def __rich__(self) -> str:
        """What `tread report` prints: console markup, one line each (print it with soft_wrap=True)."""
        warnings = [
            f"[yellow]warning:[/yellow] episode {i}: no pictures: {why}" for i, why in self.media_errors.items()
        ]
        return "\n".join(
            [
                *warnings,
                f"report: {self.index} ({self.episodes} episodes, {self.files} files, {self.bytes} bytes, "
                f"{self.seconds:.1f} s); open it in a browser from disk",
            ]
        )


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=jinja2.select_autoescape(["html"]),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = num
    return env


def _track(ranges: Sequence[Sequence[int]], length: int, labels: Sequence[str]) -> list[dict]:
    """Segments as left offset and width in percent of the episode (a range given backwards is drawn forwards)."""
    out = []
    for k, ((a, b), label) in enumerate(zip(ranges, labels, strict=True)):
        s, e = sorted((a, b))
        out.append(
            {"k": k, "left": 100 * s / length, "width": 100 * (e - s) / length, "title": f"{k + 1}. {label} [{a}, {b})"}
        )
    return out


def _timeline(rec: EpisodeLabels, ev: dict | None, truth: Truth | None) -> list[dict]:
    """Rows of the timeline: each a name and its segments as shares of the episode."""
    rows = []
    if rec.segments:
        rows.append(
            {
                "name": "predicted",
                "segments": _track(
                    [(s.start_frame, s.end_frame) for s in rec.segments], rec.length, [s.label for s in rec.segments]
                ),
            }
        )
    if rec.answered_times and rec.plan:
        frames = [
            (seconds_to_frame(a, rec.fps, rec.length), seconds_to_frame(b, rec.fps, rec.length))
            for a, b in rec.answered_times
        ]
        rows.append(
            {
                "name": "as answered",
                "segments": _track(frames, rec.length, [*rec.plan, *[""] * len(frames)][: len(frames)]),
            }
        )
    if ev is not None and ev["methods"]["vlm_refined"]["ranges"] != ev["methods"]["vlm"]["ranges"]:
        refined = ev["methods"]["vlm_refined"]["ranges"]
        rows.append(
            {
                "name": "VLM+refine",
                "segments": _track(refined, rec.length, [f"segment {k + 1}" for k in range(len(refined))]),
            }
        )
    if truth is not None and rec.episode_index in truth.episodes:
        gt = truth.episodes[rec.episode_index]
        if gt.length == rec.length:
            rows.append(
                {"name": "ground truth", "segments": _track(gt.ranges, rec.length, [s.label for s in gt.segments])}
            )
    return rows


def _strip(
    rec: EpisodeLabels, ranges: Sequence[tuple[int, int]], shots: Sequence[SegmentMedia], encode: Encoder | None
) -> list[dict]:
    """The film strip: per segment (or the whole episode, when it has none) its frames, pictures,
    paraphrases and their scores (eval/paraphrase.py, as `tread eval` computes them)."""
    out = []
    for k, (start, end) in enumerate(ranges):
        seg = rec.segments[k] if rec.segments else None
        scores = score_segment(seg.label, seg.paraphrases, encode) if seg and seg.paraphrases and encode else None
        out.append(
            {
                "k": k,
                "label": seg.label if seg else "(whole episode)",
                "start": start,
                "end": end,
                "start_s": start / rec.fps,
                "end_s": end / rec.fps,
                "still": shots[k].still if shots else None,
                "preview": shots[k].preview if shots else None,
                "paraphrases": seg.paraphrases if seg else [],
                "chosen": seg.chosen if seg else None,
                "scores": asdict(scores) if scores else None,
            }
        )
    return out


def _row(rec: EpisodeLabels, ev: dict | None, media: list[SegmentMedia], page: str) -> dict:
    """The overview table's record of one episode (short keys: thousands of them are in episodes.js)."""
    vlm = ev["methods"]["vlm"] if ev else None
    return {
        "i": rec.episode_index,
        "task": rec.instruction,
        "status": rec.status,
        "stage": rec.failed_stage,
        "n": len(rec.segments or []),
        "err": vlm["boundary_error_s"] if vlm else None,
        "iou": vlm["iou"] if vlm else None,
        "rep": len(rec.repairs),
        "img": media[0].still if media else None,
        "href": page,
    }


def build_report(
    records: Mapping[int, EpisodeLabels],
    episodes: Mapping[int, Episode],
    record: dict,
    out: Path,
    *,
    camera: str,
    truth: Truth | None = None,
    encode: Encoder | None = None,
    media: MediaSettings = DEFAULT_MEDIA,
    title: str = "tread report",
) -> ReportResult:
    """Write the report of `records` (labels), `episodes` (their source) and `record` (the eval
    record of the two) into `out`."""
    t0 = time.perf_counter()
    out = Path(out)
    check_replaceable(out, REPORT, "give another --report-dir")
    env = _environment()
    per_episode = {e["episode_index"]: e for e in record["per_episode"]}
    order = sorted(records)
    pages = {i: f"episodes/{episodes[i].key}.html" for i in order}
    rows, media_errors = [], {}
    with staged_dir(out, REPORT) as stage:
        (stage / "episodes").mkdir()
        (stage / "plots").mkdir()
        episode_tpl = env.get_template("episode.html")
        for n, i in enumerate(order):
            rec, ep, ev = records[i], episodes[i], per_episode.get(i)
            ranges = [(s.start_frame, s.end_frame) for s in rec.segments] if rec.segments else [(0, ep.length)]
            try:
                shots = episode_media(ep, camera, ranges, stage / "media" / ep.key, f"media/{ep.key}", media)
            except EpisodeError as e:
                shots, media_errors[i] = [], str(e)
            html = episode_tpl.render(
                title=title,
                rec=rec,
                ev=ev,
                strip=_strip(rec, ranges, shots, encode),
                timeline=_timeline(rec, ev, truth),
                camera=camera,
                media_error=media_errors.get(i),
                labels=LABELS,
                preview_fps=f"{media.preview_max_fps:g}",
                taus=[f"{t:g}" for t in TOLERANCES_S],
                prev=pages[order[n - 1]].removeprefix("episodes/") if n else None,
                next=pages[order[n + 1]].removeprefix("episodes/") if n + 1 < len(order) else None,
            )
            (stage / pages[i]).write_text(html)
            rows.append(_row(rec, ev, shots, pages[i]))
        plots.boundary_error_histogram(record, stage / "plots" / plots.PLOTS["boundary_error"])
        plots.segments_histogram(
            list(records.values()),
            [e["true_parts"] for e in record["per_episode"]],
            stage / "plots" / plots.PLOTS["segments"],
        )
        (stage / "episodes.js").write_text(
            "window.TREAD_EPISODES = " + json.dumps(rows, ensure_ascii=False, separators=(",", ":")) + ";\n"
        )
        (stage / "eval.json").write_text(json.dumps(record, indent=2) + "\n")
        statuses = {s: sum(r["status"] == s for r in rows) for s in ("done", "failed", "pending")}
        (stage / "index.html").write_text(
            env.get_template("overview.html").render(
                title=title,
                record=record,
                labels=LABELS,
                taus=[f"{t:g}" for t in TOLERANCES_S],
                statuses=statuses,
                summary=summary_lines(record) if record["ground_truth"] else [],
                plots=plots.PLOTS,
                camera=camera,
                media_errors=media_errors,
            )
        )
        files = [p for p in stage.rglob("*") if p.is_file()]
        size = sum(p.stat().st_size for p in files)
        (stage / REPORT_MARK).write_text(
            json.dumps(
                {
                    "labels": record.get("labels"),
                    "dataset": record.get("dataset"),
                    "episodes": len(rows),
                    "camera": camera,
                    "media": asdict(media),
                    "files": len(files) + 1,
                    "bytes": size,
                },
                indent=2,
            )
            + "\n"
        )
    return ReportResult(
        out, out / "index.html", len(rows), len(files) + 1, size, time.perf_counter() - t0, media_errors
    )


def _truth(dataset: Path, ground_truth: Path | None) -> Truth | None:
    """The given ground truth, else the dataset's ground_truth.jsonl when it has one."""
    return (
        None
        if ground_truth is None and not (dataset / GROUND_TRUTH_FILE).is_file()
        else load_truth(ground_truth or dataset)
    )


def report_run(
    cfg: RunConfig,
    source: Source,
    report_dir: Path | None = None,
    ground_truth: Path | None = None,
    *,
    paraphrases: bool = True,
    media: MediaSettings = DEFAULT_MEDIA,
) -> ReportResult:
    """The report of cfg's output folder (default destination: <output>/report) over its `source`, with the metrics of
    `tread eval` against `ground_truth` (default: the dataset's ground_truth.jsonl, if it has one)."""
    labels_path = cfg.output_dir / "labels.jsonl"
    if not labels_path.is_file():
        raise ReportError(f"{labels_path}: no labels.jsonl (relabel first, or give the run's --output)")
    out = Path(report_dir) if report_dir is not None else cfg.output_dir / "report"
    check_replaceable(out, REPORT, "give another --report-dir")  # before the metrics' embedding model loads
    truth = _truth(cfg.dataset, ground_truth)
    run = evaluate_run(cfg, source, truth, paraphrases=paraphrases)
    records, episodes, record = run.records, run.episodes, run.record
    camera = run_camera(cfg, episodes.values())
    return build_report(
        records,
        episodes,
        record,
        out,
        camera=camera,
        truth=truth,
        encode=run.encode,
        media=media,
        title=f"tread report: {cfg.output_dir.name}",
    )
