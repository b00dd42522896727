"""Scripted robosuite Panda demonstrations with their phase switches (the child process of physics_data).

Runs in the robosuite side venv (.venv/robosuite, requirements-physics.txt), so it imports only numpy
and robosuite, never tread_local. Usage:

    python simulate.py REQUEST.json OUT_DIR

REQUEST.json: {"episodes": [{"task": "Lift", "seed": 3, "index": 0}, ...], "image_size": 96,
"cameras": ["agentview", "robot0_eye_in_hand"]}. For each episode it writes OUT_DIR/episode_<index>.npz:
state (T, 8) float32 (LIBERO's layout: ee xyz, ee axis-angle, the two finger joints), action (T, 7)
float32 (OSC delta xyz, delta rotation, gripper command -1 open / +1 close), phase (T,) int32 (the phase
whose action frame t sends), object_xyz (T, 3) (the manipulated object; NutAssembly and Door: its handle),
image_<camera> (T, H, W, 3) uint8, and a JSON string `meta` (task, instruction, phase labels, success). Frame t
is the observation before action t, at the control rate (20 fps).

The script is a state machine: each phase ends on the simulator's own condition (the end effector within
TOLERANCE of its waypoint, the gripper within ORI_TOLERANCE of its orientation, the fingers at rest, a door
joint at its angle), then holds for an optional pause; the next phase starts with the next action. Per episode
(from its own rng, seeded by [seed, index, attempt]): object placement (robosuite's placement sampler), travel
speed, per-phase pace, approach and carry heights, pauses, the angles a door's handle and hinge are turned to,
and sometimes a re-grasp (open, shift, close again) within the grasp phase. A demo that fails robosuite's
success check is drawn again (rng [seed, index, attempt], at most ATTEMPTS). Deterministic per (task, seed,
index).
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
ROT_SCALE = 0.5  # radians per unit of OSC delta rotation action (robosuite's default output_max)
TOLERANCE = 0.006  # metres: a waypoint is reached
ORI_TOLERANCE = 0.05  # radians: an orientation is reached
ANGULAR_SPEED = 1.0  # radians/second of a face() turn, before the episode's pace
MAX_LEAD = 0.15  # radians a turn's reference may run ahead of the joint it turns
SETTLE_S = 0.5  # seconds simulated (not recorded) after a reset
ATTEMPTS = 3  # draws per episode until robosuite's success check passes (else the last is kept)
MAX_SETTLE_S = 2.0  # a waypoint not reached within this after its reference ends counts as reached
MAX_TURN_S = 8.0  # a joint not turned to its angle within this counts as turned (the demo then fails its check)
# robosuite env per task; PickPlace<Object>: that object alone; PickPlaceCanBread: all four objects in the bin
# (two of them distractors), the can then the bread put in their bins (a two-step task, 16 phases); NutAssembly:
# the square nut alone, picked by its handle and put around the square peg; Door: the latched door, its handle
# grasped from the front, turned and pulled
TASKS = (
    "Lift",
    "Stack",
    "PickPlaceCan",
    "PickPlaceBread",
    "PickPlaceMilk",
    "PickPlaceCereal",
    "PickPlaceCanBread",
    "NutAssembly",
    "Door",
)
TWO_STEP = {"PickPlaceCanBread": ("can", "bread")}
NUT_YAW = 0.2  # radians: NutAssembly's square nut turned at most this from the peg's sides (robosuite: any yaw)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation matrix of `angle` radians about `axis` (Rodrigues; any length but zero)."""
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """The axis-angle vector of a rotation matrix (angles below pi)."""
    angle = np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis * (angle / (2 * np.sin(angle)) if angle > 1e-6 else 0.5)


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
        self.facing: np.ndarray | None = None  # an orientation held from face() on (else the action turns nothing)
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

    @property
    def orientation(self) -> np.ndarray:
        """The gripper's rotation matrix (world frame)."""
        x, y, z, w = self.obs["robot0_eef_quat"]
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def step(self, target: np.ndarray) -> None:
        delta = np.clip((target - self.ee) / POS_SCALE, -1.0, 1.0)
        turn = np.zeros(3) if self.facing is None else _rotvec(self.facing @ self.orientation.T) / ROT_SCALE
        action = np.concatenate([delta, np.clip(turn, -1.0, 1.0), [self.command]])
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

    def face(self, turn: np.ndarray) -> None:
        """Turn the gripper in place by `turn` (a rotation vector, world frame) and hold the orientation it turns
        to from then on; ends within ORI_TOLERANCE of it (or MAX_SETTLE_S after the turn's reference ends)."""
        start, hold = self.orientation, self.ee
        n = max(4, round(np.linalg.norm(turn) / (ANGULAR_SPEED * self.rng.uniform(0.8, 1.25)) * FPS))
        for k in range(1, n + 1):
            tau = k / n
            self.facing = _rotation(turn, np.linalg.norm(turn) * tau**3 * (10 - 15 * tau + 6 * tau**2)) @ start
            self.step(hold)
        for _ in range(round(MAX_SETTLE_S * FPS)):
            if np.linalg.norm(_rotvec(self.facing @ self.orientation.T)) < ORI_TOLERANCE:
                break
            self.step(hold)

    def turn(self, joint: int, until: float, pace: float = 1.0) -> None:
        """Turn the gripper (after face()) with what it holds about `joint`'s hinge axis until the joint's angle
        reaches `until` (or MAX_TURN_S): a rigid rotation of the grasp, its reference at most MAX_LEAD ahead."""
        data = self.env.sim.data
        address = self.env.sim.model.jnt_qposadr[joint]
        pivot, axis = np.array(data.xanchor[joint]), np.array(data.xaxis[joint])
        arm, facing, start = self.ee - pivot, self.facing, data.qpos[address]
        sense = np.sign(until - start)
        radius = max(np.linalg.norm(arm - axis * (arm @ axis)), 0.02)
        rate = self.speed * pace * self.rng.uniform(0.8, 1.25) / radius / FPS  # radians per frame
        angle = 0.0
        for _ in range(round(MAX_TURN_S * FPS)):
            turned = (data.qpos[address] - start) * sense
            if turned >= abs(until - start):
                break
            angle = min(angle + rate, turned + MAX_LEAD)
            rotation = _rotation(axis, sense * angle)
            self.facing = rotation @ facing
            self.step(pivot + rotation @ arm)
        self.facing = _rotation(axis, data.qpos[address] - start) @ facing  # held as turned, not as led


