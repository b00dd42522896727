"""Optimal change points of a multivariate signal under a piecewise-constant model (pure functions).

A segmentation of frames [0, T) into parts costs the sum over its segments of the squared distances of the
segment's feature vectors to their mean (the L2 cost, i.e. a Gaussian likelihood with unit variance); every
segment holds at least `min_frames` frames. `optimal_partitions` finds, by dynamic programming, the least-cost
segmentation into exactly k parts for every k up to a bound (O(k T^2 d) time, O(k T) memory: the segment costs
ending at frame b are computed from prefix sums when b is reached, never stored as a T x T table);
`Partitions.best` chooses the count that minimises cost + penalty * (k - 1) among them (the penalised-likelihood
criterion of optimal partitioning). Boundaries are the start frames of every segment but the first.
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


def optimal_partitions(features: np.ndarray, max_parts: int, min_frames: int) -> Partitions:
    """The least-cost segmentations of (T, d) features into 1 .. max_parts parts of >= min_frames frames each."""
    t = len(features)
    x = np.asarray(features, dtype=np.float64).reshape(t, -1)
    min_frames, parts = max(1, min_frames), max(1, max_parts)
    s1 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])  # s1[b]: sum of frames [0, b)
    s2 = np.concatenate([[0.0], np.cumsum((x**2).sum(axis=1))])
    best = np.full((parts, t + 1), np.inf)  # best[k - 1, b]: least cost of [0, b) in k parts
    back = np.zeros((parts, t + 1), dtype=np.int64)  # back[k - 1, b]: where its last part starts
    for b in range(min_frames, t + 1):
        a = np.arange(b - min_frames + 1)  # the last part [a, b) holds at least min_frames frames
        cost = np.maximum((s2[b] - s2[a]) - ((s1[b] - s1[a]) ** 2).sum(axis=1) / (b - a), 0.0)
        best[0, b] = cost[0]
        if parts > 1:
            total = best[:-1, a] + cost  # [k - 2, a]: k-1 parts in [0, a), the last in [a, b)
            arg = np.argmin(total, axis=1)
            best[1:, b] = total[np.arange(parts - 1), arg]
            back[1:, b] = arg
    costs, bounds = [], []
    for k in range(1, parts + 1):
        costs.append(float(best[k - 1, t]))
        cuts, b = [], t
        if np.isfinite(best[k - 1, t]):
            for j in range(k - 1, 0, -1):
                b = int(back[j, b])
                cuts.append(b)
        bounds.append(sorted(cuts))
    return Partitions(costs, bounds)
