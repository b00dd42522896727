"""The procedural sample dataset: determinism, ground truth, kinematics, the written dataset, the few-shot set."""

from __future__ import annotations

import importlib.util
import itertools
import json
import subprocess
import sys
import weakref
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tread_local.eval.ground_truth import GroundTruthEpisode, GroundTruthError, load_ground_truth
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.paths import PROMPTS_DIR
from tread_local.sample_data import (
    AGENT_CAMERA,
    IMAGE_SIZE,
    TASKS,
    WRIST_CAMERA,
    PickPlace,
    SampleEpisode,
    generate_sample_dataset,
    iter_sample_episodes,
    make_episode,
    sample_episodes,
    write_sample_dataset,
)
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.stages.segment import load_few_shot

N_EPISODES = len(TASKS)  # one of each task
N_WRITTEN = 3  # episodes written to disk (lerobot-style video stats make writing the slow part)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sample_dataset(tmp_path_factory.mktemp("sample") / "sample", episodes=N_WRITTEN, seed=0)


@pytest.fixture(scope="module")
def regenerated() -> list[SampleEpisode]:
    return sample_episodes(episodes=N_EPISODES, seed=0, fps=10)


# --- determinism ---------------------------------------------------------------------------


def test_same_seed_gives_identical_episodes(regenerated: list[SampleEpisode]) -> None:
    again = sample_episodes(episodes=2, seed=0, fps=10)
    for a, b in zip(regenerated[: len(again)], again, strict=True):
        assert a.instruction == b.instruction
        assert a.trajectory.segments == b.trajectory.segments
        assert np.array_equal(a.trajectory.state, b.trajectory.state)
        assert np.array_equal(a.trajectory.action, b.trajectory.action)
        for camera in (AGENT_CAMERA, WRIST_CAMERA):
            assert np.array_equal(a.frames[camera], b.frames[camera])


def test_different_seed_gives_different_episodes(regenerated: list[SampleEpisode]) -> None:
    other = sample_episodes(episodes=N_EPISODES, seed=1, fps=10, cameras=())
    for a, b in zip(regenerated, other, strict=True):
        assert a.task == b.task  # episode i does task i mod len(TASKS) whatever the seed
        sa, sb = a.trajectory.state, b.trajectory.state
        assert sa.shape != sb.shape or not np.allclose(sa, sb)
    assert [e.trajectory.segments for e in regenerated] != [e.trajectory.segments for e in other]


# --- kinematics and ground truth, over many random episodes -------------------------------------


def _close_events(command: np.ndarray) -> list[int]:
    """Frames whose command is +1 (close) where the one before was -1 (open); frame 0 starts open."""
    before = np.concatenate([[-1.0], command[:-1]])
    return np.flatnonzero((command > 0) & (before < 0)).tolist()


def _open_events(command: np.ndarray) -> list[int]:
    before = np.concatenate([[-1.0], command[:-1]])
    return np.flatnonzero((command < 0) & (before > 0)).tolist()


def _segment_at(episode: SampleEpisode, frame: int) -> str:
    return next(s.label for s in episode.trajectory.segments if s.start_frame <= frame < s.end_frame)


episodes_strategy = st.builds(
    lambda task, seed, fps: make_episode(task, np.random.default_rng(seed), fps=fps, cameras=()),
    st.sampled_from(list(TASKS)),
    st.integers(0, 2**32 - 1),
    st.sampled_from([5, 10, 20]),
)


@settings(max_examples=60, deadline=None)
@given(episodes_strategy)
def test_ground_truth_covers_every_frame(episode: SampleEpisode) -> None:
    traj = episode.trajectory
    length = len(traj.state)
    gt = GroundTruthEpisode(episode_index=0, instruction=episode.instruction, segments=traj.segments)  # validates
    assert gt.segments[0].start_frame == 0 and gt.length == length
    for seg in gt.segments:
        assert seg.end_frame > seg.start_frame
        assert seg.start_s == pytest.approx(seg.start_frame / traj.fps)
        assert seg.end_s == pytest.approx(seg.end_frame / traj.fps)
    assert all(a.end_frame == b.start_frame for a, b in itertools.pairwise(gt.segments))
    single = len(episode.scene.plan) == 1
    # LIBERO-like lengths. Durations have no hard cap (random speeds and distances); over 255,578
    # draws of (task, seed, fps) they spanned 2.1-11.0 s for one object and 8.0-20.5 s for two.
    assert 2.0 <= episode.duration <= (12.0 if single else 22.0)


