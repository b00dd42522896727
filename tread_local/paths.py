"""Where tread-local finds its data files and keeps what it builds."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
MODEL_CARDS_DIR = REPO_ROOT / "model_cards"
PROMPTS_DIR = REPO_ROOT / "prompts"


def home() -> Path:
    """tread-local's own folder for built artefacts (tiny model, sample data): $TREAD_HOME or ~/.cache/tread-local."""
    return Path(os.environ.get("TREAD_HOME", Path.home() / ".cache" / "tread-local")).expanduser()
