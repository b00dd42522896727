"""LeRobot v2.1 (and v2.0) input: a dataset written by the real lerobot 0.3.3 (in a subprocess with
.venv/lerobot-v21 first on PYTHONPATH; tread_local/testing/lerobot_v21_writer.py) is read, relabelled, and its D, D_A
and D_H (LeRobot v3.0, linking the source's own mp4 files) read back by the installed lerobot 0.4.4
frame by frame against what lerobot 0.3.3 reads of the source; older versions and bad input give
one-line errors naming the file, the episode and the field, the other episodes complete."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SchemaAnswers, _openpi_stubs, one_line_error, read_v21, reencode_video
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.episodes import EpisodeError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import MIXTURE_FILE, Mixture
from tread_local.formats.lerobot_v3 import DatasetError, LeRobotV3Dataset
from tread_local.formats.lerobot_v21 import LeRobotV21Dataset
from tread_local.formats.openpi_norm import NORM_STATS_FILE
from tread_local.hooks.openpi import export_openpi
from tread_local.hooks.rlds import prepare_rlds
from tread_local.kinematics import LIBERO_LAYOUT, signals
from tread_local.labels import read_labels
from tread_local.remix.data import DataSettings, load_mixture_data
from tread_local.sources import open_source
from tread_local.sources.copy import SOURCE_MAP_PATH
from tread_local.testing.coded_frames import coded_frames, frame_code, read_codes
from tread_local.testing.source_writers import V21_REPO_ID as REPO_ID
from tread_local.testing.source_writers import v21_arrays as episode_arrays
from tread_local.testing.source_writers import write_with_lerobot_033

cli = CliRunner()
FPS = 20
CAMERAS = ("observation.images.image", "observation.images.wrist_image")  # openpi's LIBERO names
TASKS = (
    "put the bowl on the plate",
    "open the top drawer",
    "put the bowl on the plate",
    "turn on the stove",
    "open the top drawer",
    "pick up the ketchup",
    "put the cream cheese in the bowl",
)
IMAGE_KEYS = ("image", "wrist_image")
LENGTHS = (18, 20, 18, 19, 18, 18, 22)  # >= 3 minimum segments (6 frames): the schema answers plan 3 sub-tasks


def expected_codes(camera: int, e: int, frames: range) -> list[int]:
    return [frame_code(camera, e, i) for i in frames]


@pytest.fixture(scope="session")
def v21_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """7 episodes, 2 cameras of 64x64 coded frames (mp4: lerobot 0.3.3's AV1), state (8) and action (7)."""
    tmp = tmp_path_factory.mktemp("v21")
    return write_with_lerobot_033(tmp, CAMERAS, "video", ("observation.state", "action"), LENGTHS, FPS, TASKS)


@pytest.fixture(scope="session")
def v21_image_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """As openpi's LIBERO copy stores it: cameras `image` and `wrist_image` as PNG in the parquet, `state` and
    `actions`, 10 fps; 3 episodes."""
    tmp = tmp_path_factory.mktemp("v21img")
    return write_with_lerobot_033(tmp, IMAGE_KEYS, "image", ("state", "actions"), LENGTHS[:3], 10, TASKS[:3])


def copy_of(v21_dataset: Path, dest: Path) -> Path:
    return Path(shutil.copytree(v21_dataset, dest))


def edit_jsonl(path: Path, episode: int, **fields) -> None:
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    for line in lines:
        if line["episode_index"] == episode:
            line.update(fields)
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))


def data_file(root: Path, e: int) -> Path:
    return root / f"data/chunk-000/episode_{e:06d}.parquet"


def video_file(root: Path, camera: str, e: int) -> Path:
    return root / f"videos/chunk-000/{camera}/episode_{e:06d}.mp4"


# ------------------------------------------------------------------------------------ reader


