"""Physics episodes from the robosuite child process (simulate.py, run in the side venv), as arrays in the main
process, and the splits the kinematic segmenter is developed and measured on."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tread_local.errors import TreadError
from tread_local.eval.ground_truth import GroundTruthSegment
from tread_local.physics_data.simulate import TASKS  # the child's module imports only numpy at its top
from tread_local.sample_data.render import AGENT_CAMERA, IMAGE_SIZE, WRIST_CAMERA

SIMULATE = Path(__file__).with_name("simulate.py")
# inside the venv that runs tread-local (scripts/setup.sh builds .venv/robosuite from requirements-physics.txt); an
# install without one names another interpreter in $TREAD_PHYSICS_PYTHON
PHYSICS_VENV = Path(sys.prefix) / "robosuite"
PYTHON_ENV = "TREAD_PHYSICS_PYTHON"  # another interpreter with requirements-physics.txt installed
# robosuite's cameras, written under the sample data's (and lerobot/libero's) keys
CAMERAS = {"agentview": AGENT_CAMERA, "robot0_eye_in_hand": WRIST_CAMERA}
# The kinematic segmenter's splits: tuned on dev, its failures studied on val, measured on heldout (tasks and a
# seed neither of the others has: another object, a two-step task among distractors, and the nut on its peg).
SPLITS: dict[str, tuple[tuple[str, ...], int]] = {
    "dev": (("Lift", "Stack"), 0),
    "val": (("PickPlaceCan", "PickPlaceBread", "PickPlaceMilk", "Door"), 1),
    "heldout": (("PickPlaceCereal", "PickPlaceCanBread", "NutAssembly"), 2),
}


class PhysicsError(TreadError, RuntimeError):
    """The physics generator cannot run (no side venv) or its simulation failed."""


@dataclass(frozen=True)
class PhysicsEpisode:
    """One scripted robosuite demo: per-frame arrays at `fps`, and the phase each frame's action belongs to."""

    task: str
    instruction: str
    fps: int
    labels: tuple[str, ...]  # phase labels in order
    phase: np.ndarray  # (T,) int: index into labels, non-decreasing
    state: np.ndarray  # (T, 8) float32: ee xyz, ee axis-angle, finger joints
    action: np.ndarray  # (T, 7) float32: OSC delta xyz, delta rotation, gripper command (-1 open, +1 close)
    object_xyz: np.ndarray  # (T, 3) world metres: the manipulated object (NutAssembly, Door: its handle)
    frames: dict[str, np.ndarray]  # dataset camera key -> uint8 (T, H, W, 3)
    success: bool  # robosuite's own success check at the end

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return {"observation.state": self.state, "action": self.action}

    @property
    def segments(self) -> tuple[GroundTruthSegment, ...]:
        """One segment per phase: where the simulator's script switched phase."""
        starts = [0, *(int(t) for t in np.flatnonzero(np.diff(self.phase)) + 1), len(self.phase)]
        return tuple(
            GroundTruthSegment(
                label=self.labels[self.phase[a]],
                start_frame=a,
                end_frame=b,
                start_s=round(a / self.fps, 6),
                end_s=round(b / self.fps, 6),
            )
            for a, b in itertools.pairwise(starts)
        )


def physics_python() -> Path:
    """The side venv's interpreter (or $TREAD_PHYSICS_PYTHON's); a one-line error naming how to build it."""
    python = Path(os.environ.get(PYTHON_ENV) or PHYSICS_VENV / "bin" / "python")
    if not python.exists():
        raise PhysicsError(
            f"{python}: no robosuite interpreter; run scripts/setup.sh (it builds {PHYSICS_VENV} from "
            f"requirements-physics.txt) or set {PYTHON_ENV}"
        )
    return python


def split_specs(split: str, episodes: int) -> list[tuple[str, int]]:
    """(task, seed) per episode of a split: its tasks in turn."""
    if split not in SPLITS:
        raise PhysicsError(f"split {split!r}: not one of {sorted(SPLITS)}")
    tasks, seed = SPLITS[split]
    return [(tasks[i % len(tasks)], seed) for i in range(episodes)]


def simulate(
    specs: Sequence[tuple[str, int]], *, cameras: Sequence[str] = tuple(CAMERAS), image_size: int = IMAGE_SIZE
) -> Iterator[PhysicsEpisode]:
    """Episode i of `specs` (task, seed) simulated from the rng [seed, i, attempt] in the side venv's child process
    (MUJOCO_GL=egl unless set); yielded one at a time as read back. `cameras` are robosuite's names (CAMERAS);
    `cameras=()` renders nothing (arrays and ground truth only, several times faster). Deterministic per
    (task, seed, i)."""
    unknown_cameras = sorted(set(cameras) - set(CAMERAS))
    if unknown_cameras:
        raise PhysicsError(f"cameras {unknown_cameras}: not among robosuite's {sorted(CAMERAS)}")
    unknown_tasks = sorted({t for t, _ in specs} - set(TASKS))
    if unknown_tasks:
        raise PhysicsError(f"tasks {unknown_tasks}: not among the generator's {list(TASKS)}")
    python = physics_python()
    with tempfile.TemporaryDirectory(prefix="tread-physics-") as tmp:
        request = Path(tmp) / "request.json"
        request.write_text(
            json.dumps(
                {
                    "episodes": [{"task": t, "seed": s, "index": i} for i, (t, s) in enumerate(specs)],
                    "cameras": list(cameras),
                    "image_size": image_size,
                }
            )
        )
        gl = os.environ.get("MUJOCO_GL", "egl")  # osmesa works too where Debian's libosmesa6 is installed
        env = {**os.environ, "MUJOCO_GL": gl, "PYOPENGL_PLATFORM": gl}
        done = subprocess.run(
            [str(python), str(SIMULATE), str(request), tmp], env=env, capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise PhysicsError(f"{SIMULATE.name} (in {python}) failed with exit code {done.returncode}: {last}")
        for i in range(len(specs)):
            yield _read(Path(tmp) / f"episode_{i}.npz", cameras)


def _read(path: Path, cameras: Sequence[str]) -> PhysicsEpisode:
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        return PhysicsEpisode(
            task=meta["task"],
            instruction=meta["instruction"],
            fps=int(meta["fps"]),
            labels=tuple(meta["labels"]),
            phase=data["phase"],
            state=data["state"],
            action=data["action"],
            object_xyz=data["object_xyz"],
            frames={CAMERAS[c]: data[f"image_{c}"] for c in cameras},
            success=bool(meta["success"]),
        )
