"""Sample episodes (a scene, its trajectory and its frames) and datasets of them: a LeRobot v3.0 dataset plus
its ground_truth.jsonl, written one episode at a time."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TextIO

import numpy as np

from tread_local.atomic import FolderKind, check_replaceable
from tread_local.eval.ground_truth import GROUND_TRUTH_FILE, GroundTruthEpisode, GroundTruthError, GroundTruthSegment
from tread_local.formats.lerobot_v3 import NewEpisode, write_dataset
from tread_local.formats.lerobot_v3.writer import first_and_all
from tread_local.sample_data.motion import Trajectory, plan_trajectory
from tread_local.sample_data.render import AGENT_CAMERA, WRIST_CAMERA, render
from tread_local.sample_data.scene import TASKS, Scene, build_scene

ROBOT_TYPE = "tread_sample_gripper"
# What the sample data replaces: sample data (a dataset with its ground truth), never another dataset or other files
SAMPLE_DATASET = FolderKind("a tread sample dataset", (GROUND_TRUTH_FILE,))


class WritableEpisode(Protocol):
    """What write_sample_dataset writes of an episode (SampleEpisode, physics_data.PhysicsEpisode)."""

    @property
    def fps(self) -> int: ...
    @property
    def instruction(self) -> str: ...
    @property
    def segments(self) -> tuple[GroundTruthSegment, ...]: ...
    @property
    def frames(self) -> dict[str, np.ndarray]: ...  # camera key -> uint8 (T, H, W, 3)
    @property
    def arrays(self) -> dict[str, np.ndarray]: ...  # "observation.state", "action"


@dataclass(frozen=True)
class SampleEpisode:
    task: str  # key of TASKS
    scene: Scene
    trajectory: Trajectory
    frames: dict[str, np.ndarray]  # camera key -> uint8 (T, H, W, 3)

    @property
    def instruction(self) -> str:
        return self.scene.instruction

    @property
    def fps(self) -> int:
        return self.trajectory.fps

    @property
    def segments(self) -> tuple[GroundTruthSegment, ...]:
        return self.trajectory.segments

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return {"observation.state": self.trajectory.state, "action": self.trajectory.action}

    @property
    def duration(self) -> float:
        """Seconds: frames / fps."""
        return len(self.trajectory.ee) / self.trajectory.fps


def make_episode(
    task: str,
    rng: np.random.Generator,
    *,
    fps: int,
    cameras: Sequence[str] = (AGENT_CAMERA, WRIST_CAMERA),
) -> SampleEpisode:
    """One random episode of a task; `cameras=()` skips rendering (trajectory and ground truth only)."""
    scene = build_scene(task, rng)
    traj = plan_trajectory(scene, rng, fps=fps)
    frames = {c: np.stack([render(scene, traj, t, c) for t in range(len(traj.ee))]) for c in cameras}
    return SampleEpisode(task, scene, traj, frames)


def iter_sample_episodes(
    *, episodes: int, seed: int, fps: int, cameras: Sequence[str] = (AGENT_CAMERA, WRIST_CAMERA)
) -> Iterator[SampleEpisode]:
    """Episode i does task i mod len(TASKS), from its own rng stream (so the first n match for any count);
    each is rendered when asked for, so a writer can release one before the next is made."""
    names = list(TASKS)
    for i in range(episodes):
        yield make_episode(names[i % len(names)], np.random.default_rng([seed, i]), fps=fps, cameras=cameras)


def sample_episodes(
    *, episodes: int, seed: int, fps: int, cameras: Sequence[str] = (AGENT_CAMERA, WRIST_CAMERA)
) -> list[SampleEpisode]:
    """The episodes of iter_sample_episodes as a list (all frames in memory at once: for a few episodes)."""
    return list(iter_sample_episodes(episodes=episodes, seed=seed, fps=fps, cameras=cameras))


def write_sample_dataset(root: Path, episodes: Iterable[WritableEpisode], *, robot_type: str = ROBOT_TYPE) -> Path:
    """Write episodes as a LeRobot v3.0 dataset at root plus root/ground_truth.jsonl; returns root.

    Episodes are written one at a time as `episodes` yields them (a generator's are released once
    written), their ground-truth lines to a file beside root that moves into it at the end. An existing
    root must be empty or a sample dataset (ground_truth.jsonl), checked before the first episode is made.
    """
    root = Path(root)
    check_replaceable(root, SAMPLE_DATASET, "give another folder")
    first, stream = first_and_all(episodes)
    if first is None:
        raise GroundTruthError(f"{root}: no episodes to write")
    fps = first.fps
    del first  # `stream` yields it again and then lets it go
    root.parent.mkdir(parents=True, exist_ok=True)
    truth_file = root.parent / f".{root.name}.{GROUND_TRUTH_FILE}.tmp-{uuid.uuid4().hex[:12]}"

    def new_episodes(lines: TextIO) -> Iterator[NewEpisode]:
        for i, episode in enumerate(stream):
            if episode.fps != fps:
                raise ValueError(
                    f"{root}: episode {i}: field 'fps': {episode.fps}, but episode 0 has {fps}; "
                    "episodes must share one fps to be written together"
                )
            truth = GroundTruthEpisode(episode_index=i, instruction=episode.instruction, segments=episode.segments)
            lines.write(truth.model_dump_json() + "\n")
            yield NewEpisode(task=episode.instruction, frames=episode.frames, arrays=episode.arrays)

    try:
        with truth_file.open("w") as lines:
            write_dataset(root, fps=fps, robot_type=robot_type, episodes=new_episodes(lines))
        os.replace(truth_file, root / GROUND_TRUTH_FILE)
    finally:
        truth_file.unlink(missing_ok=True)
    return root


def generate_sample_dataset(root: Path, *, episodes: int = 8, seed: int = 0, fps: int = 10) -> Path:
    """The default sample dataset: both cameras, tasks in turn, deterministic for a seed; returns root.
    Episodes are rendered and written one at a time: memory does not grow with `episodes`."""
    return write_sample_dataset(root, iter_sample_episodes(episodes=episodes, seed=seed, fps=fps))
