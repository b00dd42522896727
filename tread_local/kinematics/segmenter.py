"""The kinematic segmenter: sub-task boundaries from the robot's own signals, by penalised change-point detection.

Features per frame (signals.py), each of unit scale:
- heading: the end effector's direction of motion (unit velocity), held through rests (speed at most
  REST_FRACTION of the episode's peak): a sub-task is a move with one purpose (over the object, down to it,
  up, across), and a pause belongs to the move before it, so the next sub-task starts where the arm sets off;
- gripper command (+1 close, -1 open), weighted GRIPPER_WEIGHT: grasping and releasing start where it flips;
- carrying: the fingers are commanded closed yet held apart (an object between them), weighted GRIPPER_WEIGHT;
  the heading is weighted CARRY_WEIGHT while carrying and 1 / CARRY_WEIGHT while not: a move with the object in
  hand (lift, transport, lower) is the task's own, a free move (approach, retreat) only gets the hand there or
  away, so with few parts a turn in hand is kept before a free one (a sub-task holds its approach or retreat);
A segmentation is the least L2-cost piecewise-constant fit of these (changepoints.py): with a given count, the
optimal one; without, the count minimising cost + PENALTY * log(T) per boundary (a BIC-like penalty with unit
noise variance, which is what the unit-scale features assume). Without a position signal the episode is cut
into equal parts (nothing kinematic to go by).
"""

from __future__ import annotations

import numpy as np

from tread_local.eval.metrics import uniform_ranges
from tread_local.kinematics.changepoints import optimal_partitions
from tread_local.kinematics.signals import Signals, gripper_changes

REST_FRACTION = 0.2  # a frame is at rest below this share of the episode's peak speed
PEAK_QUANTILE = 0.98  # the episode's peak speed: this quantile (robust to a single jump)
GRIPPER_WEIGHT = 0.5
CARRY_FRACTION = 0.15  # commanded closed with the fingers at least this share of their widest apart: carrying
CARRY_WEIGHT = np.sqrt(2.0)  # the heading's weight while carrying (1 / it while free): a turn in hand costs twice
PENALTY = 1.5  # per boundary, times log(T), for the segmenter's own count
ONSET_S = 0.5  # how far back a boundary may move to where its move set off
MAX_PARTS = 16  # the most parts the own count may reach


def moving(velocity: np.ndarray) -> np.ndarray:
    """(T,) bool: the frames whose speed exceeds REST_FRACTION of the episode's peak (none if it never moves)."""
    speed = np.linalg.norm(velocity, axis=1)
    peak = float(np.quantile(speed, PEAK_QUANTILE)) if len(speed) else 0.0
    return speed > REST_FRACTION * peak if peak > 0 else np.zeros(len(speed), bool)


def heading(velocity: np.ndarray) -> np.ndarray:
    """(T, 3) unit direction of motion, the last moving direction held through rests (the first move's before it)."""
    speed = np.linalg.norm(velocity, axis=1)
    moving_ = moving(velocity)
    out = np.zeros_like(velocity)
    if not moving_.any():
        return out
    index = np.where(moving_, np.arange(len(speed)), -1)
    last = np.maximum.accumulate(index)
    last[last < 0] = int(np.flatnonzero(moving_)[0])
    return velocity[last] / speed[last][:, None]


def set_off(bounds: list[int], sig: Signals, min_frames: int) -> list[int]:
    """Each boundary that is not a gripper flip moved back to where its move set off: while the speed still rises
    into it (at most ONSET_S), so the lag of the rest threshold does not delay it; segments keep min_frames."""
    assert sig.velocity is not None
    speed = np.linalg.norm(sig.velocity, axis=1)
    flips = set(gripper_changes(sig))
    reach = max(1, round(ONSET_S * sig.fps))
    out: list[int] = []
    for b in bounds:
        floor = (out[-1] if out else 0) + min_frames
        if b not in flips:
            limit = max(floor, b - reach)
            while b - 1 >= limit and speed[b - 2] < speed[b - 1]:
                b -= 1
        out.append(b)
    return out


def features(sig: Signals) -> np.ndarray | None:
    """(T, d) features of an episode, None without a position signal."""
    if sig.velocity is None:
        return None
    direction = heading(sig.velocity)
    parts = [direction]
    if sig.command is not None:
        parts.append(GRIPPER_WEIGHT * sig.command[:, None])
        if sig.opening is not None and sig.opening.max() > 0:
            carrying = (sig.command > 0) & (sig.opening >= CARRY_FRACTION * sig.opening.max())
            parts[0] = direction * np.where(carrying, CARRY_WEIGHT, 1 / CARRY_WEIGHT)[:, None]
            parts.append(GRIPPER_WEIGHT * carrying[:, None].astype(np.float64))
    return np.concatenate(parts, axis=1)


def kinematic_boundaries(sig: Signals, *, length: int, parts: int | None, min_frames: int) -> list[int]:
    """Inner boundaries (frames, increasing) of `parts` segments, or of the segmenter's own count (parts None).
    Every segment holds at least min_frames frames where the episode allows (else fewer parts)."""
    feats = features(sig)
    if feats is None or len(feats) != length:
        return [start for start, _ in uniform_ranges(length, parts or 1)[1:]]
    min_frames = max(1, min(min_frames, length))
    most = max(1, min(length // min_frames, parts or MAX_PARTS))
    found = optimal_partitions(feats, most, min_frames)
    if parts is not None:
        bounds = next(b for b in reversed(found.bounds) if len(b) <= parts - 1 and (b or most == 1 or parts == 1))
    else:
        bounds = found.best(PENALTY * np.log(max(length, 2)))
    return set_off(bounds, sig, min_frames)
