"""Where tread-local finds its data files and keeps what it builds."""

from __future__ import annotations

import os
from pathlib import Path

# The repository's top-level model_cards/ and prompts/, as the package sees them: tread_local/_model_cards and
# tread_local/_prompts are symlinks to them in the checkout (an editable install or PYTHONPATH reads them there) and
# their files, as package data, in a wheel (pyproject.toml; tests/test_packaging.py). Resolved, so a checkout names
# the top-level folders.
MODEL_CARDS_DIR = (Path(__file__).parent / "_model_cards").resolve()
PROMPTS_DIR = (Path(__file__).parent / "_prompts").resolve()


def home() -> Path:
    """tread-local's own folder for built artefacts (tiny model, sample data): $TREAD_HOME or ~/.cache/tread-local."""
    return Path(os.environ.get("TREAD_HOME", Path.home() / ".cache" / "tread-local")).expanduser()
