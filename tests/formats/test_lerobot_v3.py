"""LeRobot v3.0 reader, writers and source adapter on small synthetic datasets (no lerobot needed).

Every frame carries a 16-bit code (camera, episode, frame) as a 4x4 grid of black/white 16-pixel
blocks, which survives lossy coding, so a decoded frame tells which source frame it is
(tread_local/testing/coded_frames.py).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import _set_episode_column
from hypothesis import given, settings
from hypothesis.extra import numpy as npst

from tread_local.episodes import EpisodeError
from tread_local.errors import TreadError
from tread_local.formats.lerobot_v3 import (
    DatasetError,
    LeRobotV3Dataset,
    SubEpisode,
    write_dataset,
    write_subepisodes,
    writer,
)
from tread_local.formats.stats import _image_stats, exact_stats
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.testing.coded_frames import CAMERAS, FPS, SIDE, coded_episode, frame_code, read_codes

LENGTHS = (20, 17, 23)
TASKS = ("pick up the red block", "open the drawer", "pick up the red block")


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lerobot") / "source"
    write_dataset(root, fps=FPS, episodes=[coded_episode(e, n, TASKS[e]) for e, n in enumerate(LENGTHS)])
    return root


@pytest.fixture
def broken(source: Path, tmp_path: Path) -> Path:
    """A private copy of the source dataset, for tests that damage it."""
    return Path(shutil.copytree(source, tmp_path / "broken"))


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------ reader


def test_round_trip_metadata_arrays_and_frames(source: Path) -> None:
    ds = LeRobotV3Dataset(source)
    assert ds.fps == FPS and ds.video_keys == CAMERAS
    assert ds.numeric_keys == ("observation.state", "action", "next.reward")
    assert ds.tasks == ("pick up the red block", "open the drawer")
    assert [(m.index, m.tasks, m.length) for m in ds.episodes] == [(e, (TASKS[e],), n) for e, n in enumerate(LENGTHS)]
    info = json.loads((source / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == sum(LENGTHS)
    assert info["features"]["observation.state"] == {
        "dtype": "float32", "shape": [4], "names": ["state_0", "state_1", "state_2", "state_3"]
    }  # fmt: skip
    assert info["features"]["next.reward"]["shape"] == [1]
    assert info["features"][CAMERAS[0]]["info"]["video.codec"] == "h264"

    for e, n in enumerate(LENGTHS):
        expected = coded_episode(e, n, TASKS[e])
        arrays = ds.read_arrays(e)
        np.testing.assert_array_equal(arrays["observation.state"], expected.arrays["observation.state"])
        np.testing.assert_array_equal(arrays["action"], expected.arrays["action"])
        np.testing.assert_array_equal(arrays["next.reward"], expected.arrays["next.reward"][:, None])
        for c, key in enumerate(CAMERAS):
            frames = ds.decode_frames(e, key, range(n))
            assert frames.shape == (n, SIDE, SIDE, 3) and frames.dtype == np.uint8
            assert read_codes(frames) == [frame_code(c, e, i) for i in range(n)]
            assert np.abs(frames.astype(int) - expected.frames[key]).mean() < 8  # lossy, but close


def test_frames_come_back_in_the_order_asked(source: Path) -> None:
    ds = LeRobotV3Dataset(source)
    asked = [15, 3, 3, 0, 22, 7]
    assert read_codes(ds.decode_frames(2, CAMERAS[1], asked)) == [frame_code(1, 2, i) for i in asked]


def test_table_rows_and_exact_stats(source: Path) -> None:
    ds = LeRobotV3Dataset(source)
    rows = pq.read_table(source / "data/chunk-000/file-000.parquet")
    assert rows["index"].to_pylist() == list(range(sum(LENGTHS)))
    assert rows["task_index"].to_pylist() == [0] * 20 + [1] * 17 + [0] * 23
    table = ds.episode_table(1)
    np.testing.assert_allclose(table["timestamp"].to_numpy(), np.arange(17) / FPS, rtol=1e-6)

    stats = json.loads((source / "meta/stats.json").read_text())
    actions = np.concatenate([ds.read_arrays(e)["action"] for e in range(3)]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0))
    np.testing.assert_allclose(stats["action"]["q90"], np.quantile(actions, 0.9, axis=0))
    assert stats["action"]["count"] == [sum(LENGTHS)]
    assert np.asarray(stats[CAMERAS[0]]["mean"]).shape == (3, 1, 1)
    episode = ds.episode_stats(1)
    pixels = coded_episode(1, 17, "").frames[CAMERAS[1]].reshape(-1, 3) / 255.0
    for name, value in [("min", pixels.min(0)), ("std", pixels.std(0)), ("q10", np.quantile(pixels, 0.1, axis=0))]:
        np.testing.assert_allclose(episode[CAMERAS[1]][name].reshape(3), value)
    np.testing.assert_allclose(episode["action"]["std"], ds.read_arrays(1)["action"].astype(np.float64).std(0))
    assert episode["frame_index"]["max"].tolist() == [16]


def test_av1_round_trip(tmp_path: Path) -> None:
    write_dataset(tmp_path / "av1", fps=FPS, episodes=[coded_episode(0, 8, "t", CAMERAS[:1])], vcodec="libsvtav1")
    ds = LeRobotV3Dataset(tmp_path / "av1")
    assert ds.features[CAMERAS[0]]["info"]["video.codec"] == "av1"
    assert read_codes(ds.decode_frames(0, CAMERAS[0], range(8))) == [frame_code(0, 0, i) for i in range(8)]


def test_a_small_time_offset_still_finds_the_nearest_frame(broken: Path) -> None:
    _set_episode_column(broken, f"videos/{CAMERAS[0]}/from_timestamp", [0.0, 0.04, 0.0])  # < half a frame
    frames = LeRobotV3Dataset(broken).decode_frames(1, CAMERAS[0], [0, 5, 16])
    assert read_codes(frames) == [frame_code(0, 1, i) for i in (0, 5, 16)]


# ------------------------------------------------------------------------------------ source adapter


def test_open_lerobot_v3_builds_lazy_episodes(source: Path) -> None:
    episodes = open_lerobot_v3(source)
    assert [(e.index, e.instruction, e.length, e.fps) for e in episodes] == [
        (i, TASKS[i], n, FPS) for i, n in enumerate(LENGTHS)
    ]
    assert episodes[0].cameras == CAMERAS and episodes[0].source == str(source)
    assert read_codes(episodes[1].frames(CAMERAS[0], [4, 2])) == [frame_code(0, 1, 4), frame_code(0, 1, 2)]
    np.testing.assert_array_equal(episodes[2].arrays()["action"], coded_episode(2, 23, "").arrays["action"])

    wrist_first = open_lerobot_v3(source, camera=CAMERAS[1])
    assert wrist_first[0].cameras == (CAMERAS[1], CAMERAS[0])


# ------------------------------------------------------------------------------------ sub-episodes

ITEMS = [
    SubEpisode(source_episode=0, start=0, end=8, task="reach for the red block"),
    SubEpisode(source_episode=2, start=5, end=23, task="lift the red block"),
    SubEpisode(source_episode=1, start=16, end=17, task="reach for the red block"),
    SubEpisode(source_episode=0, start=8, end=20, task="grasp it"),
]


def test_subepisodes_equal_the_source_ranges(source: Path, tmp_path: Path) -> None:
    report = write_subepisodes(source, tmp_path / "derived", ITEMS)
    src, out = LeRobotV3Dataset(source), LeRobotV3Dataset(tmp_path / "derived")
    assert out.tasks == ("reach for the red block", "lift the red block", "grasp it")
    assert [(m.index, m.tasks, m.length) for m in out.episodes] == [
        (n, (it.task,), it.end - it.start) for n, it in enumerate(ITEMS)
    ]
    assert (report.episodes, report.frames) == (4, 39)
    for n, item in enumerate(ITEMS):
        want = {k: v[item.start : item.end] for k, v in src.read_arrays(item.source_episode).items()}
        got = out.read_arrays(n)
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])
        for key in CAMERAS:
            span = range(item.start, item.end)
            # Same mp4, same decoder: bit-identical frames.
            np.testing.assert_array_equal(
                out.decode_frames(n, key, range(len(span))), src.decode_frames(item.source_episode, key, span)
            )
            ref = out.episode(n).videos[key]
            assert ref.from_timestamp == src.episode(item.source_episode).videos[key].from_timestamp + item.start / FPS
        rows = out.episode_table(n)
        assert rows["frame_index"].to_pylist() == list(range(item.end - item.start))
        np.testing.assert_allclose(rows["timestamp"].to_numpy(), np.arange(item.end - item.start) / FPS, rtol=1e-6)
        assert rows["episode_index"].to_pylist() == [n] * (item.end - item.start)
        assert rows["task_index"].to_pylist() == [out.tasks.index(item.task)] * (item.end - item.start)
        assert out.episode_stats(n)[CAMERAS[0]].keys() == src.episode_stats(item.source_episode)[CAMERAS[0]].keys()
        for name, value in src.episode_stats(item.source_episode)[CAMERAS[0]].items():
            np.testing.assert_array_equal(out.episode_stats(n)[CAMERAS[0]][name], value)
    everything = pq.read_table(tmp_path / "derived/data/chunk-000/file-000.parquet")
    assert everything["index"].to_pylist() == list(range(39))
    stats = json.loads((tmp_path / "derived/meta/stats.json").read_text())
    states = np.concatenate([out.read_arrays(n)["observation.state"] for n in range(4)]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["min"], states.min(0))
    np.testing.assert_allclose(stats["observation.state"]["q10"], np.quantile(states, 0.1, axis=0))
    assert stats["index"]["max"] == [38]


def test_subepisodes_of_subepisodes(source: Path, tmp_path: Path) -> None:
    write_subepisodes(source, tmp_path / "first", ITEMS, video_mode="symlink")
    write_subepisodes(tmp_path / "first", tmp_path / "second", [SubEpisode(1, 2, 10, "lift")], video_mode="symlink")
    frames = LeRobotV3Dataset(tmp_path / "second").decode_frames(0, CAMERAS[0], range(8))
    assert read_codes(frames) == [frame_code(0, 2, 5 + 2 + i) for i in range(8)]  # ITEMS[1] starts at 5
    link = tmp_path / "second/videos" / CAMERAS[0] / "chunk-000/file-002.mp4"
    assert link.resolve() == (source / "videos" / CAMERAS[0] / "chunk-000/file-002.mp4").resolve()


def test_video_modes(source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    video = "videos/observation.images.front/chunk-000/file-000.mp4"
    items = ITEMS[:1]  # only episode 0's files are needed
    hard = write_subepisodes(source, tmp_path / "hard", items)
    assert os.stat(tmp_path / "hard" / video).st_ino == os.stat(source / video).st_ino
    assert not (tmp_path / "hard/videos/observation.images.front/chunk-000/file-001.mp4").exists()

    link = write_subepisodes(source, tmp_path / "sub" / "link", items, video_mode="symlink")
    target = os.readlink(tmp_path / "sub/link" / video)
    assert not os.path.isabs(target) and (tmp_path / "sub/link" / video).resolve() == (source / video).resolve()
    assert link.output_bytes == hard.output_bytes  # links cost nothing

    copy = write_subepisodes(source, tmp_path / "copy", items, video_mode="copy")
    assert os.stat(tmp_path / "copy" / video).st_ino != os.stat(source / video).st_ino
    assert (tmp_path / "copy" / video).read_bytes() == (source / video).read_bytes()
    copied = sum((source / "videos" / k / "chunk-000/file-000.mp4").stat().st_size for k in CAMERAS)
    assert copy.output_bytes == hard.output_bytes + copied
    assert copy.source_bytes == sum(p.stat().st_size for p in source.rglob("*") if p.is_file())
    assert copy.ratio == copy.output_bytes / copy.source_bytes

    def no_cross_device_links(src: str, dst: str) -> None:
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", no_cross_device_links)
    fallback = write_subepisodes(source, tmp_path / "fallback", items)
    assert fallback.output_bytes == copy.output_bytes
    assert (tmp_path / "fallback" / video).read_bytes() == (source / video).read_bytes()


def test_write_is_atomic(source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "derived"
    write_subepisodes(source, out, ITEMS[:2])
    before = _tree(out)
    original_add = writer._DatasetBuilder.add_episode

    def fail_on_third(self, *args, **kwargs):
        if self.episodes == 2:
            raise RuntimeError("disk full")
        return original_add(self, *args, **kwargs)

    monkeypatch.setattr(writer._DatasetBuilder, "add_episode", fail_on_third)
    with pytest.raises(RuntimeError, match="disk full"):
        write_subepisodes(source, out, ITEMS)
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["derived"]  # no staging folder left

    monkeypatch.undo()
    write_subepisodes(source, out, ITEMS)  # a complete write replaces the old dataset
    assert len(LeRobotV3Dataset(out).episodes) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["derived"]


def test_only_a_dataset_an_empty_folder_or_no_folder_is_replaced(
    source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The writers replace a folder whole: one holding other files, the working folder or one that contains it is
    refused (one line, a TreadError) before anything is read or written, and left as it was."""
    mine = tmp_path / "mine"
    (mine / "sub").mkdir(parents=True)
    (mine / "notes.txt").write_text("notes")
    (mine / "sub" / "thesis.tex").write_text("precious")
    before = _tree(mine)

    def untouched():
        raise AssertionError("an episode was read for a folder that is refused")
        yield

    with pytest.raises(TreadError, match=r"mine: exists and is not a LeRobot dataset; refusing to replace it"):
        write_subepisodes(source, mine, ITEMS[:1])
    with pytest.raises(TreadError, match=r"it holds no meta/info\.json"):
        write_dataset(mine, fps=FPS, episodes=untouched())
    assert _tree(mine) == before and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # nothing staged

    (tmp_path / "empty").mkdir()
    write_subepisodes(source, tmp_path / "empty", ITEMS[:1])  # an empty folder is as good as none
    write_subepisodes(source, tmp_path / "empty", ITEMS[:2])  # and then a dataset: replaced
    assert len(LeRobotV3Dataset(tmp_path / "empty").episodes) == 2

    monkeypatch.chdir(tmp_path / "empty")  # a dataset, but the working folder: "." and its parent are refused
    for folder in (Path("."), Path(".."), tmp_path / "empty"):
        with pytest.raises(TreadError, match=r"is the working folder or contains it; refusing to replace it"):
            write_subepisodes(source, folder, ITEMS[:1])
    assert len(LeRobotV3Dataset(tmp_path / "empty").episodes) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "mine"]  # no ".tmp-" / "..tmp-" folder


