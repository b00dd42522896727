"""The physics sample data: scripted robosuite demos simulated in the side venv (.venv/robosuite, built by
scripts/setup.sh), their ground truth against the simulator's own phase switches, determinism, the written
dataset. Small: two short episodes at 64x64 with one camera, and one each of NutAssembly and Door without
cameras, simulated once per session."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from tread_local.eval.ground_truth import GroundTruthEpisode, load_ground_truth
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.physics_data import CAMERAS, PhysicsEpisode, PhysicsError, simulate, split_specs
from tread_local.physics_data.episodes import PYTHON_ENV, physics_python
from tread_local.physics_data.simulate import TASKS
from tread_local.sample_data import AGENT_CAMERA
from tread_local.sample_data.writer import write_sample_dataset

SPECS = [("Lift", 7), ("Stack", 7)]
MORE_SPECS = [("NutAssembly", 7), ("Door", 7)]  # arrays and ground truth only
SIZE = 64
PHASES = {"Lift": 4, "Stack": 8, "NutAssembly": 8, "Door": 9}
HELD = {"Lift": "red cube", "Stack": "red cube", "NutAssembly": "square nut", "Door": "door handle"}
EPISODES = pytest.mark.parametrize("episodes", ["physics_episodes", "more_episodes"])


@pytest.fixture(scope="session")
def physics_episodes() -> list[PhysicsEpisode]:
    physics_python()  # fails (does not skip) without the side venv: scripts/setup.sh builds it
    return list(simulate(SPECS, cameras=("agentview",), image_size=SIZE))


@pytest.fixture(scope="session")
def more_episodes() -> list[PhysicsEpisode]:
    return list(simulate(MORE_SPECS, cameras=()))


def _episodes(request: pytest.FixtureRequest, name: str) -> list[tuple[str, PhysicsEpisode]]:
    """(the task asked for, its episode) of the session fixture `name`."""
    specs = {"physics_episodes": SPECS, "more_episodes": MORE_SPECS}[name]
    return list(zip((t for t, _ in specs), request.getfixturevalue(name), strict=True))


@pytest.fixture(scope="session")
def physics_dataset(physics_episodes: list[PhysicsEpisode], tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sample_dataset(tmp_path_factory.mktemp("physics") / "physics", physics_episodes, robot_type="panda")


@EPISODES
def test_demos_succeed_and_the_ground_truth_tiles_every_frame(request: pytest.FixtureRequest, episodes: str) -> None:
    for task, ep in _episodes(request, episodes):
        assert ep.task == task and ep.success and ep.fps == 20
        length = len(ep.state)
        assert len(ep.action) == len(ep.phase) == len(ep.object_xyz) == length
        gt = GroundTruthEpisode(episode_index=0, instruction=ep.instruction, segments=ep.segments)  # validates
        assert gt.segments[0].start_frame == 0 and gt.length == length
        assert all(a.end_frame == b.start_frame for a, b in itertools.pairwise(gt.segments))
        assert gt.plan == list(ep.labels)  # every phase the script went through, in order, once
        assert len(gt.plan) == PHASES[task]


@EPISODES
def test_ground_truth_is_where_the_simulator_switched_phase(request: pytest.FixtureRequest, episodes: str) -> None:
    for task, ep in _episodes(request, episodes):
        segment = {s.label: s for s in ep.segments}
        for s in ep.segments:
            assert set(ep.phase[s.start_frame : s.end_frame]) == {ep.labels.index(s.label)}
        name, xyz = HELD[task], ep.object_xyz
        grasp = segment[f"grasp the {name}"].start_frame
        grip = ep.action[:, -1]
        closes = [int(t) for t in np.flatnonzero((grip[1:] > 0) & (grip[:-1] < 0)) + 1]
        opens = [int(t) for t in np.flatnonzero((grip[1:] < 0) & (grip[:-1] > 0)) + 1]
        assert closes[0] == grasp  # grasping starts with the close command
        assert np.ptp(xyz[:grasp], axis=0).max() < 0.005  # nothing moves it before the grasp
        if task != "Lift":
            assert opens[-1] == segment[f"release the {name}"].start_frame
        if task == "Door":  # the handle turned down, then pulled toward the robot (the door about its hinge)
            turn, pull = segment["turn the handle"], segment["pull the door open"]
            assert xyz[turn.start_frame, 2] - xyz[turn.end_frame - 1, 2] > 0.05
            assert np.linalg.norm(xyz[pull.end_frame - 1] - xyz[pull.start_frame]) > 0.05
            assert abs(ep.action[turn.start_frame : pull.end_frame, 3:6]).max() > 0  # the gripper turns with it
        else:
            lift = segment[f"lift the {name}"]
            assert xyz[lift.end_frame - 1, 2] - xyz[lift.start_frame, 2] > 0.05  # the lift phase lifts the object


def test_frames_and_state_layout(physics_episodes: list[PhysicsEpisode]) -> None:
    ep = physics_episodes[0]
    frames = ep.frames[CAMERAS["agentview"]]
    assert frames.shape == (len(ep.state), SIZE, SIZE, 3) and frames.dtype == np.uint8
    assert frames.std() > 10  # a rendered scene, not a blank image
    assert not np.array_equal(frames[0], frames[-1])  # the arm moved
    assert ep.state.shape[1] == 8 and ep.action.shape[1] == 7  # LIBERO's layout
    assert ep.state[:, 6].min() >= 0 >= ep.state[:, 7].max()  # the finger joints: + and -


def test_same_seed_same_demo_other_seed_another(physics_episodes: list[PhysicsEpisode]) -> None:
    again, other = simulate([SPECS[0]], cameras=()), simulate([("Lift", 8)], cameras=())
    again, other = next(again), next(other)
    first = physics_episodes[0]
    for key in ("state", "action", "phase", "object_xyz"):
        np.testing.assert_array_equal(getattr(again, key), getattr(first, key))
    assert len(other.state) != len(first.state) or not np.array_equal(other.state, first.state)
    assert again.frames == {}


def test_written_dataset_matches_the_simulation(physics_dataset: Path, physics_episodes: list[PhysicsEpisode]):
    dataset = LeRobotV3Dataset(physics_dataset)
    assert dataset.fps == 20 and len(dataset.episodes) == len(SPECS) and set(dataset.video_keys) == {AGENT_CAMERA}
    truth = load_ground_truth(physics_dataset)
    for meta, ep in zip(dataset.episodes, physics_episodes, strict=True):
        assert meta.length == len(ep.state) == truth[meta.index].length
        assert truth[meta.index].segments == ep.segments and meta.tasks == (ep.instruction,)
        arrays = dataset.read_arrays(meta.index)
        np.testing.assert_array_equal(arrays["observation.state"], ep.state)
        np.testing.assert_array_equal(arrays["action"], ep.action)


def test_splits_keep_heldout_tasks_and_seeds_apart() -> None:
    dev, val, held = (split_specs(s, 6) for s in ("dev", "val", "heldout"))
    assert {t for t, _ in held}.isdisjoint({t for t, _ in dev + val})
    assert {s for _, s in held}.isdisjoint({s for _, s in dev + val})
    assert {t for t, _ in dev + val + held} <= set(TASKS)


def test_errors_name_what_is_missing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    with pytest.raises(PhysicsError, match=r"tasks \['Wipe'\]: not among"):
        next(simulate([("Wipe", 0)]))
    with pytest.raises(PhysicsError, match=r"cameras \['frontview'\]"):
        next(simulate([("Lift", 0)], cameras=("frontview",)))
    with pytest.raises(PhysicsError, match="split 'test'"):
        split_specs("test", 2)
    monkeypatch.setenv(PYTHON_ENV, str(tmp_path / "no-python"))
    with pytest.raises(PhysicsError, match=r"no-python: no robosuite interpreter; run scripts/setup.sh"):
        next(simulate([("Lift", 0)]))
    monkeypatch.setenv(PYTHON_ENV, sys.executable)  # an interpreter without robosuite: the child's error comes back
    with pytest.raises(PhysicsError, match=r"simulate.py \(in .*\) failed with exit code 1: .*robosuite"):
        next(simulate([("Lift", 0)], cameras=()))
