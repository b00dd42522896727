"""Session-wide fixtures: the tiny model and the sample dataset are built once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests must never reach a hub
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def tread_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private TREAD_HOME, so the tiny card's weights path points into this session's temp folder."""
    home = tmp_path_factory.mktemp("tread_home")
    mp = pytest.MonkeyPatch()
    mp.setenv("TREAD_HOME", str(home))
    yield home
    mp.undo()


@pytest.fixture(scope="session")
def tiny_model(tread_home: Path) -> Path:
    from tread_local.cards import load_card
    from tread_local.tiny import build_tiny

    return build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tread_local.sample_data import generate_sample_dataset

    return generate_sample_dataset(tmp_path_factory.mktemp("sample") / "sample", episodes=4, seed=0)