# ------------------------------------------------------------------------------------ bad input


def test_dataset_level_errors(tmp_path: Path, broken: Path) -> None:
    with pytest.raises(DatasetError, match=r"nowhere: dataset folder does not exist"):
        LeRobotV3Dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: not a LeRobot v3.0 dataset \(no meta/info.json\)"):
        LeRobotV3Dataset(tmp_path / "empty")
    info_path = broken / "meta/info.json"
    info_path.write_text(json.dumps({**json.loads(info_path.read_text()), "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match=r"meta/info.json: field 'codebase_version' is 'v2.1'"):
        LeRobotV3Dataset(broken)


def test_unknown_camera_lists_the_keys(source: Path) -> None:
    message = rf"meta/info.json: unknown camera key 'top' \(field 'features'; video keys: {CAMERAS[0]}, {CAMERAS[1]}\)"
    with pytest.raises(DatasetError, match=message):
        open_lerobot_v3(source, camera="top")
    with pytest.raises(DatasetError, match=message):
        LeRobotV3Dataset(source).decode_frames(0, "top", [0])


def test_missing_video_file(broken: Path, tmp_path: Path) -> None:
    (broken / "videos" / CAMERAS[1] / "chunk-000/file-001.mp4").unlink()
    episodes = open_lerobot_v3(broken)  # lazy: opening still works
    message = rf"file-001.mp4: episode 1: video file missing \(fields 'videos/{CAMERAS[1]}/chunk_index'"
    with pytest.raises(EpisodeError, match=message):
        episodes[1].frames(CAMERAS[1], [0])
    with pytest.raises(EpisodeError, match=message):
        write_subepisodes(broken, tmp_path / "out", ITEMS)
    assert not (tmp_path / "out").exists()


def test_episode_without_task_is_kept_with_an_empty_instruction(broken: Path) -> None:
    """Only that episode can fail later (the decompose stage names it); the others stay usable."""
    _set_episode_column(broken, "tasks", [["a"], ["b"], []])
    assert [ep.instruction for ep in open_lerobot_v3(broken)] == ["a", "b", ""]


def test_frame_far_from_any_pts(broken: Path) -> None:
    _set_episode_column(broken, f"videos/{CAMERAS[0]}/from_timestamp", [0.0, 0.0, 100.0])
    with pytest.raises(EpisodeError, match=r"episode 2: no frame within half a frame \(50.0 ms\) of frame 0 at 100"):
        LeRobotV3Dataset(broken).decode_frames(2, CAMERAS[0], [0, 1])


@pytest.mark.parametrize(
    ("item", "message"),
    [
        (SubEpisode(7, 0, 5, "t"), r"field 'source_episode': no such episode in the source \(3 episodes\)"),
        (SubEpisode(1, -1, 5, "t"), r"fields 'start'/'end': need 0 <= start < end <= length \(17\), got \[-1, 5\)"),
        (SubEpisode(1, 5, 5, "t"), r"fields 'start'/'end'.*got \[5, 5\)"),
        (SubEpisode(1, 5, 18, "t"), r"fields 'start'/'end'.*got \[5, 18\)"),
        (SubEpisode(1, 0, 5, " "), r"field 'task': empty task"),
    ],
)
def test_bad_subepisode_items(source: Path, tmp_path: Path, item: SubEpisode, message: str) -> None:
    where = rf"{source}: episode {item.source_episode}: sub-episode 1: "
    with pytest.raises(EpisodeError, match=where + message):
        write_subepisodes(source, tmp_path / "out", [ITEMS[0], item])
    assert not (tmp_path / "out").exists()


def test_output_must_not_overlap_the_source(source: Path) -> None:
    with pytest.raises(DatasetError, match="must be outside the source"):
        write_subepisodes(source, source / "derived", ITEMS)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda e: setattr(e, "task", ""), r"episode 1: field 'task': empty task"),
        (
            lambda e: e.frames.update({CAMERAS[0]: e.frames[CAMERAS[0]].astype(np.float32)}),
            rf"episode 1: field 'frames\['{CAMERAS[0]}'\]': need uint8 \(T, H, W, 3\) RGB frames, got float32",
        ),
        (lambda e: e.arrays.update(action=e.arrays["action"][:5]), r"episode 1: fields 'frames'/'arrays': lengths"),
        (lambda e: e.arrays.update(action=e.arrays["action"][:, :2]), r"episode 1: field 'action': float32 \(17, 2\)"),
        (lambda e: e.arrays.pop("action"), r"episode 1: fields 'frames'/'arrays': keys"),
    ],
)
def test_bad_new_episodes(tmp_path: Path, change, message: str) -> None:
    bad = coded_episode(1, 17, "t")
    change(bad)
    with pytest.raises(EpisodeError, match=message):
        write_dataset(tmp_path / "new", fps=FPS, episodes=[coded_episode(0, 5, "t"), bad])
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=60, deadline=None)
@given(npst.arrays(np.uint8, npst.array_shapes(min_dims=4, max_dims=4, max_side=6).map(lambda s: (*s[:3], 3))))
def test_histogram_image_stats_equal_numpy(frames: np.ndarray) -> None:
    fast = _image_stats(frames)
    exact = exact_stats(frames.reshape(-1, 3) / 255.0)
    for name, value in exact.items():
        if name != "count":
            np.testing.assert_allclose(fast[name].reshape(3), value, atol=1e-12, err_msg=name)
    assert fast["count"].tolist() == [len(frames)]
