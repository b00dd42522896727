"""Our LeRobot v3.0 reader and writers against the real lerobot 0.4.4 (torchcodec video backend).

Skipped when lerobot is not installed; scripts/setup.sh installs it for development.
"""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: a miss must fail, not download

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lerobot")
pytest.importorskip("torchcodec")

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from tread_local.formats.lerobot_v3 import LeRobotV3Dataset, SubEpisode, write_dataset, write_subepisodes
from tread_local.testing.coded_frames import coded_episode, frame_code, read_codes

FPS = 10
CAMERA = "observation.images.front"
LENGTHS = (14, 9, 12)
TASKS = ("stack the cups", "wipe the table", "stack the cups")


def _load(root: Path) -> LeRobotDataset:
    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="torchcodec")


def _frame(item: dict, key: str = CAMERA) -> np.ndarray:
    """lerobot's float CHW frame in [0, 1] back to the uint8 HWC it decoded."""
    return (item[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def made_by_lerobot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Episodes share one AV1 mp4 (lerobot's default codec and layout), so from_timestamp > 0."""
    root = tmp_path_factory.mktemp("compat") / "made_by_lerobot"
    features = {
        CAMERA: {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["a", "b", "c", "d"]},
        "action": {"dtype": "float32", "shape": (3,), "names": None},
    }
    dataset = LeRobotDataset.create("local/made_by_lerobot", fps=FPS, features=features, root=root, use_videos=True)
    for e, n in enumerate(LENGTHS):
        episode = coded_episode(e, n, TASKS[e], cameras=(CAMERA,))
        for i in range(n):
            dataset.add_frame(
                {
                    CAMERA: episode.frames[CAMERA][i],
                    "observation.state": episode.arrays["observation.state"][i],
                    "action": episode.arrays["action"][i],
                    "task": TASKS[e],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


@pytest.fixture(scope="module")
def made_by_us(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("compat") / "made_by_us"
    write_dataset(root, fps=FPS, episodes=[coded_episode(e, n, TASKS[e], (CAMERA,)) for e, n in enumerate(LENGTHS)])
    return root


def test_we_read_what_lerobot_writes(made_by_lerobot: Path) -> None:
    ours, theirs = LeRobotV3Dataset(made_by_lerobot), _load(made_by_lerobot)
    assert ours.fps == FPS and ours.video_keys == (CAMERA,) and ours.tasks == ("stack the cups", "wipe the table")
    assert [(m.tasks, m.length) for m in ours.episodes] == [((t,), n) for t, n in zip(TASKS, LENGTHS, strict=True)]
    assert max(m.videos[CAMERA].from_timestamp for m in ours.episodes) > 0  # one shared mp4
    worst = 0
    for e, n in enumerate(LENGTHS):
        expected = coded_episode(e, n, TASKS[e], (CAMERA,))
        arrays = ours.read_arrays(e)
        np.testing.assert_array_equal(arrays["observation.state"], expected.arrays["observation.state"])
        np.testing.assert_array_equal(arrays["action"], expected.arrays["action"])
        frames = ours.decode_frames(e, CAMERA, range(n))
        assert read_codes(frames) == [frame_code(0, e, i) for i in range(n)]
        start = theirs.meta.episodes[e]["dataset_from_index"]
        for i in range(n):
            # PyAV's libdav1d and the system FFmpeg behind torchcodec: same bitstream, maybe other rounding.
            worst = max(worst, int(np.abs(frames[i].astype(int) - _frame(theirs[start + i])).max()))
    assert worst <= 3


def test_lerobot_reads_what_we_write(made_by_us: Path) -> None:
    dataset = _load(made_by_us)
    assert dataset.num_episodes == len(LENGTHS) and len(dataset) == sum(LENGTHS)
    assert dataset.meta.stats["action"]["mean"].shape == (3,)
    assert dataset.meta.stats[CAMERA]["mean"].shape == (3, 1, 1)  # what lerobot's normalisation expects
    position = 0
    for e, n in enumerate(LENGTHS):
        expected = coded_episode(e, n, TASKS[e], (CAMERA,))
        items = [dataset[position + i] for i in range(n)]
        position += n
        assert {item["task"] for item in items} == {TASKS[e]}
        np.testing.assert_array_equal(
            np.stack([item["observation.state"].numpy() for item in items]), expected.arrays["observation.state"]
        )
        np.testing.assert_array_equal(np.stack([item["action"].numpy() for item in items]), expected.arrays["action"])
        assert read_codes(np.stack([_frame(item) for item in items])) == [frame_code(0, e, i) for i in range(n)]


@pytest.mark.parametrize("source_name", ["made_by_lerobot", "made_by_us"])
def test_lerobot_reads_subepisodes_with_the_source_frames(
    source_name: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    source_root: Path = request.getfixturevalue(source_name)
    items = [
        SubEpisode(0, 3, 14, "lift the cup"),
        SubEpisode(2, 0, 5, "reach"),
        SubEpisode(1, 4, 9, "wipe"),
        SubEpisode(0, 0, 3, "reach"),
    ]
    write_subepisodes(source_root, tmp_path / "derived", items, video_mode="symlink")
    source = _load(source_root)
    derived = _load(tmp_path / "derived")
    assert len(derived) == sum(it.end - it.start for it in items)
    position = 0
    for n, item in enumerate(items):
        first = source.meta.episodes[item.source_episode]["dataset_from_index"]
        for i in range(item.end - item.start):
            got, want = derived[position + i], source[first + item.start + i]
            assert got["episode_index"].item() == n and got["frame_index"].item() == i
            assert got["task"] == item.task
            np.testing.assert_array_equal(got[CAMERA].numpy(), want[CAMERA].numpy())  # same mp4, same decoder
            np.testing.assert_array_equal(got["observation.state"].numpy(), want["observation.state"].numpy())
            np.testing.assert_array_equal(got["action"].numpy(), want["action"].numpy())
        position += item.end - item.start

    # delta_timestamps pad at the sub-episode's own ends, not the source episode's.
    windowed = LeRobotDataset(
        "local/derived", root=tmp_path / "derived", video_backend="torchcodec",
        delta_timestamps={"action": [-0.1, 0.0, 0.1], CAMERA: [-0.1, 0.0]},
    )  # fmt: skip
    first_of_second = items[0].end - items[0].start
    last = windowed[first_of_second - 1]
    assert last["action_is_pad"].tolist() == [False, False, True]
    assert windowed[first_of_second][f"{CAMERA}_is_pad"].tolist() == [True, False]
    expected_code = frame_code(0, items[1].source_episode, 0)
    assert read_codes((windowed[first_of_second][CAMERA].permute(0, 2, 3, 1).numpy() * 255).round())[1] == expected_code
