"""LeRobot v3.0 input (sources/lerobot_v3.py): each episode's frames identity, what a rerun compares to notice a video
replaced under its labels."""

from __future__ import annotations

import shutil
from pathlib import Path

from conftest import _set_episode_column, reencode_video

from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.sources import open_source


def identities(root: Path, out: Path) -> dict[int, dict[str, str]]:
    return {ep.index: {c: ep.frames_identity(c) for c in ep.cameras} for ep in open_source(root).episodes(None, out)}


def test_frames_identity_is_the_mp4s_place_size_and_span_wherever_the_dataset_lies(sample_dataset, tmp_path):
    first = identities(sample_dataset, tmp_path / "out")
    camera, other = LeRobotV3Dataset(sample_dataset).camera_keys
    assert first[1][camera].startswith(f"videos/{camera}/chunk-000/file-001.mp4 ")
    assert first[1][camera].endswith(" 0.0-7.1")  # the episode's span in the file, seconds
    assert identities(sample_dataset, tmp_path / "out") == first  # opened again
    root = Path(shutil.copytree(sample_dataset, tmp_path / "elsewhere" / "copy"))  # new mtimes, another folder
    assert identities(root, tmp_path / "out") == first

    reencode_video(LeRobotV3Dataset(root).video_file(1, camera))  # as many frames, other pixels
    changed = identities(root, tmp_path / "out")
    assert [e for e in first if changed[e] != first[e]] == [1] and changed[1][other] == first[1][other]

    # Episodes sharing one mp4 (lerobot's own writer) differ in their span of it.
    starts = [m.videos[other].from_timestamp for m in LeRobotV3Dataset(root).episodes]
    _set_episode_column(root, f"videos/{other}/from_timestamp", [starts[0], 0.5, *starts[2:]])
    moved = identities(root, tmp_path / "out")
    assert moved[1][other] != changed[1][other] and moved[1][camera] == changed[1][camera]
