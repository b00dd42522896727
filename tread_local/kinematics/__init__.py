"""Sub-task boundaries from an episode's robot signals: the kinematic segmenter and boundary refinement.

- signals: the end-effector position and velocity, the gripper command and opening, by a state layout
  (LIBERO's by default; `refine.state` in the run config names another robot's columns)
- changepoints: least-cost piecewise-constant segmentations by dynamic programming, with a count or a penalty
- segmenter: the kinematic segmenter of `tread eval` (kinematic_boundaries)
- refine: refinement (refine.kinematic, and `tread eval`'s vlm_refined): boundaries moved to gripper events only

Frames are 0-based; a boundary b separates frame b-1 from frame b (the next segment starts at b), as in repair.py.
"""

from tread_local.kinematics.refine import REFINE_RULE, Event, Snap, events, refine_starts
from tread_local.kinematics.segmenter import kinematic_boundaries
from tread_local.kinematics.signals import LIBERO_LAYOUT, KinematicsError, Signals, StateLayout, signals

__all__ = [
    "LIBERO_LAYOUT",
    "REFINE_RULE",
    "Event",
    "KinematicsError",
    "Signals",
    "Snap",
    "StateLayout",
    "events",
    "kinematic_boundaries",
    "refine_starts",
    "signals",
]