def test_reads_what_lerobot_033_wrote(v21_dataset: Path, tmp_path: Path) -> None:
    source = open_source(v21_dataset)
    assert source.format == "lerobot_v21"
    episodes = source.episodes(None, tmp_path)
    assert [(ep.index, ep.length, ep.instruction, ep.fps) for ep in episodes] == [
        (e, n, TASKS[e], FPS) for e, n in enumerate(LENGTHS)
    ]
    for ep in episodes:
        assert ep.cameras == CAMERAS
        for key, values in episode_arrays(ep.index, ep.length).items():
            np.testing.assert_array_equal(ep.arrays()[key], values.astype(np.float32))
        for c, cam in enumerate(CAMERAS):
            assert read_codes(ep.frames(cam, range(ep.length))) == expected_codes(c, ep.index, range(ep.length))
    assert source.episodes(CAMERAS[1], tmp_path)[0].cameras == CAMERAS[::-1]
    dataset = LeRobotV21Dataset(v21_dataset)
    assert dataset.version == "v2.1" and dataset.tasks[:2] == TASKS[:2]
    stats = dataset.episode_stats(2, CAMERAS)
    assert sorted(stats) == sorted(CAMERAS) and stats[CAMERAS[0]]["mean"].shape == (3, 1, 1)
    assert stats[CAMERAS[0]]["count"].tolist() == [LENGTHS[2]]
    # the v3.0 view: episode e's mp4 is file (0, e) from 0 s; the file itself is the v2.1 one
    assert dataset.video_relpath(3, CAMERAS[1]) == f"videos/{CAMERAS[1]}/chunk-000/file-003.mp4"
    assert dataset.video_file(3, CAMERAS[1]) == video_file(v21_dataset, CAMERAS[1], 3)
    assert dataset.info["codebase_version"] == "v3.0" and "total_chunks" not in dataset.info


def identities(root: Path, out: Path) -> dict[int, dict[str, str]]:
    return {ep.index: {c: ep.frames_identity(c) for c in ep.cameras} for ep in open_source(root).episodes(None, out)}


def test_frames_identity_is_the_episodes_own_file_wherever_the_dataset_lies(
    v21_dataset: Path, v21_image_dataset: Path, tmp_path: Path
) -> None:
    """An mp4 camera's: the episode's mp4 (path inside the dataset, size); an image feature's: the episode's data
    parquet, which holds its frames. The same when opened again or copied elsewhere; other when that file changes."""
    first = identities(v21_dataset, tmp_path)
    assert first[3][CAMERAS[1]].startswith(f"videos/chunk-000/{CAMERAS[1]}/episode_000003.mp4 ")
    assert identities(v21_dataset, tmp_path) == first
    root = copy_of(v21_dataset, tmp_path / "elsewhere" / "v21")
    assert identities(root, tmp_path) == first
    reencode_video(video_file(root, CAMERAS[0], 3))  # as many frames, other pixels
    changed = identities(root, tmp_path)
    assert [e for e in first if changed[e] != first[e]] == [3] and changed[3][CAMERAS[1]] == first[3][CAMERAS[1]]

    images = identities(v21_image_dataset, tmp_path)
    assert images[1]["image"] == images[1]["wrist_image"] and images[1]["image"].startswith(
        "data/chunk-000/episode_000001.parquet "
    )
    root = copy_of(v21_image_dataset, tmp_path / "elsewhere" / "img")
    assert identities(root, tmp_path) == images
    table = pq.read_table(data_file(root, 1))
    cells = table["image"].to_pylist()
    cells[4] = cells[0]  # another frame's PNG
    column = pa.array(cells, table.schema.field("image").type)
    pq.write_table(table.set_column(table.column_names.index("image"), "image", column), data_file(root, 1))
    changed = identities(root, tmp_path)
    assert [e for e in images if changed[e] != images[e]] == [1]


def test_a_v20_dataset_reads_too_without_episode_stats(v21_dataset: Path, tmp_path: Path) -> None:
    """v2.0: the same files, but dataset-level meta/stats.json instead of meta/episodes_stats.jsonl."""
    root = copy_of(v21_dataset, tmp_path / "v20")
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | {"codebase_version": "v2.0"}))
    (root / "meta/episodes_stats.jsonl").unlink()
    (root / "meta/stats.json").write_text(json.dumps({"action": {"mean": [0.0] * 7}}))
    source = open_source(root)
    assert source.format == "lerobot_v21"
    dataset = LeRobotV21Dataset(root)
    assert dataset.version == "v2.0" and dataset.episode_stats(0) == {}
    ep = source.episodes(None, tmp_path)[4]
    assert read_codes(ep.frames(CAMERAS[0], [0, 12])) == expected_codes(0, 4, range(0, 13, 12))
    d = source.d_copy(tmp_path, "hardlink")
    view = LeRobotV3Dataset(d.root)
    assert [m.length for m in view.episodes] == list(LENGTHS)
    assert read_codes(view.decode_frames(4, CAMERAS[1], [3])) == [frame_code(1, 4, 3)]


