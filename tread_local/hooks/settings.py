"""The training hooks' settings (`tread hooks lerobot`, `openpi` and `octo`) and their errors.

Each setting is a field of a frozen pydantic model that holds its default and its bounds once: the
CLI's options take their defaults from the models (``TrainSettings().steps``), and a bad value
is refused with the hook's own error as one line, "<settings>: field '<name>': <problem>". This module
imports nothing heavy, so the CLI can read the defaults when it starts.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tread_local.errors import TreadError, first_problem

# The domain-weight update of Re-Mix (`tread remix`) and of `tread mix --losses`: jhejna/remix's
# configs/doremi/oxe_rn.py (domain_weight_step_size, and the smoothing toward the initial weights).
REMIX_STEP_SIZE = 0.2
REMIX_SMOOTHING = 0.05


class HookError(TreadError, ValueError):
    """Bad hook input (not a materialised mixture, unknown policy, bad settings); one line."""


class OctoHookError(TreadError, ValueError):
    """Bad `tread hooks octo` input (no mixture, missing datasets or labels, bad settings); one line."""


class _Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    error: ClassVar[type[TreadError]]  # what a bad value raises
    what: ClassVar[str]  # how its message names the settings

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as e:
            raise self.error(first_problem(e, self.what)) from None


class TrainSettings(_Settings):
    """lerobot-train's and openpi's training run (tread_local/hooks/lerobot.py and openpi.py say where each goes)."""

    error = HookError
    what = "training settings"

    steps: int = Field(30_000, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float | None = Field(None, gt=0)  # peak; None: the policy's own (hooks.POLICIES, openpi.POLICIES)
    warmup_steps: int = Field(1_000, ge=0)
    decay_lr: float = 2.5e-6  # the cosine's final lr
    save_freq: int = 5_000
    log_freq: int = 100
    seed: int = 1000
    device: str = "cuda"


class OctoSettings(_Settings):
    """Octo's fine-tuning run (tread_local/hooks/octo.py)."""

    error = OctoHookError
    what = "Octo settings"

    steps: int = Field(50_000, ge=1)
    batch_size: int = Field(256, ge=1)
    lr: float = Field(3e-4, gt=0)  # peak of the cosine schedule
    warmup_steps: int = Field(2_000, ge=0)  # linear from 0
    pretrained: str = "hf://rail-berkeley/octo-small-1.5"  # Octo-Small 1.5
    action_horizon: int = 4  # octo's finetune_config
    window_size: int = 1
    # the share of the mixture's source episodes held out, with all their sub-episodes, as every dataset's val split
    val_fraction: float = Field(0.05, gt=0, lt=1)
    val_seed: int = 0  # seeds that draw
