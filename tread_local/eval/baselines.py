"""Segmentations of the same episodes that do not look at the video, to compare the VLM with.

- uniform: `parts` ranges of (nearly) equal length;
- kinematic: the kinematic segmenter's (tread_local/kinematics/segmenter.py): `parts` ranges, or as many as
  its penalised change-point detection finds (parts None);
- refined: a given segmentation with its boundaries moved to the episode's gripper events within a window
  (the `refine.kinematic` rule, applied at eval time).
`parts` is the VLM's segment count, the ground truth's, or the segmenter's own; evaluate.py computes each.
"""

from __future__ import annotations

from tread_local.eval.metrics import Ranges, ranges_from_boundaries, uniform_ranges
from tread_local.kinematics import Event, Signals, kinematic_boundaries, refine_starts

__all__ = ["kinematic", "refined", "uniform"]

uniform = uniform_ranges  # (length, parts) -> ranges


def kinematic(sig: Signals, *, length: int, parts: int | None, min_frames: int) -> list[tuple[int, int]]:
    """`parts` ranges (None: the segmenter's own count) cut at the episode's kinematic change points."""
    return ranges_from_boundaries(kinematic_boundaries(sig, length=length, parts=parts, min_frames=min_frames), length)


def refined(
    ranges: Ranges, found: list[Event], *, fps: float, length: int, window_s: float, min_frames: int
) -> tuple[list[tuple[int, int]], int]:
    """The refined ranges and how many boundaries moved."""
    starts, snaps = refine_starts(
        [s for s, _ in ranges], found, fps=fps, length=length, window_s=window_s, min_frames=min_frames
    )
    return ranges_from_boundaries(starts[1:], length), len(snaps)