@pytest.mark.parametrize("version", ["v1.6", "v1.0", "v4.0", None])
def test_other_versions_stop_with_one_line(v21_dataset: Path, tmp_path: Path, version: str | None) -> None:
    root = tmp_path / "old"
    info_path = root / ("meta_data/info.json" if version and version.startswith("v1") else "meta/info.json")
    info_path.parent.mkdir(parents=True)
    info_path.write_text(json.dumps({"codebase_version": version, "fps": 10}))
    line = one_line_error(cli.invoke(app, ["relabel", "--dataset", str(root)]))
    assert line == (
        f"error: {info_path}: field 'codebase_version' is {version!r}; tread reads LeRobot v3.0, v2.1, v2.0 "
        "datasets (a v1.x one: convert it with lerobot 0.3.3's python -m lerobot.datasets.v2.convert_dataset_v1_to_v2, "
        "then pass the v2.0 folder)"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]  # no output folder


def test_timestamps_that_are_not_frame_index_over_fps_fail_their_episode(v21_dataset: Path, tmp_path: Path) -> None:
    root = copy_of(v21_dataset, tmp_path / "ts")
    path = data_file(root, 2)
    table = pq.read_table(path)
    shifted = table["timestamp"].to_numpy().copy()
    shifted[5:] += 0.01  # a dropped or late frame: lerobot 0.3.3's check_timestamps_sync refuses it too
    pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", [shifted]), path)
    episodes = open_source(root).episodes(None, tmp_path)
    with pytest.raises(EpisodeError) as info:
        episodes[2].arrays()
    assert str(info.value) == (
        f"{path}: episode 2: field 'timestamp': frame 5 at 0.260000 s, not frame_index / fps = 0.250000 s "
        "(13 such frames; tolerance 0.0001 s)"
    )
    assert episodes[1].arrays()["action"].shape == (LENGTHS[1], 7)


def test_broken_metadata_is_one_line_naming_file_line_and_field(v21_dataset: Path, tmp_path: Path) -> None:
    root = copy_of(v21_dataset, tmp_path / "meta")
    episodes = root / "meta/episodes.jsonl"
    edit_jsonl(episodes, 3, length="long")
    line = one_line_error(cli.invoke(app, ["relabel", "--dataset", str(root), "--output", str(tmp_path / "o")]))
    assert line == f"error: {episodes}: line 4: field 'length': Input should be a valid integer"
    (root / "meta/tasks.jsonl").unlink()
    with pytest.raises(DatasetError, match=r"meta/tasks\.jsonl: file missing"):
        LeRobotV21Dataset(root)


# ------------------------------------------------------------------------------------ relabel


@pytest.fixture(scope="module")
def relabelled(v21_dataset: Path, tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    """`tread relabel --dataset <the v2.1 folder>` with the tiny model, once."""
    out = tmp_path_factory.mktemp("v21relabel") / "out"
    return cli.invoke(app, ["relabel", "--dataset", str(v21_dataset), "--output", str(out)]), out


def _load_lerobot(root: Path):
    pytest.importorskip("torchcodec")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="torchcodec")


