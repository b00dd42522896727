"""The robot signals the kinematic segmenter and refinement read, from an episode's arrays, by a named layout.

Default layout (`StateLayout()`): LIBERO's, which the sample data, the physics data and `sources/libero_hdf5.py`
share: `observation.state` = ee position (0:3, metres), ee axis-angle (3:6), the two finger joints (6:8);
`action[:, -1]` the gripper command (-1 open, +1 close). The state and action are found by either of their
names (formats/features.py: openpi's LIBERO copy calls them `state` and `actions`). Another robot's config
names its own columns (`refine.state` in the run config). Frames are 0-based; the velocity of frame t is the
motion from frame t to t+1 (what frame t's action caused), the last frame repeating the one before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

from tread_local.errors import TreadError
from tread_local.formats.features import feature_for


class KinematicsError(TreadError, ValueError):
    """An episode's arrays lack the columns the state layout names; the message names the episode and field."""


class StateLayout(BaseModel):
    """Which columns of `observation.state` and `action` are what (0-based; ranges half-open)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position: tuple[int, int] = (0, 3)  # state columns of the end-effector position (x, y, z), metres
    gripper_state: tuple[int, int] | None = (6, 8)  # state columns of the finger joints; None: no gripper state
    gripper_command: int | None = -1  # action column of the gripper command (sign: + close); None: none

    @model_validator(mode="after")
    def _ranges(self) -> StateLayout:
        a, b = self.position
        if not 0 <= a < b or b - a != 3:
            raise ValueError(f"position {self.position}: must be 3 columns [a, a + 3) with a >= 0")
        if self.gripper_state is not None and not 0 <= self.gripper_state[0] < self.gripper_state[1]:
            raise ValueError(f"gripper_state {self.gripper_state}: must be [a, b) with 0 <= a < b")
        return self


LIBERO_LAYOUT = StateLayout()  # the default: LIBERO's (and the sample and physics data's) columns


@dataclass(frozen=True)
class Signals:
    """Per-frame signals of one episode (T frames); None where the arrays have no such signal."""

    fps: float
    velocity: np.ndarray | None  # (T, 3) end-effector metres/second
    command: np.ndarray | None  # (T,) the gripper command's sign: +1 close, -1 open
    opening: np.ndarray | None  # (T,) the fingers' total opening (sum of |joint|), in the state's units


def _columns(array: np.ndarray, cols: tuple[int, int], field: str, where: str) -> np.ndarray:
    if array.ndim != 2 or array.shape[1] < cols[1]:
        width = array.shape[1] if array.ndim == 2 else "no"
        raise KinematicsError(
            f"{where}: field '{field}': {width} columns, but the state layout names columns "
            f"{cols[0]}:{cols[1]} (set refine.state for this robot)"
        )
    return array[:, cols[0] : cols[1]].astype(np.float64)


def signals(arrays: dict[str, np.ndarray], fps: float, layout: StateLayout, where: str) -> Signals:
    """The episode's signals by `layout`. An episode without `observation.state` (or `action`) has no position
    (or command) signal; one whose state or action is narrower than the layout names is an error."""
    state_key, action_key = feature_for("state", arrays), feature_for("action", arrays)
    state = arrays[state_key] if state_key else None
    action = arrays[action_key] if action_key else None
    velocity = command = opening = None
    if state is not None and len(state):
        position = _columns(state, layout.position, state_key, where)
        step = np.diff(position, axis=0, append=position[-1:])  # frame t's motion to t+1
        if len(step) > 1:
            step[-1] = step[-2]  # the last frame repeats the one before
        velocity = step * fps
        if layout.gripper_state is not None:
            opening = np.abs(_columns(state, layout.gripper_state, state_key, where)).sum(axis=1)
    if action is not None and len(action) and layout.gripper_command is not None:
        col = layout.gripper_command
        if action.ndim != 2 or not -action.shape[1] <= col < action.shape[1]:
            width = action.shape[1] if action.ndim == 2 else "no"
            raise KinematicsError(
                f"{where}: field '{action_key}': {width} columns, but the state layout's gripper_command is column "
                f"{col} (set refine.state for this robot)"
            )
        command = np.where(action[:, col] > 0, 1.0, -1.0)
    return Signals(fps, velocity, command, opening)


def gripper_changes(sig: Signals) -> list[int]:
    """Frames t at which the gripper command's sign differs from frame t-1's."""
    if sig.command is None or len(sig.command) < 2:
        return []
    return [int(t) for t in np.flatnonzero(sig.command[1:] != sig.command[:-1]) + 1]