def _grasp(rec: Recorder, name: str, grasp_z: float) -> None:
    """approach, descend, grasp the object at rec.obj() (its xy, at grasp_z) from above."""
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
    _close(rec, name, grasp)


def _close(rec: Recorder, name: str, grasp: np.ndarray) -> None:
    """grasp at `grasp`, sometimes with a small re-grasp (open, shift a little, close again)."""
    rng = rec.rng
    rec.begin(f"grasp the {name}")
    rec.grip(1.0)
    if rng.random() < 0.25:
        rec.grip(-1.0)
        rec.move(grasp + np.array([*rng.uniform(-0.006, 0.006, 2), rng.uniform(-0.004, 0.0)]), pace=0.3)
        rec.grip(1.0)
    rec.pause(0.3)


def _release(rec: Recorder, name: str, frame: np.ndarray | None = None) -> None:
    """release, then move the gripper away: up and a little aside, in `frame`'s axes where given (a rotation
    matrix; its z the way out), else the world's."""
    rng = rec.rng
    rec.begin(f"release the {name}")
    rec.grip(-1.0)
    rec.pause(0.3)
    rec.begin("move the gripper away")
    away = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.07, 0.12)])
    rec.move(rec.ee + (away if frame is None else frame @ away))


def _pick_and_place(
    rec: Recorder,
    name: str,
    grasp_z: float,
    goal: Callable[[], np.ndarray] | None,
    place_z: float,
    *,
    goal_name: str = "its goal",
    top_z: float = 0.0,
) -> None:
    """approach, descend, grasp, lift[, move, place, release, retreat] for the object at rec.obj(), carried above
    grasp_z, place_z and top_z (the top of what it is carried over); goal(): where the gripper puts it down (asked
    once it is lifted); goal_name: the goal in the labels."""
    rng = rec.rng
    _grasp(rec, name, grasp_z)
    carry_z = max(grasp_z, place_z, top_z) + rng.uniform(0.1, 0.18)
    rec.begin(f"lift the {name}")
    rec.move(np.array([*rec.ee[:2], carry_z]), pace=0.8)
    rec.pause()
    if goal is None:
        return
    xy = goal()[:2]
    rec.begin(f"move the {name} over {goal_name}")
    rec.move(np.array([*xy, carry_z]))
    rec.pause()
    rec.begin(f"lower the {name}")
    rec.move(np.array([*xy, place_z]), pace=0.6)
    rec.pause(0.2)
    _release(rec, name)