def _uint8(item: dict, key: str) -> np.ndarray:
    return (item[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def test_relabel_a_v21_folder_end_to_end(relabelled, v21_dataset: Path) -> None:
    result, out = relabelled
    assert result.exit_code == 0, result.output
    labels = read_labels(out / "labels.jsonl")
    assert [(r.episode_index, r.instruction, r.length, r.status) for r in labels.values()] == [
        (e, TASKS[e], n, "done") for e, n in enumerate(LENGTHS)
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert [x["name"] for x in summary["exports"]] == ["D", "D_A", "D_H", "D_L"]
    # D is the v3.0 view of the whole source; nothing in D, D_A, D_H is video of its own: every mp4 is the
    # source's file, hard-linked
    source_mp4 = {os.stat(p).st_ino for p in v21_dataset.rglob("*.mp4")}
    for name in ("D", "D_A", "D_H"):
        mp4 = sorted((out / name).rglob("*.mp4"))
        assert mp4 and {os.stat(p).st_ino for p in mp4} <= source_mp4, name
    exports = {x["name"]: x for x in summary["exports"]}
    own = sum(p.stat().st_size for p in (out / "D").rglob("*") if p.is_file() and p.suffix != ".mp4")
    assert exports["D"]["bytes"] == own  # the linked mp4 files count 0
    assert exports["D"]["source_bytes"] == sum(p.stat().st_size for p in v21_dataset.rglob("*") if p.is_file())
    record = json.loads((out / "D" / SOURCE_MAP_PATH).read_text())
    assert record["format"] == "lerobot_v21" and record["codebase_version"] == "v2.1"
    assert [e["source_episode"] for e in record["episodes"]] == list(range(len(LENGTHS))) and not record["skipped"]


def test_lerobot_044_reads_d_a_and_d_h_as_lerobot_033_reads_the_source(
    relabelled, v21_dataset: Path, tmp_path: Path
) -> None:
    """Every frame, state and action of D, D_A and D_H, read by lerobot 0.4.4, equals what lerobot 0.3.3 reads
    of the source over the same range; the tasks are the labels."""
    _, out = relabelled
    [(info, source)] = read_v21(v21_dataset.parent.parent, [REPO_ID], tmp_path)
    assert info["len"] == sum(LENGTHS)
    starts = np.cumsum([0, *LENGTHS])
    done = [r for r in read_labels(out / "labels.jsonl").values() if r.status == "done"]
    plans = {
        "D": [(e, 0, n, TASKS[e]) for e, n in enumerate(LENGTHS)],
        "D_A": [(r.episode_index, s.start_frame, s.end_frame, s.label) for r in done for s in r.segments],
        "D_H": [(r.episode_index, s.start_frame, s.end_frame, s.chosen) for r in done for s in r.segments],
    }
    for name, plan in plans.items():
        dataset = _load_lerobot(out / name)
        assert dataset.num_episodes == len(plan) and dataset.fps == FPS
        position = 0
        for e, start, end, task in plan:
            rows = slice(starts[e] + start, starts[e] + end)
            items = [dataset[position + i] for i in range(end - start)]
            position += end - start
            assert {item["task"] for item in items} == {task}
            for key, column in (("observation.state", "state"), ("action", "action")):
                np.testing.assert_array_equal(np.stack([item[key].numpy() for item in items]), source[column][rows])
            for c, cam in enumerate(CAMERAS):
                frames = np.stack([_uint8(item, cam) for item in items])
                np.testing.assert_array_equal(frames, source[f"frames_{cam}"][rows])  # the same decoder, same file
                assert read_codes(frames) == expected_codes(c, e, range(start, end))
        assert position == len(dataset)


def test_export_keeps_a_current_d_and_rebuilds_it_when_the_source_changes(
    relabelled, v21_dataset: Path, tmp_path: Path
) -> None:
    _, out = relabelled
    source = Path(shutil.copytree(v21_dataset, tmp_path / "source"))
    again = Path(shutil.copytree(out, tmp_path / "out", ignore=shutil.ignore_patterns("D*")))

    def export() -> int:
        result = cli.invoke(app, ["export", "--dataset", str(source), "--output", str(again)])
        assert result.exit_code == 0, result.output
        return os.stat(again / "D" / "meta/info.json").st_ino

    first = export()
    assert export() == first  # complete and current: kept
    mp4 = video_file(source, CAMERAS[0], 2)
    os.utime(mp4, ns=(mp4.stat().st_atime_ns, mp4.stat().st_mtime_ns + 10**9))
    assert export() != first  # a source file changed: written again
    assert len(LeRobotV3Dataset(again / "D_A").episodes) == len(LeRobotV3Dataset(out / "D_A").episodes)


# ------------------------------------------------------------------------------------ bad input


@pytest.fixture(scope="module")
def bad_run(v21_dataset: Path, tmp_path_factory: pytest.TempPathFactory):
    """A copy whose episodes 1-5 are broken, one way each; 0 and 6 are fine. One run (answers from the JSON
    schemas), then `tread mix`."""
    tmp = tmp_path_factory.mktemp("v21bad")
    root = copy_of(v21_dataset, tmp / "bad")
    data_file(root, 1).unlink()  # 1: data parquet missing
    truncated = data_file(root, 2).read_bytes()
    data_file(root, 2).write_bytes(truncated[: len(truncated) // 2])  # 2: data parquet truncated
    video_file(root, CAMERAS[1], 3).unlink()  # 3: wrist mp4 missing
    edit_jsonl(root / "meta/episodes.jsonl", 4, tasks=[])  # 4: no task
    edit_jsonl(root / "meta/episodes.jsonl", 5, length=0)  # 5: no frames
    pq.write_table(pq.read_table(data_file(root, 5)).slice(0, 0), data_file(root, 5))
    out = tmp / "out"
    config = load_config(None, {"dataset": str(root), "output": str(out)})
    summary = relabel(config, make_backend=lend(SchemaAnswers()))
    mixed = cli.invoke(app, ["mix", "--dataset", str(root), "--output", str(out), "--with", "D_A"])
    return root, out, summary, read_labels(out / "labels.jsonl"), mixed


def _error(bad_run, episode: int) -> str:
    *_, labels, _ = bad_run
    assert labels[episode].status == "failed"
    return labels[episode].error


def test_bad_missing_data_parquet(bad_run) -> None:
    root = bad_run[0]
    assert _error(bad_run, 1) == (
        f"{data_file(root, 1)}: episode 1: data file missing (field 'data_path' of {root / 'meta/info.json'})"
    )


def test_bad_truncated_data_parquet(bad_run) -> None:
    root = bad_run[0]
    error = _error(bad_run, 2)
    assert error.startswith(f"{data_file(root, 2)}: episode 2: cannot read the data file: ") and "\n" not in error


def test_bad_missing_mp4(bad_run) -> None:
    root = bad_run[0]
    assert _error(bad_run, 3) == (
        f"{video_file(root, CAMERAS[1], 3)}: episode 3: video file missing (field 'video_path' of "
        f"{root / 'meta/info.json'}, camera {CAMERAS[1]!r})"
    )


def test_bad_episode_without_task(bad_run) -> None:
    root = bad_run[0]
    assert _error(bad_run, 4) == (
        f"{root}: episode 4: field 'task': no instruction to decompose "
        "(decompose.derive_task: if_short says the task from the video)"
    )


def test_bad_zero_length_episode(bad_run) -> None:
    root = bad_run[0]
    assert _error(bad_run, 5) == (
        f"{root}: episode 5: field 'length': 0 frames, fewer than one minimum segment (6 frames at 20 fps, "
        "segment.min_segment_s)"
    )


def test_bad_episodes_fail_alone_and_d_leaves_them_out(bad_run) -> None:
    root, out, summary, labels, mixed = bad_run
    assert summary.failed == 5 and [i for i, r in labels.items() if r.status == "done"] == [0, 6]
    record = json.loads((out / "D" / SOURCE_MAP_PATH).read_text())
    assert [e["source_episode"] for e in record["episodes"]] == [0, 6]
    assert [e["source_episode"] for e in record["skipped"]] == [1, 2, 3, 4, 5]
    assert (
        record["skipped"][3]["error"]
        == f"{root / 'meta/episodes.jsonl'}: episode 4: field 'tasks': no task, so it cannot be in D"
    )
    d = LeRobotV3Dataset(out / "D")
    assert [(m.length, m.tasks) for m in d.episodes] == [(LENGTHS[0], (TASKS[0],)), (LENGTHS[6], (TASKS[6],))]
    d_a = open_source(out / "D_A").episodes(None, out)
    segments = [(r.episode_index, s) for r in labels.values() if r.status == "done" for s in r.segments]
    assert len(d_a) == len(segments)
    for sub, (e, seg) in zip(d_a, segments, strict=True):  # D's episode 1 is the source's 6
        assert read_codes(sub.frames(CAMERAS[0], range(sub.length))) == expected_codes(
            0, e, range(seg.start_frame, seg.end_frame)
        )
    assert mixed.exit_code == 0, mixed.output
    mixture = json.loads(next(out.glob("mix_D_A_*/mixture.json")).read_text())
    assert mixture["datasets"][0] == mixture["datasets"][0] | {
        "name": "D",
        "path": str((out / "D").absolute()),
        "episodes": 2,
    }


def test_octos_export_numbers_d_as_the_source_so_val_holds_the_same_demos(bad_run) -> None:
    """D (the copy) left episodes 1-5 out, so its episode 1 is the source's 6: the RLDS plan names the
    source's numbers, as D_A's do (labels.jsonl's), and the held-out val split draws from both alike."""
    _, out, _, labels, _ = bad_run
    d = prepare_rlds(out / "D", "tread_d", "D")
    d_a = prepare_rlds(out / "D_A", "tread_d_a", "D_A", list(labels.values()), labels_path=out / "labels.jsonl")
    assert [(e.episode, e.source_episode) for e in d.episodes] == [(0, 0), (1, 6)]
    assert {e.source_episode for e in d_a.episodes} == {0, 6}


# ------------------------------------------------------------------------------------ image features


def test_image_features_are_read_from_the_parquet(v21_image_dataset: Path, tmp_path: Path) -> None:
    source = open_source(v21_image_dataset)
    episodes = source.episodes(None, tmp_path)
    assert [(ep.index, ep.length, ep.fps, ep.cameras) for ep in episodes] == [
        (e, n, 10, IMAGE_KEYS) for e, n in enumerate(LENGTHS[:3])
    ]
    for ep in episodes:
        for c, cam in enumerate(IMAGE_KEYS):
            picked = [3, 0, ep.length - 1, 3]
            np.testing.assert_array_equal(
                ep.frames(cam, picked), coded_frames(frame_code(c, ep.index, np.array(picked)))
            )
        want = episode_arrays(ep.index, ep.length)
        np.testing.assert_array_equal(ep.arrays()["actions"], want["action"].astype(np.float32))
    with pytest.raises(
        DatasetError, match=r"unknown camera key 'top' \(field 'features'; cameras: image, wrist_image\)"
    ):
        source.episodes("top", tmp_path)


def test_image_features_are_converted_once_into_d(v21_image_dataset: Path, tmp_path: Path) -> None:
    """No v3.0 episode can point into PNG rows, so D is encoded once (as LIBERO HDF5 is); D_A points into it and
    lerobot 0.4.4 reads the source's numbers and frames (lossy video: the codes, and a small mean error)."""
    out = tmp_path / "out"
    config = load_config(None, {"dataset": str(v21_image_dataset), "output": str(out)})
    summary = relabel(config, make_backend=lend(SchemaAnswers()))
    assert summary.failed == 0
    record = json.loads((out / "D" / SOURCE_MAP_PATH).read_text())
    assert record["options"] == {"video": "encoded"} and len(record["episodes"]) == 3
    assert open_source(v21_image_dataset).d_copy(out, "hardlink").reused
    labels = read_labels(out / "labels.jsonl")
    plan = [(r.episode_index, s.start_frame, s.end_frame, s.label) for r in labels.values() for s in r.segments]
    dataset = _load_lerobot(out / "D_A")
    assert dataset.num_episodes == len(plan)
    position, worst = 0, 0.0
    for e, start, end, task in plan:
        items = [dataset[position + i] for i in range(end - start)]
        position += end - start
        assert {item["task"] for item in items} == {task}
        want = episode_arrays(e, LENGTHS[e])
        for key, source in (("state", "observation.state"), ("actions", "action")):
            np.testing.assert_array_equal(np.stack([it[key].numpy() for it in items]), want[source][start:end])
        for c, cam in enumerate(IMAGE_KEYS):
            frames = np.stack([_uint8(item, cam) for item in items])
            assert read_codes(frames) == expected_codes(c, e, range(start, end))
            exact = coded_frames(frame_code(c, e, np.arange(start, end)))
            worst = max(worst, float(np.abs(frames.astype(int) - exact).mean()))
    assert worst < 8  # h264 CRF 30, per-pixel mean error


def test_an_image_that_does_not_decode_fails_its_episode(v21_image_dataset: Path, tmp_path: Path) -> None:
    root = copy_of(v21_image_dataset, tmp_path / "img")
    path = data_file(root, 1)
    table = pq.read_table(path)
    cells = table["wrist_image"].to_pylist()
    cells[4] = {"bytes": cells[4]["bytes"][:40], "path": cells[4]["path"]}  # a truncated PNG
    column = pa.array(cells, table.schema.field("wrist_image").type)
    pq.write_table(table.set_column(table.column_names.index("wrist_image"), "wrist_image", column), path)
    episodes = open_source(root).episodes(None, tmp_path)
    with pytest.raises(EpisodeError) as info:
        episodes[1].frames("wrist_image", [3, 4])
    assert str(info.value).startswith(f"{path}: episode 1: field 'wrist_image': frame 4: cannot decode the image: ")
    assert episodes[1].frames("image", [4]).shape == (1, 64, 64, 3) and episodes[2].check(6)


def test_openpis_feature_names_are_read_wherever_the_state_or_action_is(v21_image_dataset: Path, tmp_path) -> None:
    """openpi's LIBERO copy names them `state` and `actions`: D_A keeps the names, and the kinematic signals, the
    norm stats, the openpi config, the RLDS export and Re-Mix read them; lerobot's policies read only
    `observation.state` / `action`, so its hook stops with one line."""
    out = tmp_path / "out"
    config = load_config(None, {"dataset": str(v21_image_dataset), "output": str(out)})
    assert relabel(config, make_backend=lend(SchemaAnswers())).failed == 0
    mixed = cli.invoke(app, ["mix", "--dataset", str(v21_image_dataset), "--output", str(out), "--with", "D_A"])
    assert mixed.exit_code == 0, mixed.output
    mixture = next(out.glob("mix_D_A_*"))
    d_a = LeRobotV3Dataset(out / "D_A")
    assert {"state", "actions"} <= set(d_a.numeric_keys) and "observation.state" not in d_a.numeric_keys

    sig = signals(d_a.read_arrays(0), 10, LIBERO_LAYOUT, "D_A episode 0")
    assert sig.velocity is not None and sig.command is not None and sig.opening is not None

    actions = np.concatenate([d_a.read_arrays(m.index)["actions"] for m in d_a.episodes]).astype(np.float64)
    written = json.loads((out / "D_A" / NORM_STATS_FILE).read_text())["norm_stats"]
    np.testing.assert_allclose(written["actions"]["mean"], actions.mean(0), rtol=1e-9, atol=1e-9)

    result = export_openpi(mixture, "pi0", image_key="image", wrist_key="wrist_image", video="lossless")
    ns = _openpi_stubs()
    exec(compile(result.config_file.read_text(), "block", "exec"), ns)
    cfg = ns["_CONFIGS_DICT"][result.config_name]
    data = cfg.data.create(Path("/assets"), cfg.model)
    ((_, repack),) = data.repack_transforms[1]
    assert data.action_sequence_keys == ("actions",)
    assert (repack["observation/state"], repack["actions"]) == ("state", "actions")

    labels = read_labels(out / "labels.jsonl")
    job = prepare_rlds(out / "D_A", "tread_d_a", "D_A", list(labels.values()), labels_path=out / "labels.jsonl")
    assert job.spec["numbers"] == {"state": "state", "action": "actions"}

    path = mixture / MIXTURE_FILE
    read = load_mixture_data(Mixture.load(path), path, DataSettings(image_size=8), lambda t: np.zeros((len(t), 384)))
    assert [d.name for d in read.domains] == ["D", "D_A"] and read.state_dim == 8
    assert all(d.actions.shape[1] == 7 for d in read.domains)

    bad = cli.invoke(app, ["hooks", "lerobot", "--mixture", str(mixture)])
    assert one_line_error(bad) == (
        f"error: {mixture / 'meta/info.json'}: field 'features': lerobot's policies read 'observation.state' where "
        "this mixture has 'state', 'action' where this mixture has 'actions' (openpi's LIBERO names): train it "
        "with `tread hooks openpi`"
    )


def test_a_d_without_any_episode_is_one_line(v21_dataset: Path, tmp_path: Path) -> None:
    root = copy_of(v21_dataset, tmp_path / "notasks")
    for e in range(len(LENGTHS)):
        edit_jsonl(root / "meta/episodes.jsonl", e, tasks=[])
    with pytest.raises(DatasetError) as info:
        open_source(root).d_copy(tmp_path, "hardlink")
    assert str(info.value) == (
        f"{root}: no episode can be in D (7 left out; first: {root / 'meta/episodes.jsonl'}: episode 0: "
        "field 'tasks': no task, so it cannot be in D)"
    )
    assert not (tmp_path / "D").exists()
