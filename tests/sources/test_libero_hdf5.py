"""LIBERO / robomimic HDF5 input: the source, dispatch, `tread convert libero`, relabelling an HDF5
file end to end, and bad demos failing alone.

The synthetic files follow LIBERO's layout with 64x64 images that show a 16-bit code per frame as
4 x 4 black/white blocks (tread_local/testing/coded_frames.py), stored rotated 180 degrees as LIBERO's
OpenGL renders leave them; a rotation reverses the code's bits, so orientation is checkable and the
codes survive lossy video.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import one_line_error
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.episodes import EpisodeError
from tread_local.formats.lerobot_v3 import DatasetError, write_dataset
from tread_local.labels import read_labels
from tread_local.sources import open_source
from tread_local.sources.copy import SOURCE_MAP_PATH
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.sources.libero_hdf5 import AGENT_CAMERA, WRIST_CAMERA, open_libero_hdf5
from tread_local.testing.coded_frames import coded_episode, frame_code, read_codes
from tread_local.testing.source_writers import INSTRUCTION, expected_arrays, upright, write_libero

cli = CliRunner()


def state_of(tag: int, length: int) -> np.ndarray:
    a = expected_arrays(tag, length)
    return np.concatenate([a["ee_pos"], a["ee_ori"], a["gripper_states"]], axis=1).astype(np.float32)


def reversed16(code: int) -> int:
    return int(f"{code:016b}"[::-1], 2)


@pytest.fixture(scope="module")
def libero_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_libero(tmp_path_factory.mktemp("libero") / "put_bowl_demo.hdf5", {0: 12, 1: 18, 2: 24})


# ------------------------------------------------------------------------------------ source


def test_episodes_instruction_fps_length_and_arrays(libero_file: Path) -> None:
    episodes = open_libero_hdf5(libero_file)
    assert [(ep.index, ep.length) for ep in episodes] == [(0, 12), (1, 18), (2, 24)]
    for ep in episodes:
        assert ep.instruction == INSTRUCTION and ep.fps == 20 and ep.source == str(libero_file)
        assert ep.cameras == (AGENT_CAMERA, WRIST_CAMERA)
        arrays = ep.arrays()
        assert list(arrays) == ["observation.state", "action"]
        np.testing.assert_array_equal(arrays["observation.state"], state_of(ep.index, ep.length))
        np.testing.assert_array_equal(
            arrays["action"], expected_arrays(ep.index, ep.length)["actions"].astype(np.float32)
        )
        assert arrays["observation.state"].dtype == arrays["action"].dtype == np.float32


def test_images_are_rotated_upright_unless_told_not_to(libero_file: Path) -> None:
    ep = open_libero_hdf5(libero_file)[1]
    want = upright(1, ep.length)
    for camera in ep.cameras:
        picked = [5, 0, 17, 5]  # any order, repeats allowed
        frames = ep.frames(camera, picked)
        assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8
        np.testing.assert_array_equal(frames, want[camera][picked])
        assert read_codes(frames) == [frame_code(ep.cameras.index(camera), 1, i) for i in picked]
    raw = open_libero_hdf5(libero_file, unflip=False)[1]
    frames = raw.frames(AGENT_CAMERA, range(raw.length))
    np.testing.assert_array_equal(frames, want[AGENT_CAMERA][:, ::-1, ::-1])
    assert read_codes(frames) == [reversed16(frame_code(0, 1, i)) for i in range(raw.length)]


def test_camera_choice_comes_first_and_unknown_cameras_are_refused(libero_file: Path) -> None:
    assert open_libero_hdf5(libero_file, WRIST_CAMERA)[0].cameras == (WRIST_CAMERA, AGENT_CAMERA)
    with pytest.raises(DatasetError, match=r"unknown camera key 'top'.*observation\.images\.image2"):
        open_libero_hdf5(libero_file, "top")


def test_demos_are_ordered_by_number(tmp_path: Path) -> None:
    path = write_libero(tmp_path / "d.hdf5", {10: 6, 2: 7, 9: 8, 0: 9, 1: 10})
    episodes = open_libero_hdf5(path)
    assert [(ep.index, ep.length) for ep in episodes] == [(0, 9), (1, 10), (2, 7), (3, 8), (4, 6)]
    tags = [read_codes(ep.frames(AGENT_CAMERA, [0]))[0] >> 8 for ep in episodes]
    assert tags == [0, 1, 2, 9, 10]  # demo_10 after demo_9


def test_a_folder_of_files_continues_the_indices(tmp_path: Path) -> None:
    folder = tmp_path / "suite"
    folder.mkdir()
    write_libero(folder / "b_open_drawer_demo.hdf5", {0: 5, 1: 6}, instruction="open the drawer", tag0=8)
    write_libero(folder / "a_put_bowl_demo.hdf5", {0: 7, 1: 8, 2: 9})
    (folder / "notes.txt").write_text("not a demo file")
    source = open_source(folder)
    assert source.format == "libero_hdf5"
    episodes = source.episodes(None, tmp_path)
    assert [(ep.index, ep.length, ep.instruction) for ep in episodes] == [
        (0, 7, INSTRUCTION), (1, 8, INSTRUCTION), (2, 9, INSTRUCTION),
        (3, 5, "open the drawer"), (4, 6, "open the drawer"),
    ]  # fmt: skip
    assert episodes[3].source == str(folder / "b_open_drawer_demo.hdf5")
    assert read_codes(episodes[4].frames(AGENT_CAMERA, [2])) == [frame_code(0, 9, 2)]


def test_frames_identity_is_the_demos_images_wherever_the_file_lies(tmp_path: Path) -> None:
    """The file's name, the demo's image dataset (shape, bytes stored) and a digest of three stored frames: the same
    when the file is opened again or copied elsewhere, other when the demo's pixels are rewritten in place (an
    uncompressed file keeps every size) or read in the other orientation."""
    path = write_libero(tmp_path / "put_bowl_demo.hdf5", {0: 12, 1: 18})

    def identities(source: Path, **options: object) -> dict[int, dict[str, str]]:
        episodes = open_source(source, options).episodes(None, tmp_path)
        return {ep.index: {c: ep.frames_identity(c) for c in ep.cameras} for ep in episodes}

    first = identities(path)
    assert first[1][AGENT_CAMERA].startswith("put_bowl_demo.hdf5 data/demo_1/obs/agentview_rgb uint8[18, 64, 64, 3] ")
    assert identities(path) == first
    (tmp_path / "elsewhere").mkdir()
    copied = Path(shutil.copy(path, tmp_path / "elsewhere" / path.name))
    assert identities(copied) == first and identities(copied.parent) == first  # the file, or its folder
    assert identities(copied, unflip=False)[0][AGENT_CAMERA] != first[0][AGENT_CAMERA]

    with h5py.File(copied, "r+") as f:
        ds = f["data/demo_1/obs/agentview_rgb"]
        ds[9] = 255 - ds[9]  # the middle frame, in place
    changed = identities(copied)
    assert [e for e in first if changed[e] != first[e]] == [1] and changed[1][WRIST_CAMERA] == first[1][WRIST_CAMERA]
    assert os.path.getsize(copied) == os.path.getsize(path)


def test_fps_is_the_control_rate_unless_given(tmp_path: Path) -> None:
    assert open_libero_hdf5(write_libero(tmp_path / "a.hdf5", {0: 4}, control_freq=10))[0].fps == 10
    assert open_libero_hdf5(write_libero(tmp_path / "b.hdf5", {0: 4}, control_freq=None))[0].fps == 20
    assert open_libero_hdf5(tmp_path / "a.hdf5", fps=15)[0].fps == 15
    assert open_source(tmp_path / "a.hdf5", {"fps": 15}).episodes(None, tmp_path)[0].fps == 15  # source.options


def test_dispatch_picks_the_reader(libero_file: Path, tmp_path: Path) -> None:
    lerobot = tmp_path / "lerobot"
    write_dataset(lerobot, fps=10, episodes=[coded_episode(0, 5, "wipe the table")])
    assert open_source(lerobot).format == "lerobot_v3" and open_source(libero_file).format == "libero_hdf5"
    assert [ep.instruction for ep in open_source(lerobot).episodes(None, tmp_path)] == ["wipe the table"]
    (tmp_path / "photos").mkdir()
    with pytest.raises(
        DatasetError, match=r"not a LeRobot v3\.0 dataset \(no meta/info\.json\) nor a folder of LIBERO HDF5"
    ):
        open_source(tmp_path / "photos")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match=r"need a LeRobot v3\.0 folder or a LIBERO HDF5 file"):
        open_source(tmp_path / "notes.txt")


def test_not_a_libero_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"this is not HDF5\n")
    with pytest.raises(DatasetError, match=f"^{junk}: not an HDF5 file"):
        open_source(junk).episodes(None, tmp_path)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(DatasetError, match=r"other\.h5: not a LIBERO/robomimic demo file \(no group 'data'\)"):
        open_source(tmp_path / "other.h5").episodes(None, tmp_path)
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("data")
    with pytest.raises(DatasetError, match=r"holds no demos \(data/demo_<i>\)"):
        open_source(tmp_path / "empty.hdf5").episodes(None, tmp_path)


@pytest.fixture(scope="module")
def bad_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """demo_0 and demo_5 are fine; 1 has no agent-view images, 2 has one frame, 3 NaN actions,
    4 actions of the wrong width, 6 no frames at all."""
    path = write_libero(
        tmp_path_factory.mktemp("bad") / "bad_demo.hdf5", {0: 14, 1: 10, 2: 1, 3: 10, 4: 10, 5: 16, 6: 0}
    )
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/agentview_rgb"]
        f["data/demo_3/actions"][4, 2] = np.nan
        del f["data/demo_4/actions"]
        f["data/demo_4/actions"] = np.zeros((10, 6))
    return path


def test_bad_demos_fail_alone_at_their_first_read(bad_file: Path) -> None:
    episodes = open_libero_hdf5(bad_file)
    assert [ep.length for ep in episodes] == [14, 10, 1, 10, 10, 16, 0]
    for good in (episodes[0], episodes[5]):
        assert (
            good.frames(AGENT_CAMERA, [0]).shape == (1, 64, 64, 3) and good.arrays()["action"].shape[0] == good.length
        )
    problems = {
        1: "field 'data/demo_1/obs/agentview_rgb': missing (a demo needs image observations)",
        2: "field 'data/demo_2/actions': 1 frame; a demo needs at least 2",
        3: "field 'data/demo_3/actions': 1 NaN or infinite values (first at row 4)",
        4: "field 'data/demo_4/actions': float64 (10, 6), need numbers (T, 7)",
    }
    for index, problem in problems.items():
        for read in (lambda ep: ep.frames(WRIST_CAMERA, [0]), lambda ep: ep.arrays()):
            with pytest.raises(EpisodeError) as info:
                read(episodes[index])
            assert str(info.value) == f"{bad_file}: episode {index}: {problem}"
    with pytest.raises(EpisodeError, match="field 'data/demo_6/actions': 0 frames"):
        episodes[6].arrays()


# ------------------------------------------------------------------------------------ convert


def _load_lerobot(root: Path):
    pytest.importorskip("lerobot")
    pytest.importorskip("torchcodec")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="torchcodec")


def test_converted_dataset_reads_back_in_lerobot(libero_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "put_bowl"
    result = cli.invoke(app, ["convert", "libero", str(libero_file), "--output", str(out)])
    assert result.exit_code == 0, result.output
    info = json.loads((out / "meta/info.json").read_text())
    assert info["fps"] == 20 and info["robot_type"] == "panda"
    assert info["features"]["observation.state"]["shape"] == [8] and info["features"]["action"]["shape"] == [7]
    assert [k for k, ft in info["features"].items() if ft["dtype"] == "video"] == [AGENT_CAMERA, WRIST_CAMERA]
    dataset = _load_lerobot(out)
    assert dataset.num_episodes == 3 and dataset.fps == 20
    position, worst = 0, 0.0
    for ep in open_libero_hdf5(libero_file):
        items = [dataset[position + i] for i in range(ep.length)]
        position += ep.length
        assert {item["task"] for item in items} == {INSTRUCTION}
        np.testing.assert_array_equal(np.stack([it["action"].numpy() for it in items]), ep.arrays()["action"])
        np.testing.assert_array_equal(
            np.stack([it["observation.state"].numpy() for it in items]), ep.arrays()["observation.state"]
        )
        for c, camera in enumerate(ep.cameras):
            got = np.stack([(it[camera].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items])
            assert read_codes(got) == [frame_code(c, ep.index, i) for i in range(ep.length)]  # upright, in order
            worst = max(worst, float(np.abs(got.astype(int) - ep.frames(camera, range(ep.length))).mean()))
    assert worst < 8  # lossy video (CRF 30), per-pixel mean error
    source_map = json.loads((out / SOURCE_MAP_PATH).read_text())
    assert [(e["source_episode"], e["demo"]) for e in source_map["episodes"]] == [
        (0, "demo_0"),
        (1, "demo_1"),
        (2, "demo_2"),
    ]


def test_no_unflip_and_fps_options(libero_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    result = cli.invoke(app, ["convert", "libero", str(libero_file), "-o", str(out), "--fps", "10", "--no-unflip"])
    assert result.exit_code == 0, result.output
    copy = open_lerobot_v3(out)
    assert copy[0].fps == 10
    assert read_codes(copy[0].frames(AGENT_CAMERA, [0, 3])) == [reversed16(frame_code(0, 0, i)) for i in (0, 3)]


def test_an_existing_complete_copy_is_kept_until_the_source_changes(tmp_path: Path) -> None:
    path = write_libero(tmp_path / "a.hdf5", {0: 6, 1: 7})
    first = open_source(path).d_copy(tmp_path, "hardlink")
    assert not first.reused and first.source_episodes == (0, 1) and first.frames == 13
    again = open_source(path).d_copy(tmp_path, "hardlink")
    assert again.reused and again.source_episodes == (0, 1) and again.frames == 13
    assert not open_source(path, {"unflip": False}).d_copy(tmp_path, "hardlink").reused  # other options, another copy
    write_libero(path, {0: 6, 1: 7, 2: 8})
    changed = open_source(path).d_copy(tmp_path, "hardlink")
    assert not changed.reused and changed.source_episodes == (0, 1, 2)
    (tmp_path / "D" / SOURCE_MAP_PATH).unlink()  # as a conversion killed before its end leaves it
    assert not open_source(path).d_copy(tmp_path, "hardlink").reused


def test_convert_skips_bad_demos_and_says_so(bad_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "bad"
    result = cli.invoke(app, ["convert", "libero", str(bad_file), "-o", str(out)])
    assert result.exit_code == 1, result.output
    assert "data/demo_1/obs/agentview_rgb" in result.output and "data/demo_3/actions" in result.output
    assert "2 episodes" in result.output and "5 skipped" in result.output
    source_map = json.loads((out / SOURCE_MAP_PATH).read_text())
    assert [e["demo"] for e in source_map["episodes"]] == ["demo_0", "demo_5"]
    assert [e["demo"] for e in source_map["skipped"]] == ["demo_1", "demo_2", "demo_3", "demo_4", "demo_6"]
    copy = open_lerobot_v3(out)
    assert [ep.length for ep in copy] == [14, 16]
    assert read_codes(copy[1].frames(AGENT_CAMERA, [0])) == [frame_code(0, 5, 0)]


def test_convert_errors_are_one_line(libero_file: Path, tmp_path: Path) -> None:
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"\x89PNG not hdf5")
    assert "not an HDF5 file" in one_line_error(
        cli.invoke(app, ["convert", "libero", str(junk), "-o", str(tmp_path / "o")])
    )
    keep = tmp_path / "my_files"
    keep.mkdir()
    (keep / "thesis.tex").write_text("precious")
    line = one_line_error(cli.invoke(app, ["convert", "libero", str(libero_file), "-o", str(keep)]))
    assert "is not a LeRobot dataset; refusing to replace it" in line and (keep / "thesis.tex").exists()
    no_task = write_libero(tmp_path / "no_task.hdf5", {0: 5}, instruction=None)
    line = one_line_error(cli.invoke(app, ["convert", "libero", str(no_task), "-o", str(tmp_path / "o")]))
    assert "no demo could be converted" in line and "problem_info" in line


# ------------------------------------------------------------------------------------ relabel


def relabel(*args: str):
    return cli.invoke(app, ["relabel", *args])


@pytest.fixture(scope="module")
def relabelled(bad_file: Path, tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    """`tread relabel` on the file with bad demos, once: only its two good demos reach the model."""
    out = tmp_path_factory.mktemp("relabel") / "out"
    return relabel("--dataset", str(bad_file), "--output", str(out)), out


def test_relabel_an_hdf5_file_end_to_end(relabelled, bad_file: Path) -> None:
    _, out = relabelled
    labels = read_labels(out / "labels.jsonl")
    done = [r for r in labels.values() if r.status == "done"]
    assert [(r.episode_index, r.instruction, r.fps, r.length) for r in done] == [
        (0, INSTRUCTION, 20, 14),
        (5, INSTRUCTION, 20, 16),
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert [x["name"] for x in summary["exports"]] == ["D", "D_A", "D_H", "D_L"]
    # D, the LeRobot copy D_A and D_H point into, holds the readable demos 0 and 5 as its episodes 0 and 1.
    source = {ep.index: ep for ep in open_libero_hdf5(bad_file)}
    copy = open_lerobot_v3(out / "D")
    assert [(ep.length, ep.instruction) for ep in copy] == [(14, INSTRUCTION), (16, INSTRUCTION)]
    segments = [(r.episode_index, s) for r in done for s in r.segments]
    for name, task_of in (("D_A", lambda s: s.label), ("D_H", lambda s: s.chosen)):
        derived = open_lerobot_v3(out / name)
        assert len(derived) == len(segments)
        for sub, (index, seg) in zip(derived, segments, strict=True):
            assert sub.instruction == task_of(seg) and sub.length == seg.end_frame - seg.start_frame
            arrays = source[index].arrays()
            for key in ("observation.state", "action"):
                np.testing.assert_array_equal(sub.arrays()[key], arrays[key][seg.start_frame : seg.end_frame])
            for c, camera in enumerate(sub.cameras):
                codes = read_codes(sub.frames(camera, range(sub.length)))
                assert codes == [frame_code(c, index, i) for i in range(seg.start_frame, seg.end_frame)]


def test_bad_demos_fail_alone_in_a_relabel(relabelled, bad_file: Path) -> None:
    result, out = relabelled
    assert result.exit_code == 1, result.output
    labels = read_labels(out / "labels.jsonl")
    assert sorted(labels) == list(range(7)) and [i for i, r in labels.items() if r.status == "done"] == [0, 5]
    fields = {1: "data/demo_1/obs/agentview_rgb", 3: "data/demo_3/actions", 4: "data/demo_4/actions"}
    for index, field in fields.items():
        assert labels[index].failed_stage == "decompose"
        assert labels[index].error.startswith(f"{bad_file}: episode {index}: field '{field}'"), labels[index].error
    assert "missing" in labels[1].error and "NaN" in labels[3].error and "need numbers (T, 7)" in labels[4].error
    for index in (2, 6):  # 1 and 0 frames: too short for the pipeline's minimum segment, or for the source
        assert labels[index].status == "failed" and labels[index].error.startswith(f"{bad_file}: episode {index}: ")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 2 and summary["failed"] == 5


def test_export_rebuilds_d_a_from_labels_and_keeps_d(relabelled, bad_file: Path, tmp_path: Path) -> None:
    _, out = relabelled
    again = Path(shutil.copytree(out, tmp_path / "out", ignore=shutil.ignore_patterns("D_*")))
    folder = os.stat(again / "D").st_ino
    result = cli.invoke(app, ["export", "--dataset", str(bad_file), "--output", str(again)])
    assert result.exit_code == 0, result.output
    assert os.stat(again / "D").st_ino == folder  # complete and current: not converted again
    assert len(open_lerobot_v3(again / "D_A")) == len(open_lerobot_v3(out / "D_A"))


def test_relabel_errors_for_hdf5_input(tmp_path: Path, tiny_model: Path) -> None:
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not hdf5")
    line = one_line_error(relabel("--dataset", str(junk), "--output", str(tmp_path / "o1")))
    assert line == f"error: {junk}: not an HDF5 file (LIBERO demos are HDF5)"
    no_task = write_libero(tmp_path / "no_task.hdf5", {0: 5, 1: 6}, instruction=None)
    result = relabel("--dataset", str(no_task), "--output", str(tmp_path / "o2"))
    assert result.exit_code == 1, result.output
    labels = read_labels(tmp_path / "o2" / "labels.jsonl")
    assert all(
        r.status == "failed" and "no instruction" in r.error and str(no_task) in r.error for r in labels.values()
    )
