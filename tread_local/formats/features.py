"""The robot's state and action among a dataset's numeric features, under either name they go by.

LeRobot's datasets (lerobot/libero_*, and everything tread-local writes from other input) call them
``observation.state`` and ``action``; openpi's LIBERO copy (physical-intelligence/libero, LeRobot v2.1) calls
them ``state`` and ``actions``. D_A and D_H keep the source's names, and every reader of the state or the
action (the kinematic segmenter and refinement, the norm stats, the RLDS export, Re-Mix) finds them here.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Literal

Role = Literal["state", "action"]
NAMES: dict[Role, tuple[str, ...]] = {"state": ("observation.state", "state"), "action": ("action", "actions")}


def feature_for(role: Role, features: Collection[str]) -> str | None:
    """The name `role` goes by among `features` (the first of NAMES[role] present), None if neither is."""
    return next((name for name in NAMES[role] if name in features), None)


def either(role: Role) -> str:
    """The names of `role`, for messages: 'observation.state' (or 'state')."""
    first, *others = NAMES[role]
    return f"{first!r}" + "".join(f" (or {other!r})" for other in others)
