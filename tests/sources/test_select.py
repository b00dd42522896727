"""Episode selection (`select`): patterns leave tasks and LIBERO scenes out, `per_task` keeps at most N
episodes of each instruction, drawn by seed; the run, its summary and the mixture's D follow it."""

from __future__ import annotations

import json

import pytest
from conftest import SchemaAnswers

from tread_local.config import SelectSection, load_config
from tread_local.episodes import Episode
from tread_local.errors import ConfigError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import build_mixture
from tread_local.labels import read_labels
from tread_local.sources import open_source, select_episodes


def _episodes(tasks: list[str], source: str = "/data/libero") -> list[Episode]:
    return [
        Episode(source, i, task, 20.0, 100, ("observation.images.image",), read_frames=None, read_arrays=None)
        for i, task in enumerate(tasks)
    ]


def _indices(episodes: list[Episode]) -> list[int]:
    return [ep.index for ep in episodes]


def test_per_task_keeps_n_of_each_instruction_in_order_by_seed():
    tasks = ["open the drawer"] * 12 + ["close the drawer"] * 3 + ["pick up the bowl"] * 7
    episodes = _episodes(tasks)
    chosen = select_episodes(episodes, SelectSection(per_task=5, seed=0))
    by_task = {t: [ep.index for ep in chosen if ep.instruction == t] for t in set(tasks)}
    assert {t: len(v) for t, v in by_task.items()} == {
        "open the drawer": 5,
        "close the drawer": 3,
        "pick up the bowl": 5,
    }
    assert _indices(chosen) == sorted(_indices(chosen))  # the source's order
    assert _indices(select_episodes(episodes, SelectSection(per_task=5, seed=0))) == _indices(chosen)
    # another seed draws other episodes (of the 12, the 5 are not the same set for both seeds)
    other = select_episodes(episodes, SelectSection(per_task=5, seed=1))
    assert by_task["open the drawer"] != [ep.index for ep in other if ep.instruction == "open the drawer"]
    # a task's draw depends on its own episodes only: dropping another task and shuffling changes nothing
    alone = select_episodes(
        [ep for ep in reversed(episodes) if ep.instruction == "open the drawer"], SelectSection(per_task=5, seed=0)
    )
    assert sorted(_indices(alone)) == by_task["open the drawer"]
    assert select_episodes(episodes, SelectSection()) == episodes


def test_exclude_matches_the_instruction_or_the_libero_files_name(tmp_path):
    study = tmp_path / "STUDY_SCENE1_pick_up_the_book_demo.hdf5"
    kitchen = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    for f in (study, kitchen):
        f.write_bytes(b"")
    episodes = [
        *_episodes(["pick up the book"] * 2, str(study)),
        *_episodes(["turn on the stove"] * 2, str(kitchen)),
    ]
    episodes = [
        Episode(ep.source, n, ep.instruction, 20.0, 100, ep.cameras, None, None) for n, ep in enumerate(episodes)
    ]
    assert _indices(select_episodes(episodes, SelectSection(exclude=["^STUDY_SCENE"]))) == [2, 3]
    assert _indices(select_episodes(episodes, SelectSection(exclude=["stove"]))) == [0, 1]
    # a LeRobot dataset's folder name is not a file name: a pattern that matches it leaves nothing out
    lerobot = _episodes(["pick up the book"] * 2, str(tmp_path))
    assert select_episodes(lerobot, SelectSection(exclude=[tmp_path.name])) == lerobot


def test_a_bad_pattern_is_a_config_error(sample_dataset):
    with pytest.raises(ConfigError, match=r"select\.exclude.*item 1, '\(': not a regular expression"):
        load_config(None, {"dataset": str(sample_dataset), "select": {"exclude": ["ok", "("]}})
    with pytest.raises(ConfigError, match=r"select\.per_task"):
        load_config(None, {"dataset": str(sample_dataset), "select": {"per_task": 0}})


def test_the_run_the_summary_and_the_mixture_follow_the_selection(sample_dataset, tmp_path):
    """The 4 sample episodes: put..., stack..., push..., pick up the triangle...; two are left out."""
    out = tmp_path / "out"
    select = {"exclude": ["^push", "triangle"], "per_task": 1, "seed": 3}
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out), "select": select})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    records = read_labels(out / "labels.jsonl")
    assert sorted(records) == [0, 1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["selection"] == {"episodes": None, **select, "selected": 2}
    mixture = build_mixture(
        cfg, open_source(cfg.dataset), list(records.values()), "D_A", "1:2", materialise=False
    ).mixture
    assert [d.episodes for d in mixture.datasets if d.name == "D"] == [2]
