"""Segmentation metrics on (predicted, true) segmentations of one episode (pure functions).

A segmentation is a list of half-open frame ranges [(start, end), ...] in time order that tile the
episode. Its *inner boundaries* are the start frames of every segment but the first (the episode's
two ends are shared by every segmentation and are not counted).

- Boundary error: predicted and true inner boundaries are paired by *ordered matching*: the
  one-to-one, order-preserving pairing of min(#pred, #true) boundaries with the least total
  absolute distance (with equal counts, simply the i-th with the i-th). The error is the mean
  absolute distance over the pairs, in frames (and seconds = frames / fps); undefined (None)
  when either side has no inner boundary. The unpaired boundaries are what the F1 penalises.
- Boundary F1 at a tolerance tau (seconds): the largest one-to-one matching of predicted to true
  inner boundaries at most tau apart (greedy in time order, which is maximal for points on a
  line); precision = matched / #pred, recall = matched / #true, F1 = 2 matched / (#pred + #true),
  which is 1.0 when both have no inner boundary (nothing to find and nothing claimed).
- Segment IoU: segments are paired by ordered matching maximising the summed IoU (equal counts:
  the i-th with the i-th); the mean IoU divides that sum by max(#pred, #true), so an extra or a
  missing segment counts as IoU 0.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import astuple, dataclass

Ranges = Sequence[tuple[int, int]]
TOLERANCES_S = (0.25, 0.5, 1.0)


def inner_boundaries(ranges: Ranges) -> list[int]:
    return [start for start, _ in ranges[1:]]


def ordered_matching(a: Sequence, b: Sequence, cost: Callable[[object, object], float]) -> list[tuple[int, int]]:
    """Index pairs (i, j), increasing in both, of min(len a, len b) pairs with the least total cost.
    Ties go to the pairing that matches earlier elements of the longer list."""
    m, n = len(a), len(b)
    if m > n:
        return [(i, j) for j, i in ordered_matching(b, a, lambda x, y: cost(y, x))]
    # best[i][j]: least cost pairing all of a[:i] into b[:j] (m <= n, so every a[i] is paired).
    inf = float("inf")
    best = [[0.0] * (n + 1)] + [[inf] * (n + 1) for _ in range(m)]
    for i in range(1, m + 1):
        for j in range(i, n + 1):
            best[i][j] = min(best[i][j - 1], best[i - 1][j - 1] + cost(a[i - 1], b[j - 1]))
    pairs, j = [], n
    for i in range(m, 0, -1):
        while best[i][j] == best[i][j - 1] and j > i:  # a[i-1] not paired with b[j-1]: prefer earlier b
            j -= 1
        pairs.append((i - 1, j - 1))
        j -= 1
    return pairs[::-1]


@dataclass(frozen=True)
class BoundaryError:
    pairs: int  # boundaries paired by ordered matching
    frames: float | None  # mean absolute distance, frames; None without pairs
    seconds: float | None


def boundary_error(pred: Ranges, true: Ranges, fps: float) -> BoundaryError:
    p, t = inner_boundaries(pred), inner_boundaries(true)
    pairs = ordered_matching(p, t, lambda x, y: abs(x - y))
    if not pairs:
        return BoundaryError(0, None, None)
    frames = sum(abs(p[i] - t[j]) for i, j in pairs) / len(pairs)
    return BoundaryError(len(pairs), frames, frames / fps)


@dataclass(frozen=True)
class BoundaryMatch:
    matched: int
    predicted: int
    true: int

    @property
    def f1(self) -> float:
        total = self.predicted + self.true
        return 1.0 if total == 0 else 2 * self.matched / total

    def __add__(self, other: BoundaryMatch) -> BoundaryMatch:
        return BoundaryMatch(self.matched + other.matched, self.predicted + other.predicted, self.true + other.true)


def boundary_match(pred: Ranges, true: Ranges, fps: float, tolerance_s: float) -> BoundaryMatch:
    p, t = inner_boundaries(pred), inner_boundaries(true)
    tol = tolerance_s * fps + 1e-9  # frames; the epsilon keeps a distance of exactly tau inside
    matched = i = j = 0
    while i < len(p) and j < len(t):
        if abs(p[i] - t[j]) <= tol:
            matched, i, j = matched + 1, i + 1, j + 1
        elif p[i] < t[j]:
            i += 1
        else:
            j += 1
    return BoundaryMatch(matched, len(p), len(t))


def iou(a: tuple[int, int], b: tuple[int, int]) -> float:
    inter = max(0, min(a[1], b[1]) - max(a[0], b[0]))
    union = max(a[1], b[1]) - min(a[0], b[0])
    return inter / union if union else 0.0


def mean_iou(pred: Ranges, true: Ranges) -> float:
    pairs = ordered_matching(pred, true, lambda x, y: -iou(x, y))
    return sum(iou(pred[i], true[j]) for i, j in pairs) / max(len(pred), len(true))


def uniform_ranges(length: int, parts: int) -> list[tuple[int, int]]:
    """`parts` contiguous ranges of (nearly) equal length: boundaries at round(k * length / parts)."""
    parts = max(1, min(parts, length))
    bounds = [round(k * length / parts) for k in range(parts + 1)]
    return list(itertools.pairwise(bounds))


def ranges_from_boundaries(bounds: Sequence[int], length: int) -> list[tuple[int, int]]:
    edges = [0, *sorted(bounds), length]
    return list(itertools.pairwise(edges))


@dataclass(frozen=True)
class RefineEffect:
    """What refining a segmentation did to its boundaries, each judged against the true boundary it is paired
    with (ordered matching of the unrefined boundaries); unpaired boundaries are not judged."""

    paired: int
    moved: int  # of the paired
    better: int  # moved closer to its true boundary
    worse: int  # moved farther from it

    def __add__(self, other: RefineEffect) -> RefineEffect:
        return RefineEffect(*(a + b for a, b in zip(astuple(self), astuple(other), strict=True)))

    @property
    def worse_share(self) -> float | None:
        """Of the paired boundaries, the share refinement made worse."""
        return self.worse / self.paired if self.paired else None


def refinement_effect(before: Ranges, after: Ranges, true: Ranges) -> RefineEffect:
    """`after` is `before` refined (the same number of segments)."""
    b, a, t = inner_boundaries(before), inner_boundaries(after), inner_boundaries(true)
    if len(a) != len(b):
        raise ValueError(f"refinement changed the number of boundaries: {len(b)} -> {len(a)}")
    pairs = ordered_matching(b, t, lambda x, y: abs(x - y))
    moved = [(abs(a[i] - t[j]), abs(b[i] - t[j])) for i, j in pairs if a[i] != b[i]]
    return RefineEffect(len(pairs), len(moved), sum(n < o for n, o in moved), sum(n > o for n, o in moved))