@settings(max_examples=60, deadline=None)
@given(episodes_strategy)
def test_actions_integrate_to_states(episode: SampleEpisode) -> None:
    traj = episode.trajectory
    state, action = traj.state.astype(np.float64), traj.action.astype(np.float64)
    assert traj.state.dtype == traj.action.dtype == np.float32
    assert state.shape[1:] == (8,) and action.shape[1:] == (7,)
    integrated = state[0, :3] + np.cumsum(action[:-1, :3], axis=0)
    np.testing.assert_allclose(integrated, state[1:, :3], atol=1e-5)  # metres
    assert np.all(action[-1, :6] == 0) and np.all(state[:, 3:6] == 0) and np.all(action[:, 3:6] == 0)
    assert set(np.unique(action[:, 6])) <= {-1.0, 1.0}
    np.testing.assert_array_equal(state[:, 6], -state[:, 7])  # symmetric fingers
    # Fingers move towards what the command at t asks for, no faster than the finger speed.
    change = np.diff(state[:, 6] - state[:, 7])
    command = action[:-1, 6]
    assert np.all(change[command > 0] <= 1e-7) and np.all(change[command < 0] >= -1e-7)
    assert np.all(np.abs(change) <= 0.16 / traj.fps + 1e-6)


@settings(max_examples=60, deadline=None)
@given(episodes_strategy)
def test_gripper_events_land_at_grasp_and_place(episode: SampleEpisode) -> None:
    traj = episode.trajectory
    command = traj.action[:, 6]
    width = traj.state[:, 6] - traj.state[:, 7]
    closes, opens = _close_events(command), _open_events(command)
    picks = [s for s in episode.scene.plan if isinstance(s, PickPlace)]
    assert len(closes) == len(episode.scene.plan) and len(opens) == len(picks)
    for frame in closes:
        label = _segment_at(episode, frame)
        assert label.startswith(("grasp ", "reach "))
        if label.startswith("grasp "):
            seg = next(s for s in traj.segments if s.label == label and s.start_frame <= frame < s.end_frame)
            assert np.all(traj.action[frame : seg.end_frame, :3] == 0)  # closes standing still, at the segment's end
            assert width[seg.end_frame] == width[seg.end_frame - 1]  # ... which comes once the fingers stopped
    for frame in opens:
        assert _segment_at(episode, frame).startswith("place ")
        assert np.all(traj.action[frame : frame + 2, :3] == 0)  # opens standing still, after the descent


@settings(max_examples=60, deadline=None)
@given(episodes_strategy)
def test_speed_dips_at_segment_boundaries(episode: SampleEpisode) -> None:
    traj = episode.trajectory
    speed = np.linalg.norm(np.diff(traj.ee, axis=0), axis=1)  # metres per frame, step t -> t+1
    for a, b in itertools.pairwise(traj.segments):
        boundary = b.start_frame
        around = (speed[boundary - 1] + speed[boundary]) / 2
        assert around <= 0.4 * speed[a.start_frame : b.end_frame - 1].max()


@settings(max_examples=60, deadline=None)
@given(episodes_strategy)
def test_objects_move_only_with_the_gripper_and_end_at_their_goal(episode: SampleEpisode) -> None:
    traj = episode.trajectory
    ee_step = np.diff(traj.ee, axis=0)
    for body in range(len(episode.scene.bodies)):
        step = np.diff(traj.body_positions[:, body], axis=0)
        moving = np.linalg.norm(step, axis=1) > 1e-12  # not float noise from recomputing a resting body
        np.testing.assert_allclose(step[moving], ee_step[moving], atol=1e-9)
    for plan_step in episode.scene.plan:
        final = traj.body_positions[-1, plan_step.body]
        np.testing.assert_allclose(final[:2], plan_step.goal, atol=1e-9)
        assert final[2] == pytest.approx(plan_step.support_top if isinstance(plan_step, PickPlace) else 0.0)


