"""Scripted robosuite Panda demonstrations with their phase switches (the child process of physics_data).

Runs in the robosuite side venv (.venv/robosuite, requirements-physics.txt), so it imports only numpy
and robosuite, never tread_local. Usage:

    python simulate.py REQUEST.json OUT_DIR

REQUEST.json: {"episodes": [{"task": "Lift", "seed": 3, "index": 0}, ...], "image_size": 96,
"cameras": ["agentview", "robot0_eye_in_hand"]}. For each episode it writes OUT_DIR/episode_<index>.npz:
state (T, 8) float32 (LIBERO's layout: ee xyz, ee axis-angle, the two finger joints), action (T, 7)
float32 (OSC delta xyz, delta rotation, gripper command -1 open / +1 close), phase (T,) int32 (the phase
whose action frame t sends), object_xyz (T, 3) (the manipulated object), image_<camera> (T, H, W, 3) uint8,
and a JSON string `meta` (task, instruction, phase labels, success). Frame t is the observation before
action t, at the control rate (20 fps).

The script is a state machine: each phase ends on the simulator's own condition (the end effector within
TOLERANCE of its waypoint, the fingers at rest), then holds for an optional pause; the next phase starts
with the next action. Per episode (from its own rng, seeded by [seed, index, attempt]): object placement (robosuite's
placement sampler), travel speed, per-phase pace, approach and carry heights, pauses, and sometimes a
re-grasp (open, shift, close again) within the grasp phase. A demo that fails robosuite's success check is
drawn again (rng [seed, index, attempt], at most ATTEMPTS). Deterministic per (task, seed, index).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

FPS = 20
POS_SCALE = 0.05  # metres per unit of OSC delta action (robosuite's default output_max)
TOLERANCE = 0.006  # metres: a waypoint is reached
SETTLE_S = 0.5  # seconds simulated (not recorded) after a reset
ATTEMPTS = 3  # draws per episode until robosuite's success check passes (else the last is kept)
MAX_SETTLE_S = 2.0  # a waypoint not reached within this after its reference ends counts as reached
# robosuite env per task; PickPlace<Object>: that object alone; PickPlaceCanBread: all four objects in the bin
# (two of them distractors), the can then the bread put in their bins (a two-step task, 16 phases)
TASKS = ("Lift", "Stack", "PickPlaceCan", "PickPlaceBread", "PickPlaceMilk", "PickPlaceCereal", "PickPlaceCanBread")
TWO_STEP = {"PickPlaceCanBread": ("can", "bread")}


class Recorder:
    """Steps the env with scripted actions, recording per frame the state, action and phase."""

    def __init__(self, env, rng: np.random.Generator, obj: Callable[[], np.ndarray], cameras: list[str]) -> None:
        self.env, self.rng, self.cameras = env, rng, cameras
        self.obj = obj  # the position of the object being manipulated (recorded as object_xyz)
        self.obs = env.reset()
        for _ in range(round(SETTLE_S * FPS)):  # objects are placed above their support: let them come to rest
            self.obs, _, _, _ = env.step(np.array([0.0] * 6 + [-1.0]))
        self.speed = rng.uniform(0.12, 0.24)  # this episode's travel speed, metres/second
        self.command = -1.0
        self.phase = -1
        self.labels: list[str] = []
        self.rows: dict[str, list] = {"state": [], "action": [], "phase": [], "object_xyz": []}
        self.images: dict[str, list] = {c: [] for c in cameras}

    @property
    def ee(self) -> np.ndarray:
        return np.array(self.obs["robot0_eef_pos"], dtype=np.float64)

    @property
    def fingers(self) -> np.ndarray:
        return np.array(self.obs["robot0_gripper_qpos"], dtype=np.float64)

    def begin(self, label: str) -> None:
        self.phase += 1
        self.labels.append(label)

    def step(self, target: np.ndarray) -> None:
        delta = np.clip((target - self.ee) / POS_SCALE, -1.0, 1.0)
        action = np.concatenate([delta, np.zeros(3), [self.command]])
        quat = np.array(self.obs["robot0_eef_quat"], dtype=np.float64)  # xyzw
        angle = 2 * np.arccos(np.clip(quat[3], -1.0, 1.0))
        axis = quat[:3] / max(np.sqrt(1 - quat[3] ** 2), 1e-9)
        self.rows["state"].append(np.concatenate([self.ee, axis * angle, self.fingers]))
        self.rows["action"].append(action)
        self.rows["phase"].append(self.phase)
        self.rows["object_xyz"].append(np.array(self.obj()))
        for c in self.cameras:
            self.images[c].append(self.obs[f"{c}_image"][::-1].copy())  # robosuite renders bottom-up (OpenGL)
        self.obs, _, _, _ = self.env.step(action)

    def pause(self, chance: float = 0.4) -> None:
        """Sometimes hold still a little before the next phase (part of this one)."""
        if self.rng.random() < chance:
            hold = self.ee
            for _ in range(round(self.rng.uniform(0.1, 0.7) * FPS)):
                self.step(hold)

    def move(self, target: np.ndarray, pace: float = 1.0) -> None:
        """A minimum-jerk reference to target, tracked until within TOLERANCE (or MAX_SETTLE_S after it ends)."""
        start = self.ee
        pace *= self.rng.uniform(0.8, 1.25)
        n = max(4, round(np.linalg.norm(target - start) / (self.speed * pace) * FPS))
        for k in range(1, n + 1):
            tau = k / n
            self.step(start + (target - start) * tau**3 * (10 - 15 * tau + 6 * tau**2))
        for _ in range(round(MAX_SETTLE_S * FPS)):
            if np.linalg.norm(target - self.ee) < TOLERANCE:
                break
            self.step(target)

    def grip(self, command: float) -> None:
        """Command the gripper and hold the arm until the fingers stop (at least 0.25 s)."""
        self.command = command
        hold, last, still = self.ee, self.fingers, 0
        for k in range(3 * FPS):
            self.step(hold)
            now = self.fingers
            still = still + 1 if np.abs(now - last).max() < 2e-4 else 0
            last = now
            if still >= 2 and k >= FPS // 4:
                break


def _pick_and_place(rec: Recorder, name: str, grasp_z: float, goal: np.ndarray | None, place_z: float) -> None:
    """approach, descend, grasp, lift[, move, place, release, retreat] for the object at rec.obj()."""
    rng = rec.rng
    obj = np.array(rec.obj())
    above = np.array([*obj[:2], grasp_z + rng.uniform(0.07, 0.14)])
    grasp = np.array([*obj[:2], grasp_z])
    rec.begin(f"approach the {name}")
    rec.move(above)
    rec.pause()
    rec.begin(f"descend to the {name}")
    rec.move(grasp, pace=0.6)
    rec.pause(0.2)
    rec.begin(f"grasp the {name}")
    rec.grip(1.0)
    if rng.random() < 0.25:  # a small re-grasp: open, shift a little, close again
        rec.grip(-1.0)
        rec.move(grasp + np.array([*rng.uniform(-0.006, 0.006, 2), rng.uniform(-0.004, 0.0)]), pace=0.3)
        rec.grip(1.0)
    rec.pause(0.3)
    carry_z = max(grasp_z, place_z) + rng.uniform(0.1, 0.18)
    rec.begin(f"lift the {name}")
    rec.move(np.array([*rec.ee[:2], carry_z]), pace=0.8)
    rec.pause()
    if goal is None:
        return
    rec.begin(f"move the {name} over its goal")
    rec.move(np.array([*goal[:2], carry_z]))
    rec.pause()
    rec.begin(f"lower the {name}")
    rec.move(np.array([*goal[:2], place_z]), pace=0.6)
    rec.pause(0.2)
    rec.begin(f"release the {name}")
    rec.grip(-1.0)
    rec.pause(0.3)
    rec.begin("move the gripper away")
    rec.move(rec.ee + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.07, 0.12)]))


def make_env(task: str, cameras: list[str], size: int, seed: int):
    import robosuite as suite

    kwargs = {}
    if task in TWO_STEP:
        kwargs = {"single_object_mode": 0}
    elif task.startswith("PickPlace"):
        kwargs = {"single_object_mode": 2, "object_type": task.removeprefix("PickPlace").lower()}
    return suite.make(
        "PickPlace" if task.startswith("PickPlace") else task,
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=bool(cameras),
        use_camera_obs=bool(cameras),
        camera_names=cameras or "agentview",
        camera_heights=size,
        camera_widths=size,
        control_freq=FPS,
        horizon=100_000,
        ignore_done=True,
        seed=seed,
        hard_reset=False,  # the env is made for one episode: a hard reset would only rebuild it
        **kwargs,
    )


def run_episode(env, task: str, rng: np.random.Generator, cameras: list[str]) -> tuple[Recorder, str, bool]:
    """One scripted demo of `task`; returns the recorder, the instruction and the env's success."""
    data = env.sim.data
    if task == "Lift":
        rec = Recorder(env, rng, lambda: data.body_xpos[env.cube_body_id], cameras)
        z = rec.obj()[2]
        _pick_and_place(rec, "red cube", z, None, z)
        return rec, "pick up the red cube", bool(env._check_success())
    if task == "Stack":
        rec = Recorder(env, rng, lambda: data.body_xpos[env.cubeA_body_id], cameras)
        below = np.array(data.body_xpos[env.cubeB_body_id])
        place_z = below[2] + 0.045  # cube B's top plus half of cube A (robosuite's cubes: 2-2.5 cm half sizes)
        _pick_and_place(rec, "red cube", rec.obj()[2], below, place_z)
        return rec, "stack the red cube on the green cube", bool(env._check_success())
    names = TWO_STEP.get(task) or (task.removeprefix("PickPlace").lower(),)
    rec = Recorder(env, rng, lambda: np.zeros(3), cameras)
    for name in names:
        body = env.obj_body_id[name.capitalize()]
        rec.obj = lambda body=body: data.body_xpos[body]
        goal = env.target_bin_placements[env.object_to_id[name]]
        lift = {"milk": 0.02, "cereal": 0.03}.get(name, 0.0)  # tall boxes: grasped above their centre
        _pick_and_place(rec, name, rec.obj()[2] + lift, goal, goal[2] + 0.1)
    env._check_success()  # updates objects_in_bins
    placed = [bool(env.objects_in_bins[env.object_to_id[n]]) for n in names]
    return rec, f"put the {' then the '.join(names)} in {'their bins' if len(names) > 1 else 'its bin'}", all(placed)


