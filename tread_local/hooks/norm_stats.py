"""``tread stats``: openpi's norm_stats.json for any LeRobot v3.0 dataset, recomputed exactly.

Datasets that tread-local writes get the file when they are written (the v3.0 writer's ``finish``);
this recomputes it from the data parquet for any other dataset, e.g. one whose ``meta/stats.json``
quantiles are lerobot's histogram approximations. The layout and how it differs from openpi's own
``compute_norm_stats`` are described in ``tread_local.formats.openpi_norm``. The data files are
streamed in batches (``tread_local.formats.stats``), so memory does not grow with the dataset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console, ConsoleOptions, RenderResult
from rich.table import Table

from tread_local.atomic import write_atomic
from tread_local.formats.features import either, feature_for
from tread_local.formats.lerobot_v3 import DatasetError, LeRobotV3Dataset
from tread_local.formats.openpi_norm import NORM_STATS_FILE, OPENPI_ROLES, NormStats, openpi_features, serialize
from tread_local.formats.stats import moments_of, quantiles
from tread_local.show import unwrapped


def compute_norm_stats(root: str | Path) -> dict[str, NormStats]:
    """{openpi key: NormStats} over every frame of every episode of the LeRobot v3.0 dataset at `root`."""
    dataset = LeRobotV3Dataset(root)
    keys = openpi_features(dataset.numeric_keys)
    if keys is None:
        lacking = [either(role) for role in OPENPI_ROLES.values() if feature_for(role, dataset.numeric_keys) is None]
        raise DatasetError(
            f"{dataset.root / 'meta/info.json'}: field 'features': no numeric feature {' nor '.join(lacking)} "
            f"(numeric features: {', '.join(dataset.numeric_keys) or 'none'})"
        )
    if not dataset.episodes:
        raise DatasetError(f"{dataset.root}: no episodes, so no normalisation stats")
    features = list(dict.fromkeys(keys.values()))
    frames = sum(meta.length for meta in dataset.episodes)
    moments = moments_of(dataset.feature_batches(features))
    for feature in features:
        found = moments[feature].count if feature in moments else 0
        if found != frames:
            raise DatasetError(
                f"{dataset.root}: field {feature!r}: {found} frames in the data files, "
                f"but the episodes' field 'length' adds up to {frames}"
            )
        if found and not all(np.isfinite(v).all() for v in (moments[feature].minimum, moments[feature].maximum)):
            raise DatasetError(f"{dataset.root}: field {feature!r}: NaN or infinite values, so no normalisation stats")
        if found < 2:
            raise DatasetError(
                f"{dataset.root}: field {feature!r}: need at least 2 frames for normalisation stats, got {found}"
            )
    exact = quantiles(lambda: dataset.feature_batches(features), moments)
    return {key: NormStats.from_stats(moments[feature].stats() | exact[feature]) for key, feature in keys.items()}


@dataclass(frozen=True)
class NormStatsFile:
    """A norm_stats.json written: where, its stats, and the dataset feature each openpi key was read from."""

    path: Path
    stats: dict[str, NormStats]
    sources: dict[str, str]  # openpi key -> the dataset's feature

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        sources = ", ".join(f"{k} = {v}" for k, v in self.sources.items())
        yield unwrapped(f"{self.path} ({self.stats['state'].count} frames; {sources})")
        yield self._table()

    def _table(self) -> Table:
        table = Table("key", "dim", "mean", "std", "q01", "q99")
        for key, s in self.stats.items():
            for i in range(len(s.mean)):
                table.add_row(key, str(i), *(f"{float(getattr(s, n)[i]):.6g}" for n in ("mean", "std", "q01", "q99")))
        return table


def write_norm_stats(root: str | Path, out: str | Path | None = None) -> NormStatsFile:
    """Compute the stats of the dataset at `root` and write them atomically to `out`
    (default `<root>/norm_stats.json`)."""
    stats = compute_norm_stats(root)
    path = Path(out) if out is not None else Path(root) / NORM_STATS_FILE
    write_atomic(path, serialize(stats))
    return NormStatsFile(path, stats, openpi_features(LeRobotV3Dataset(root).numeric_keys) or {})