def test_labels_name_the_instruction_objects(regenerated: list[SampleEpisode]) -> None:
    for episode in regenerated:
        names = {episode.scene.bodies[s.body].name for s in episode.scene.plan}
        assert all(n in episode.instruction for n in names)
        for seg in episode.trajectory.segments:
            assert any(n in seg.label for n in names), seg.label


def test_frames_show_the_task_objects(regenerated: list[SampleEpisode]) -> None:
    for episode in regenerated:
        length = len(episode.trajectory.state)
        for camera in (AGENT_CAMERA, WRIST_CAMERA):
            frames = episode.frames[camera]
            assert frames.shape == (length, IMAGE_SIZE, IMAGE_SIZE, 3) and frames.dtype == np.uint8
            assert not np.array_equal(frames[0], frames[-1])
        first = episode.frames[AGENT_CAMERA][0].astype(int)
        for plan_step in episode.scene.plan:
            body = episode.scene.bodies[plan_step.body]
            close = np.abs(first - np.array(body.rgb)).max(axis=2) < 30
            assert close.sum() >= 8, f"{body.name} hardly visible in the first frame"


# --- the written dataset ----------------------------------------------------------------------


def test_written_dataset_matches_the_generator(written: Path, regenerated: list[SampleEpisode]) -> None:
    dataset = LeRobotV3Dataset(written)
    assert dataset.fps == 10 and len(dataset.episodes) == N_WRITTEN
    assert set(dataset.video_keys) == {AGENT_CAMERA, WRIST_CAMERA}
    ground_truth = load_ground_truth(written)
    assert sorted(ground_truth) == list(range(N_WRITTEN))
    for meta, episode in zip(dataset.episodes, regenerated[:N_WRITTEN], strict=True):
        assert meta.length == len(episode.trajectory.state) == ground_truth[meta.index].length
        assert meta.tasks == (episode.instruction,) and ground_truth[meta.index].instruction == episode.instruction
        assert ground_truth[meta.index].segments == episode.trajectory.segments
        arrays = dataset.read_arrays(meta.index)
        np.testing.assert_array_equal(arrays["observation.state"], episode.trajectory.state)
        np.testing.assert_array_equal(arrays["action"], episode.trajectory.action)
    decoded = dataset.decode_frames(0, AGENT_CAMERA, range(dataset.episodes[0].length))
    error = np.abs(decoded.astype(int) - regenerated[0].frames[AGENT_CAMERA]).mean()
    assert error < 4.0  # h264 at CRF 30: lossy, but the same pictures


