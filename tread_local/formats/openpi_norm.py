"""openpi's normalisation stats file (``norm_stats.json``), written next to every LeRobot v3.0 dataset.

openpi normalises ``state`` and ``actions`` with per-dimension stats it stores as
``<assets>/<repo_id>/norm_stats.json``. Its layout (``openpi.shared.normalize``: ``NormStats`` is a
pydantic dataclass ``mean, std, q01, q99``; ``serialize_json`` dumps ``_NormStatsDict(norm_stats=...)``
with ``indent=2``; the keys are the ``["state", "actions"]`` of ``scripts/compute_norm_stats.py``)::

    {"norm_stats": {"state":   {"mean": [...], "std": [...], "q01": [...], "q99": [...]},
                    "actions": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}}}

``openpi.shared.normalize.load(<dataset>)`` reads the file written here. ``state`` comes from the
dataset's ``observation.state``, ``actions`` from ``action``: the LeRobot names of the features
openpi's LIBERO-style repack transforms map to ``state`` / ``actions`` (or from ``state`` / ``actions``
themselves in a dataset that uses openpi's names: ``tread_local.formats.features``).

How the numbers differ from openpi's ``compute_norm_stats``:

* **Quantiles.** openpi's ``RunningStats`` keeps, per dimension, a 5000-bin histogram over
  [min - 1e-10, max + 1e-10] (re-binned whenever a batch widens the range) and reports as q-quantile
  the *left edge* of the first bin whose cumulative count reaches q * count. That is an
  approximation within about one bin width, (max - min) / 5000, of the true quantile (more after
  re-binning, which moves counts to bin edges), and biased low. Here q01 / q99 are exact:
  ``numpy.quantile`` with linear interpolation over every frame, the same values as the q01 / q99
  of ``meta/stats.json``.
* **Mean and std.** Both are population stats over frames (openpi: running mean and mean of squares,
  std = sqrt(max(E[x^2] - E[x]^2, 0))). Here they are computed in float64 in one pass over all
  frames, so they agree with openpi's up to float rounding.
* **What is counted.** openpi iterates its training data loader after the data transforms: every
  sample's ``actions`` is an action chunk of ``action_horizon`` steps (padded at episode ends by
  repeating the last action), so each action is counted about ``action_horizon`` times and the last
  ones of each episode more often; the last partial batch (``len(dataset) % batch_size`` frames) is
  dropped; transforms such as delta actions change the values. Here every frame's state and action
  is counted once, as stored. For datasets with no delta-action transform the difference is small
  (the episode-end weighting); for a config with delta actions, run openpi's own script.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from tread_local.formats.features import Role, feature_for

NORM_STATS_FILE = "norm_stats.json"
OPENPI_ROLES: dict[str, Role] = {"state": "state", "actions": "action"}  # openpi key -> the feature's role
STAT_NAMES = ("mean", "std", "q01", "q99")


@dataclass(frozen=True)
class NormStats:
    """openpi's NormStats for one key: per-dimension arrays of shape (dim,)."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    count: int  # frames used (not part of openpi's file)

    @classmethod
    def from_stats(cls, stats: Mapping[str, np.ndarray]) -> NormStats:
        """From one feature's meta/stats.json entry (exact stats: mean, std, q01, q99, count)."""
        return cls(
            *(np.asarray(stats[name], dtype=np.float64).reshape(-1) for name in STAT_NAMES),
            int(np.asarray(stats["count"]).reshape(-1)[0]),
        )

    def as_json(self) -> dict[str, list[float]]:
        return {name: getattr(self, name).astype(float).tolist() for name in STAT_NAMES}


def openpi_features(features: Collection[str]) -> dict[str, str] | None:
    """{openpi key: the feature it is computed from} among a dataset's numeric features; None when the
    dataset lacks the state or the action (then openpi's keys do not apply to it)."""
    found = {key: feature_for(role, features) for key, role in OPENPI_ROLES.items()}
    return None if None in found.values() else {key: str(feature) for key, feature in found.items()}


def openpi_norm_stats(features: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, NormStats] | None:
    """{openpi key: NormStats} from dataset-level stats per LeRobot feature; None when the dataset
    lacks one of the features (then openpi's keys do not apply to it)."""
    keys = openpi_features(features)
    return None if keys is None else {key: NormStats.from_stats(features[f]) for key, f in keys.items()}


def serialize(stats: Mapping[str, NormStats]) -> str:
    """openpi's serialised layout: {"norm_stats": {key: {"mean", "std", "q01", "q99"}}}, indent 2."""
    return json.dumps({"norm_stats": {k: s.as_json() for k, s in stats.items()}}, indent=2) + "\n"
