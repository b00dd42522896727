"""Optimal change points of a multivariate signal under a piecewise-constant model (pure functions).

A segmentation of frames [0, T) into parts costs the sum over its segments of the squared distances of the
segment's feature vectors to their mean (the L2 cost, i.e. a Gaussian likelihood with unit variance); every
segment holds at least `min_frames` frames. `optimal_partitions` finds, by dynamic programming, the least-cost
segmentation into exactly k parts for every k up to a bound (O(k T^2)); `penalised` chooses the count that
minimises cost + penalty * (k - 1) among them (the penalised-likelihood criterion of optimal partitioning).
Boundaries are the start frames of every segment but the first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Partitions:
    costs: list[float]  # costs[k - 1]: the least cost with k parts (inf where k parts cannot fit)
    bounds: list[list[int]]  # bounds[k - 1]: its inner boundaries, increasing

    def best(self, penalty: float) -> list[int]:
        """The boundaries of the count minimising cost + penalty * (count - 1); ties: the fewer parts."""
        scores = [c + penalty * k for k, c in enumerate(self.costs)]
        return self.bounds[int(np.argmin(scores))]


def _segment_costs(features: np.ndarray) -> np.ndarray:
    """cost[a, b] for 0 <= a < b <= T: the L2 cost of the segment [a, b) (inf for a >= b)."""
    t = len(features)
    s1 = np.concatenate([np.zeros((1, features.shape[1])), np.cumsum(features, axis=0)])
    s2 = np.concatenate([[0.0], np.cumsum((features**2).sum(axis=1))])
    a, b = np.arange(t + 1)[:, None], np.arange(t + 1)[None, :]
    n = np.maximum(b - a, 1)
    norms = (s1**2).sum(axis=1)
    between = norms[None, :] + norms[:, None] - 2 * (s1 @ s1.T)  # |s1[b] - s1[a]|^2, in (T+1)^2 memory
    cost = (s2[None, :] - s2[:, None]) - between / n
    return np.where(b > a, np.maximum(cost, 0.0), np.inf)


def optimal_partitions(features: np.ndarray, max_parts: int, min_frames: int) -> Partitions:
    """The least-cost segmentations of (T, d) features into 1 .. max_parts parts of >= min_frames frames each."""
    t = len(features)
    min_frames = max(1, min_frames)
    cost = _segment_costs(np.asarray(features, dtype=np.float64).reshape(t, -1))
    short = np.arange(t + 1)[None, :] - np.arange(t + 1)[:, None] < min_frames
    cost[short] = np.inf
    best = cost[0].copy()  # best[b]: least cost of [0, b) in k parts (k = 1 here)
    back: list[np.ndarray] = []
    costs, bounds = [float(best[t])], [[]]
    for _ in range(2, max_parts + 1):
        total = best[:, None] + cost  # [a, b]: k-1 parts in [0, a), one in [a, b)
        arg = np.argmin(total, axis=0)
        best = total[arg, np.arange(t + 1)]
        back.append(arg)
        costs.append(float(best[t]))
        cuts, b = [], t
        for step in reversed(back):
            b = int(step[b])
            cuts.append(b)
        bounds.append(sorted(cuts) if np.isfinite(best[t]) else [])
    return Partitions(costs, bounds)
