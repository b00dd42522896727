"""Kinematic boundary refinement (refine.kinematic): a segmentation's boundaries moved only to strong evidence.

Strong evidence is the gripper: where its command flips (grasping or releasing starts), and where the arm sets
off after holding still through such a flip (the sub-task after the grasp or release starts). Speed minima and
heading changes are left alone: they are everywhere in a slow demo, and snapping to them makes good boundaries
worse. A boundary moves to its nearest event only if that event is within the window and clearly the nearest
(every other event at least CLEAR times as far): a grasp's flip and the lift's set-off, a fraction of a second
apart, leave a boundary between them where it is. Each event takes at most one boundary (pairs are made
nearest first), and a boundary moves only if every segment keeps at least min_frames frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from tread_local.kinematics.segmenter import moving, set_off
from tread_local.kinematics.signals import Signals, gripper_changes

REFINE_RULE = "kinematic_snap"  # the repair rule of a boundary moved by refinement (labels.jsonl)
HOLD_SLACK = 2  # frames: a flip this close to a rest happened during it
CLEAR = 3.0  # a boundary moves to its nearest event only if every other event is this many times as far

Kind = Literal["gripper", "set_off"]


@dataclass(frozen=True)
class Event:
    frame: int  # the next segment would start here
    kind: Kind


@dataclass(frozen=True)
class Snap:
    boundary: int  # 1-based: boundary k is the start of segment k (0-based)
    old: int  # frame
    new: int  # frame
    kind: Kind


def events(sig: Signals, length: int) -> list[Event]:
    """The strong events of an episode (0 < frame < length), by frame: each gripper flip, and where the arm sets
    off after holding still through it (at rest within HOLD_SLACK frames of the flip)."""
    found: dict[int, Event] = {}
    flips = gripper_changes(sig)
    if sig.velocity is not None and len(sig.velocity) == length:
        on_the_move = moving(sig.velocity)
        for g in flips:
            still = np.flatnonzero(~on_the_move[max(0, g - HOLD_SLACK) : g + HOLD_SLACK + 1])
            if not len(still):
                continue  # the gripper flipped on the move: no set-off belongs to it
            rest = max(0, g - HOLD_SLACK) + int(still[0])
            start = next((t for t in range(rest + 1, length) if on_the_move[t]), None)
            if start is not None:
                (frame,) = set_off([start], sig, 1)
                if g < frame < length:
                    found[frame] = Event(frame, "set_off")
    for g in flips:
        if 0 < g < length:
            found[g] = Event(g, "gripper")
    return [found[f] for f in sorted(found)]


def refine_starts(
    starts: list[int], found: list[Event], *, fps: float, length: int, window_s: float, min_frames: int
) -> tuple[list[int], list[Snap]]:
    """A segmentation given by its segments' start frames (the first is 0) with its inner boundaries moved to the
    events within window_s (rounded to frames); returns the new start frames and the boundaries that moved."""
    window = round(window_s * fps)
    bounds = list(starts[1:])
    pairs: list[tuple[int, int, Event]] = []  # (distance, boundary, its clearly nearest event)
    for i, b in enumerate(bounds):
        ranked = sorted(found, key=lambda e: (abs(e.frame - b), e.frame))[:2]
        if not ranked or abs(ranked[0].frame - b) > window:
            continue
        d1 = abs(ranked[0].frame - b)
        if len(ranked) == 1 or abs(ranked[1].frame - b) > CLEAR * d1:
            pairs.append((d1, i, ranked[0]))
    pairs.sort(key=lambda p: (p[0], p[2].frame, p[1]))
    taken: set[int] = set()  # event frames
    snaps: list[Snap] = []
    for _, i, e in pairs:  # one per boundary
        if e.frame in taken:
            continue
        lo = bounds[i - 1] if i else 0
        hi = bounds[i + 1] if i + 1 < len(bounds) else length
        if e.frame - lo < min_frames or hi - e.frame < min_frames:
            continue
        taken.add(e.frame)
        if e.frame != bounds[i]:
            snaps.append(Snap(i + 1, bounds[i], e.frame, e.kind))
            bounds[i] = e.frame
    return [starts[0], *bounds], sorted(snaps, key=lambda s: s.boundary)