def make_env(task: str, cameras: list[str], size: int, seed: int):
    import robosuite as suite

    kwargs = {}
    if task == "NutAssembly":
        kwargs = {"single_object_mode": 2, "nut_type": "square"}
    elif task in TWO_STEP:
        kwargs = {"single_object_mode": 0}
    elif task.startswith("PickPlace"):
        kwargs = {"single_object_mode": 2, "object_type": task.removeprefix("PickPlace").lower()}
    env = suite.make(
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
    if task == "NutAssembly":  # the handle toward the robot, give or take NUT_YAW: the fingers close across it
        env.placement_initializer.samplers["SquareNutSampler"].rotation = (np.pi - NUT_YAW, np.pi + NUT_YAW)
    return env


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
        _pick_and_place(rec, "red cube", rec.obj()[2], lambda: below, place_z)
        return rec, "stack the red cube on the green cube", bool(env._check_success())
    if task == "NutAssembly":
        return _nut_assembly(env, rng, cameras)
    if task == "Door":
        return _door(env, rng, cameras)
    names = TWO_STEP.get(task) or (task.removeprefix("PickPlace").lower(),)
    rec = Recorder(env, rng, lambda: np.zeros(3), cameras)
    for name in names:
        body = env.obj_body_id[name.capitalize()]
        rec.obj = lambda body=body: data.body_xpos[body]
        goal = env.target_bin_placements[env.object_to_id[name]]
        lift = {"milk": 0.02, "cereal": 0.03}.get(name, 0.0)  # tall boxes: grasped above their centre
        _pick_and_place(rec, name, rec.obj()[2] + lift, lambda goal=goal: goal, goal[2] + 0.1)
    env._check_success()  # updates objects_in_bins
    placed = [bool(env.objects_in_bins[env.object_to_id[n]]) for n in names]
    return rec, f"put the {' then the '.join(names)} in {'their bins' if len(names) > 1 else 'its bin'}", all(placed)


def _nut_assembly(env, rng: np.random.Generator, cameras: list[str]) -> tuple[Recorder, str, bool]:
    """The square nut picked by its handle and dropped around the square peg (the nut's centre over the peg)."""
    data, model = env.sim.data, env.sim.model
    rec = Recorder(env, rng, lambda: data.site_xpos[env.object_site_ids[env.nut_id]], cameras)
    nut = env.obj_body_id[env.nuts[env.nut_id].name]
    peg = np.array(data.body_xpos[env.peg1_body_id])
    top_z = peg[2] + model.geom_size[model.body_geomadr[env.peg1_body_id]][2]

    def over_peg() -> np.ndarray:
        """Where the gripper holds the nut with its centre over the peg."""
        return peg + rec.ee - data.body_xpos[nut]

    z = rec.obj()[2] + 0.006  # the handle is 2 cm thick: grasped above its middle, the fingertips off the table
    _pick_and_place(rec, "square nut", z, over_peg, z + 0.01, goal_name="the peg", top_z=top_z)
    return rec, "put the square nut on its peg", bool(env._check_success())


def _door(env, rng: np.random.Generator, cameras: list[str]) -> tuple[Recorder, str, bool]:
    """The door's handle grasped from the front (the gripper level, pointing at the door, its fingers above and below
    the handle), turned down (the latch), pulled (the door about its hinge) and let turn back before the release."""
    data, model = env.sim.data, env.sim.model
    rec = Recorder(env, rng, lambda: env._handle_xpos, cameras)
    hinge, latch = (model.joint_name2id(j) for j in env.door.joints)
    inward = np.array(data.xaxis[latch])  # the latch's axis: level, into the door
    grasp = rec.obj() - inward * rng.uniform(0.0, 0.008)
    rec.begin("approach the door handle")
    rec.move(grasp - inward * rng.uniform(0.12, 0.16))
    rec.pause()
    rec.begin("face the door handle")
    up = np.array([0.0, 0.0, 1.0])
    level = np.column_stack([np.cross(up, inward), up, inward])  # robot0_eef_quat's axes: y along the fingers
    rec.face(_rotvec(level @ rec.orientation.T))
    rec.face(-np.pi * inward)  # then the fingers rolled over: the wrist's room to turn the handle down
    rec.pause(0.2)
    rec.begin("reach the door handle")
    rec.move(grasp, pace=0.5)
    rec.pause(0.2)
    _close(rec, "door handle", grasp)
    rec.begin("turn the handle")
    rec.turn(latch, rng.uniform(1.3, 1.45), pace=0.5)
    rec.pause(0.2)
    rec.begin("pull the door open")
    rec.turn(hinge, rng.uniform(0.34, 0.38), pace=0.6)  # short of the hinge's stop (0.4), open past 0.3
    rec.pause(0.3)
    rec.begin("let the handle turn back")
    rec.turn(latch, rng.uniform(0.0, 0.2), pace=0.5)
    rec.pause(0.2)
    _release(rec, "door handle", rec.facing @ np.diag([1.0, -1.0, -1.0]))  # out the way the gripper points in
    return rec, "open the door", bool(env._check_success())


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