def test_episodes_are_released_once_written(tmp_path: Path) -> None:
    """write_sample_dataset streams: at most two episodes' frames are alive at once (the one being written,
    the one being made), whatever the count."""
    frames: list[weakref.ref] = []
    most_alive = 0

    def episodes():
        nonlocal most_alive
        for episode in iter_sample_episodes(episodes=5, seed=0, fps=10, cameras=(AGENT_CAMERA,)):
            frames.append(weakref.ref(episode.frames[AGENT_CAMERA]))
            most_alive = max(most_alive, sum(ref() is not None for ref in frames))
            yield episode

    write_sample_dataset(tmp_path / "d", episodes())
    assert most_alive <= 2 and len(LeRobotV3Dataset(tmp_path / "d").episodes) == 5
    assert [e.segments for e in load_ground_truth(tmp_path / "d").values()] == [
        e.trajectory.segments for e in sample_episodes(episodes=5, seed=0, fps=10, cameras=())
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # the ground-truth file moved in, nothing left beside


def test_episodes_of_different_fps_are_refused_and_nothing_is_left(tmp_path: Path) -> None:
    episodes = [make_episode("stack", np.random.default_rng(n), fps=fps, cameras=()) for n, fps in enumerate((10, 20))]
    with pytest.raises(ValueError, match=r"d: episode 1: field 'fps': 20, but episode 0 has 10"):
        write_sample_dataset(tmp_path / "d", episodes)
    assert list(tmp_path.iterdir()) == []


_PEAK_RSS = """
import resource, sys
from tread_local.sample_data import generate_sample_dataset
generate_sample_dataset(sys.argv[1], episodes=int(sys.argv[2]))
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB
"""


def test_sample_data_memory_does_not_grow_with_the_episode_count(tmp_path: Path) -> None:
    """Peak RSS of generate_sample_dataset (what `tread sample-data` runs) for 10 and for 30 episodes. Episode 9
    is the longest of the first 30 (159 frames), so both runs hold it once. Measured on 2 cores: rendering every
    episode before writing (the list it used to build) grew from 257 to 382 MiB (+125); streaming, 217 to 217 MiB."""
    peaks = {}
    for n in (10, 30):
        command = [sys.executable, "-c", _PEAK_RSS, str(tmp_path / str(n)), str(n)]
        run = subprocess.run(command, capture_output=True, text=True, check=False)
        assert run.returncode == 0, run.stderr[-2000:]
        peaks[n] = int(run.stdout.split()[-1]) / 1024  # MiB
    assert len(LeRobotV3Dataset(tmp_path / "30").episodes) == 30
    assert peaks[30] - peaks[10] < 40, f"peak RSS {peaks[10]:.0f} MiB for 10 episodes, {peaks[30]:.0f} MiB for 30"


# --- the ground-truth loader --------------------------------------------------------------------


def _segment(label: str, start: int, end: int, fps: int = 10) -> dict[str, object]:
    return {"label": label, "start_frame": start, "end_frame": end, "start_s": start / fps, "end_s": end / fps}


def _line(index: int, segments: list[dict[str, object]]) -> str:
    return json.dumps({"episode_index": index, "instruction": "put the red cube on the plate", "segments": segments})


@pytest.mark.parametrize(
    ("lines", "expected"),
    [
        ([_line(0, [_segment("a", 0, 5)]), "{not json"], r":2: not valid JSON"),
        ([_line(0, [_segment("a", 0, 5), _segment("b", 6, 9)])], r":1: field 'segments': .*contiguous"),
        ([_line(0, [_segment("a", 1, 5)])], r":1: field 'segments': .*frame 0"),
        ([_line(0, [_segment("a", 0, 5), _segment("b", 5, 5)])], r":1: field 'segments\.1': .*must exceed"),
        ([json.dumps({"episode_index": 0, "instruction": "x"})], r":1: field 'segments': Field required"),
        (
            [_line(0, [_segment("a", 0, 5)]), "", _line(0, [_segment("a", 0, 5)])],
            r":3: field 'episode_index': .*line 1",
        ),
        (
            [_line(0, [_segment("a", 0, 5), {**_segment("b", 5, 10), "end_s": 0.9}])],
            r":1: field 'segments': .*does not match",
        ),
        # One schema with eval (tread_local.eval.ground_truth), where instruction and seconds are optional: seconds go
        # with every segment or none, and the sample data's loader needs both.
        (
            [_line(0, [_segment("a", 0, 5), {"label": "b", "start_frame": 5, "end_frame": 9}])],
            r":1: field 'segments': .*every segment or for none",
        ),
        ([_line(0, [{**_segment("a", 0, 5), "end_s": None}])], r":1: field 'segments\.0': .*both or neither"),
        (
            [json.dumps({"episode_index": 0, "segments": [_segment("a", 0, 5)]})],
            r":1: field 'instruction': Field required",
        ),
        (
            [_line(0, [{"label": "a", "start_frame": 0, "end_frame": 5}])],
            r":1: field 'segments\.0\.start_s': Field required",
        ),
    ],
)
def test_load_ground_truth_names_file_line_and_field(tmp_path: Path, lines: list[str], expected: str) -> None:
    path = tmp_path / "ground_truth.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(GroundTruthError, match=str(path) + expected):
        load_ground_truth(tmp_path)


def test_load_ground_truth_missing_file(tmp_path: Path) -> None:
    with pytest.raises(GroundTruthError, match="not found"):
        load_ground_truth(tmp_path)


# --- the shipped few-shot set ----------------------------------------------------------------------

FEW_SHOT_YAML = PROMPTS_DIR / "fewshot" / "default.yaml"


def test_few_shot_set_matches_its_dataset() -> None:
    few_shot, _ = load_few_shot(FEW_SHOT_YAML)
    assert few_shot.camera == AGENT_CAMERA and len(few_shot.examples) == 3
    episodes = {e.index: e for e in open_lerobot_v3(few_shot.dataset, few_shot.camera)}
    ground_truth = load_ground_truth(few_shot.dataset)
    assert len({episodes[ex.episode].instruction for ex in few_shot.examples}) == 3
    for ex in few_shot.examples:
        episode = episodes[ex.episode]
        assert len(ex.plan) == len(ex.segments)
        assert 3.0 <= episode.duration <= 6.0
        assert ex.segments[0][0] == 0.0 and ex.segments[-1][1] == pytest.approx(episode.duration)
        assert all(0.0 <= start < end <= episode.duration + 1e-9 for start, end in ex.segments)
        assert all(a[1] == pytest.approx(b[0]) for a, b in itertools.pairwise(ex.segments))
        truth = ground_truth[ex.episode]
        assert ex.plan == truth.plan and ex.segments == [(s.start_s, s.end_s) for s in truth.segments]
    size = sum(p.stat().st_size for p in few_shot.dataset.rglob("*") if p.is_file())
    assert size < 1_000_000


def test_few_shot_script_reproduces_the_yaml() -> None:
    path = Path(__file__).resolve().parents[2] / "scripts" / "make_fewshot_examples.py"
    spec = importlib.util.spec_from_file_location("make_fewshot_examples", path)
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    episodes = [script.pick_episode(n, task) for n, task in enumerate(script.TASKS)]
    assert script.few_shot_yaml(episodes) == FEW_SHOT_YAML.read_text()


# --- the command on an existing folder ---------------------------------------------------------


def test_sample_data_replaces_only_sample_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`tread sample-data DIR` writes a new or empty folder, or replaces sample data (ground_truth.jsonl); a folder of
    other files (another dataset too), the working folder or one that contains it is refused with one line (exit 2)
    before anything is made, and left as it was."""
    from conftest import one_line_error
    from typer.testing import CliRunner

    from tread_local.cli import app

    cli = CliRunner()
    mydocs = tmp_path / "mydocs"
    (mydocs / "drafts").mkdir(parents=True)
    (mydocs / "notes.txt").write_text("notes")
    (mydocs / "drafts" / "plan.txt").write_text("plan")
    for physics in ([], ["--physics", "dev"]):  # refused before robosuite's child would start
        line = one_line_error(cli.invoke(app, ["sample-data", str(mydocs), "--episodes", "1", *physics]))
        assert f"{mydocs}: exists and is not a tread sample dataset; refusing to replace it" in line
    assert (mydocs / "notes.txt").read_text() == "notes" and (mydocs / "drafts" / "plan.txt").read_text() == "plan"

    monkeypatch.chdir(mydocs)
    for folder in (".", "..", str(mydocs)):
        line = one_line_error(cli.invoke(app, ["sample-data", folder, "--episodes", "1"]))
        assert "is the working folder or contains it; refusing to replace it" in line
    assert sorted(p.name for p in mydocs.iterdir()) == ["drafts", "notes.txt"]  # no "..tmp-*" left in it

    sample = tmp_path / "sample"
    for episodes in (1, 2):  # new, then sample data replaced
        result = cli.invoke(app, ["sample-data", str(sample), "--episodes", str(episodes)])
        assert result.exit_code == 0, result.output
    assert len(LeRobotV3Dataset(sample).episodes) == 2 and len(load_ground_truth(sample)) == 2
    (sample / "ground_truth.jsonl").unlink()  # a LeRobot dataset without ground truth: not sample data
    line = one_line_error(cli.invoke(app, ["sample-data", str(sample), "--episodes", "1"]))
    assert "it holds no ground_truth.jsonl" in line and len(LeRobotV3Dataset(sample).episodes) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mydocs", "sample"]
