"""D_A (task = sub-task label) and D_H (task = chosen paraphrase) as LeRobot v3.0 datasets, and D_L (D with
lerobot 0.6's language columns: the sub-tasks, plans and task rephrasings of every labelled episode)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from tread_local.config import RunConfig
from tread_local.export.language import language_rows
from tread_local.formats.lerobot_v3 import SubEpisode, write_subepisodes
from tread_local.formats.lerobot_v3.language import FrameRow, write_language_dataset
from tread_local.labels import EpisodeLabels, Segment
from tread_local.sources.base import Source

# name -> which text of a segment becomes the sub-episode's task
VARIANTS: dict[str, Callable[[Segment], str | None]] = {
    "D_A": lambda seg: seg.label,
    "D_H": lambda seg: seg.chosen,
}


@dataclass(frozen=True)
class ExportResult:
    name: str
    path: Path
    episodes: int
    frames: int
    bytes: int
    source_bytes: int

    @property
    def size_ratio(self) -> float:
        return self.bytes / self.source_bytes if self.source_bytes else 0.0

    def to_dict(self) -> dict[str, object]:
        return {**asdict(self), "path": str(self.path), "size_ratio": self.size_ratio}

    def __rich__(self) -> str:  # as `tread export` prints it
        return (
            f"{self.name}: {self.path} ({self.episodes} episodes, {self.frames} frames, {self.size_ratio:.1%} of "
            "source size)"
        )


def variant_plans(
    records: Iterable[EpisodeLabels], variants: Sequence[str] = tuple(VARIANTS)
) -> dict[str, list[SubEpisode]]:
    """Each variant's sub-episodes (one per segment of a done episode), from records in episode
    order (as labels.jsonl holds them), in one pass: the records need not be in memory."""
    plans: dict[str, list[SubEpisode]] = {variant: [] for variant in variants}
    last = -1
    for rec in records:
        assert rec.episode_index > last, f"records out of episode order at episode {rec.episode_index}"
        last = rec.episode_index
        if rec.status != "done":
            continue
        for seg in rec.segments or []:
            for variant, items in plans.items():
                task = VARIANTS[variant](seg)
                assert task, f"episode {rec.episode_index}: done but segment {seg.label!r} has no {variant} task"
                items.append(SubEpisode(rec.episode_index, seg.start_frame, seg.end_frame, task))
    return plans


def sub_episodes(records: Iterable[EpisodeLabels], variant: str) -> list[SubEpisode]:
    """One variant's sub-episodes, from records in any order."""
    return variant_plans(sorted(records, key=lambda r: r.episode_index), (variant,))[variant]


def export_datasets(
    config: RunConfig, source: Source, records: Iterable[EpisodeLabels], out: Path | None = None
) -> list[ExportResult]:
    """Write D_A and D_H for the finished episodes (records in episode order) of `source` into the run's
    output folder (atomically each).

    Their episodes point into a LeRobot v3.0 dataset's mp4 files: a v3.0 source's own, else those of its copy
    `<out>/D` (Source.d_copy).
    """
    out = out or config.output_dir
    rows: dict[int, list[FrameRow]] = {}  # D_L's, by episode

    def collected() -> Iterator[EpisodeLabels]:
        for rec in records:
            if config.export.language and rec.status == "done":
                rows[rec.episode_index] = language_rows(rec)
            yield rec

    plans = {variant: items for variant, items in variant_plans(collected()).items() if items}
    if not plans:
        return []
    root, results = source.path, []
    copy = source.d_copy(out, config.export.video_mode)
    if copy is not None:
        files = source.files()
        source_bytes = sum(f.stat().st_size for f in files)
        copy_bytes = _own_bytes(copy.root, files)
        results.append(ExportResult("D", copy.root, len(copy.source_episodes), copy.frames, copy_bytes, source_bytes))
        plans = {  # the copy leaves out episodes that cannot be in it, so its episode numbers may differ
            variant: [replace(item, source_episode=copy.index_of(item.source_episode)) for item in items]
            for variant, items in plans.items()
        }
        rows = {copy.index_of(episode): episode_rows for episode, episode_rows in rows.items()}
        root = copy.root
    for variant, items in plans.items():
        report = write_subepisodes(root, out / variant, items, video_mode=config.export.video_mode)
        results.append(
            ExportResult(
                variant, out / variant, report.episodes, report.frames, report.output_bytes, report.source_bytes
            )
        )
    if rows:
        lang = write_language_dataset(root, out / "D_L", rows, video_mode=config.export.video_mode)
        results.append(
            ExportResult("D_L", out / "D_L", lang.episodes, lang.frames, lang.output_bytes, lang.source_bytes)
        )
    return results


def _own_bytes(root: Path, source_files: Iterable[Path]) -> int:
    """Disk the files under `root` take beyond `source_files`: a hard link to one of them, or a symlink, counts 0."""
    shared = {(st.st_dev, st.st_ino) for st in (f.stat() for f in source_files)}
    stats = [p.lstat() for p in root.rglob("*") if p.is_file() and not p.is_symlink()]
    return sum(st.st_size for st in stats if (st.st_dev, st.st_ino) not in shared)
