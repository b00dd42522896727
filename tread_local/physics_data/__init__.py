"""Physics-simulated sample data: scripted robosuite (MuJoCo) Panda demonstrations with exact phase ground truth.

The procedural sample data (tread_local.sample_data) draws minimum-jerk motion; this one simulates it. A
scripted state machine drives robosuite's Panda through Lift, Stack, single-object PickPlace (can, bread,
milk, cereal), the two-step PickPlace of the can then the bread, NutAssembly (the square nut onto its peg) and
Door (grasp, turn the handle, pull the door open) with its operational-space controller; each phase (approach,
descend, grasp, lift, move, lower, release, move away; the door's face, reach, turn, pull) ends on the
simulator's own condition, and the ground truth is where the script switched phase.

- simulate: the child process, run in the robosuite side venv (.venv/robosuite, requirements-physics.txt;
  numpy and robosuite only), writing each episode as arrays and frames
- episodes: running the child and reading its episodes back (PhysicsEpisode), and the dev / val / heldout splits
- writer: datasets of them, written by the sample data's writer (generate_physics_dataset,
  what `tread sample-data --physics` runs)

Rendering runs offscreen through EGL (MUJOCO_GL=egl; Debian's libegl1, libgl1 and Mesa's llvmpipe on a CPU).
"""

from tread_local.physics_data.episodes import CAMERAS, SPLITS, PhysicsEpisode, PhysicsError, simulate, split_specs
from tread_local.physics_data.writer import generate_physics_dataset

__all__ = [
    "CAMERAS",
    "SPLITS",
    "PhysicsEpisode",
    "PhysicsError",
    "generate_physics_dataset",
    "simulate",
    "split_specs",
]
