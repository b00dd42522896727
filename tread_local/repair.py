"""Seconds -> frames, and the written rules that turn a stage-2 answer into usable frame ranges.

Output ranges are half-open [start, end) frame indices that tile the episode: ordered,
contiguous, non-overlapping, each at least `min_frames` long, first start 0, last end `length`.
Every rule that changes the answer is recorded as a `Repair`, so the labels say what was done.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict


class Repair(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rule: str  # clamped | swapped | reordered | overlap_split | gap_split | extended | dropped_sliver
    subtask: int  # 0-based position in the plan of the sub-task the rule touched
    detail: str


class RepairRejected(ValueError):
    """No valid segmentation can be made (e.g. the episode is shorter than one minimum segment)."""


@dataclass(frozen=True)
class FrameRange:
    subtask: int  # 0-based position in the plan
    start: int  # inclusive frame index
    end: int  # exclusive frame index


def seconds_to_frame(t: float, fps: float, length: int) -> int:
    """The frame boundary nearest to time t (boundary b separates frame b-1 from frame b)."""
    return min(max(int(round(t * fps)), 0), length)


def frame_to_seconds(frame: int, fps: float) -> float:
    return frame / fps


def repair_segments(
    times: list[tuple[float, float]], *, fps: float, length: int, min_frames: int
) -> tuple[list[FrameRange], list[Repair]]:
    """Turn answered (start, end) seconds per sub-task (plan order) into tiling frame ranges.

    Rules, in order: clamp times to [0, duration]; swap start/end given backwards; if the
    sub-tasks are not in time order, sort the intervals by start and keep the plan order of the
    labels (the plan is the sequence, the answer only places boundaries); split overlaps and gaps
    between neighbours at their midpoint; extend the first and last to the episode's ends; drop
    sub-tasks shorter than `min_frames`, giving their frames to the previous sub-task (the next one
    for the first).
    """
    if not times:
        raise RepairRejected("no segments in the answer")
    if fps <= 0 or length <= 0:
        raise RepairRejected(f"episode has no frames to segment (length {length}, fps {fps})")
    if length < min_frames:
        raise RepairRejected(f"episode has {length} frames, fewer than one minimum segment ({min_frames})")
    duration = length / fps
    repairs: list[Repair] = []

    spans: list[tuple[float, float]] = []
    for i, (s, e) in enumerate(times):
        cs, ce = min(max(s, 0.0), duration), min(max(e, 0.0), duration)
        if (cs, ce) != (s, e):
            repairs.append(Repair(rule="clamped", subtask=i, detail=f"({s}, {e}) -> ({cs}, {ce}) s"))
        if ce < cs:
            repairs.append(Repair(rule="swapped", subtask=i, detail=f"end {ce} s before start {cs} s"))
            cs, ce = ce, cs
        spans.append((cs, ce))

    ordered = sorted(spans, key=lambda se: (se[0], se[1]))
    if ordered != spans:
        repairs.append(Repair(rule="reordered", subtask=0, detail=f"intervals sorted by start: {spans} -> {ordered}"))
        spans = ordered

    # Boundary k separates sub-task k-1 from sub-task k (seconds); 0 and duration close the ends.
    bounds = [0.0]
    for k in range(1, len(spans)):
        prev_end, start = spans[k - 1][1], spans[k][0]
        if start != prev_end:
            rule = "overlap_split" if start < prev_end else "gap_split"
            repairs.append(Repair(rule=rule, subtask=k, detail=f"end {prev_end} s / start {start} s -> {(prev_end + start) / 2} s"))
        bounds.append(max((prev_end + start) / 2, bounds[-1]))
    bounds.append(duration)
    if spans[0][0] != 0.0:
        repairs.append(Repair(rule="extended", subtask=0, detail=f"start {spans[0][0]} s -> 0 s"))
    if spans[-1][1] != duration:
        repairs.append(Repair(rule="extended", subtask=len(spans) - 1, detail=f"end {spans[-1][1]} s -> {duration} s"))

    frames = [seconds_to_frame(b, fps, length) for b in bounds]
    frames[0], frames[-1] = 0, length
    ranges = [FrameRange(k, frames[k], frames[k + 1]) for k in range(len(spans))]

    # Drop slivers, shortest first, until every range is long enough; length >= min_frames
    # guarantees at least one range survives (the last one holds everything).
    while len(ranges) > 1:
        short = [r for r in ranges if r.end - r.start < min_frames]
        if not short:
            break
        victim = min(short, key=lambda r: (r.end - r.start, r.subtask))
        j = ranges.index(victim)
        repairs.append(
            Repair(rule="dropped_sliver", subtask=victim.subtask, detail=f"{victim.end - victim.start} frames < {min_frames}")
        )
        if j > 0:
            prev = ranges[j - 1]
            ranges[j - 1] = FrameRange(prev.subtask, prev.start, victim.end)
        else:
            nxt = ranges[1]
            ranges[1] = FrameRange(nxt.subtask, victim.start, nxt.end)
        del ranges[j]
    return ranges, repairs