def main(request_path: str, out_dir: str) -> None:
    request = json.loads(Path(request_path).read_text())
    cameras, size = list(request["cameras"]), int(request["image_size"])
    out = Path(out_dir)
    for ep in request["episodes"]:
        task = ep["task"]
        if task not in TASKS:
            raise SystemExit(f"{request_path}: episode {ep['index']}: field 'task': {task!r} is not one of {TASKS}")
        for attempt in range(ATTEMPTS):  # a failed demo (object dropped or missed) is drawn again
            rng = np.random.default_rng([int(ep["seed"]), int(ep["index"]), attempt])
            # A fresh env per episode: a reused one carries controller and solver state from the episode before.
            # robosuite draws the placement and the initial joint noise from its own rng, seeded here.
            env = make_env(task, cameras, size, int(rng.integers(2**31)))
            rec, instruction, success = run_episode(env, task, rng, cameras)
            env.close()
            if success:
                break
        meta = {"task": task, "instruction": instruction, "labels": rec.labels, "success": success, "fps": FPS}
        arrays = {k: np.array(v, dtype=np.float32 if k != "phase" else np.int32) for k, v in rec.rows.items()}
        images = {f"image_{c}": np.stack(v).astype(np.uint8) for c, v in rec.images.items()}
        tmp = out / f".episode_{ep['index']}.npz"
        np.savez(tmp, meta=json.dumps(meta), **arrays, **images)
        os.replace(tmp, out / f"episode_{ep['index']}.npz")


if __name__ == "__main__":
    main(*sys.argv[1:])
