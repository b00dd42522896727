"""End to end: the tiny random model relabels the sample dataset; D_A and D_H are checked
against the source frame by frame."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from conftest import CountingBackend

from tread_local.backends.registry import create_backend
from tread_local.config import load_config
from tread_local.engine import engine_spec
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import STAGES, read_labels
from tread_local.repair import repair_segments
from tread_local.sources.lerobot_v3 import open_lerobot_v3


@pytest.fixture(scope="module")
def config(tiny_model, sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    # Seeded sampling: greedy decoding of the random model plans one sub-task per episode, and
    # sub-episodes that start inside their source episode are what this test is about.
    overrides = {
        "dataset": str(sample_dataset),
        "output": str(out),
        "in_flight": 3,
        "sampling": {"temperature": 1.0, "seed": 0},
    }
    return load_config(None, overrides)


@pytest.fixture(scope="module")
def backend(config):
    b = CountingBackend(create_backend("transformers", engine_spec(config).card))
    yield b
    b.inner.close()


@pytest.fixture(scope="module")
def run(config, backend):
    summary = relabel(config, make_backend=lend(backend))
    return summary, read_labels(config.output_dir / "labels.jsonl")


def test_every_episode_is_relabelled(run, config, backend):
    summary, labels = run
    episodes = open_lerobot_v3(config.dataset)
    assert summary.failed == 0 and summary.done == len(episodes) == len(labels)
    k = config.diversify.k
    for ep in episodes:
        rec = labels[ep.index]
        assert rec.status == "done" and rec.instruction == ep.instruction and rec.length == ep.length
        assert 1 <= len(rec.plan) <= config.decompose.max_subtasks
        assert len(rec.answered_times) == len(rec.plan)
        assert set(rec.provenance) == set(STAGES)
        for stage, prov in rec.provenance.items():
            assert prov.card == "tiny-qwen2.5-vl" and prov.backend == "transformers" and len(prov.prompt_sha256) == 64
            assert rec.usage[stage].prompt_tokens > 0 and rec.usage[stage].completion_tokens > 0
        assert rec.video.frames >= 4 and rec.video.fps > 0
        for seg in rec.segments:
            assert len(seg.paraphrases) == k and seg.chosen in seg.paraphrases
            assert seg.label in rec.plan
    assert any(seg.start_frame > 0 for rec in labels.values() for seg in rec.segments)
    # one decompose and one segment request per episode, one diversify request per segment
    n_segments = sum(len(r.segments) for r in labels.values())
    assert len(backend.requests) == 2 * len(episodes) + n_segments


def test_segments_are_the_recorded_repair_of_the_answer(run, config):
    _, labels = run
    for rec in labels.values():
        min_frames = max(1, math.ceil(config.segment.min_segment_s * rec.fps - 1e-9))
        ranges, repairs = repair_segments(rec.answered_times, fps=rec.fps, length=rec.length, min_frames=min_frames)
        assert [(rec.plan[r.subtask], r.start, r.end) for r in ranges] == [
            (s.label, s.start_frame, s.end_frame) for s in rec.segments
        ]
        assert repairs == rec.repairs
        assert rec.segments[0].start_frame == 0 and rec.segments[-1].end_frame == rec.length


def test_datasets_hold_exactly_the_source_ranges(run, config):
    summary, labels = run
    source = {ep.index: ep for ep in open_lerobot_v3(config.dataset)}
    segments = [
        (rec.episode_index, seg)
        for rec in sorted(labels.values(), key=lambda r: r.episode_index)
        for seg in rec.segments
    ]
    for name, task_of in (("D_A", lambda s: s.label), ("D_H", lambda s: s.chosen)):
        derived = open_lerobot_v3(config.output_dir / name)
        assert len(derived) == len(segments)
        for sub, (src_index, seg) in zip(derived, segments, strict=True):
            src = source[src_index]
            assert sub.instruction == task_of(seg)
            assert sub.length == seg.end_frame - seg.start_frame and sub.fps == src.fps
            src_arrays, sub_arrays = src.arrays(), sub.arrays()
            for key in ("observation.state", "action"):
                np.testing.assert_array_equal(sub_arrays[key], src_arrays[key][seg.start_frame : seg.end_frame])
            for cam in src.cameras:
                idx = sorted({0, sub.length // 2, sub.length - 1})
                got = sub.frames(cam, idx)
                want = src.frames(cam, [seg.start_frame + i for i in idx])
                assert np.array_equal(got, want), f"{name} {cam}: frames differ from the source"
    assert {x.name for x in summary.exports} == {"D_A", "D_H", "D_L"}
    for x in summary.exports:  # D_A / D_H: an episode per segment; D_L: D's episodes
        want = len(open_lerobot_v3(config.dataset)) if x.name == "D_L" else len(segments)
        assert x.episodes == want and 0 < x.size_ratio < 1.0
    written = json.loads((config.output_dir / "summary.json").read_text())
    assert written["done"] == summary.done and written["segments"] == len(segments)


def test_rerun_resumes_without_asking_the_model_again(run, config, backend):
    before = (config.output_dir / "labels.jsonl").read_text()
    asked = len(backend.requests)
    relabel(config, make_backend=lend(backend))
    assert len(backend.requests) == asked
    assert (config.output_dir / "labels.jsonl").read_text() == before


def test_a_killed_run_continues_from_its_labels(run, config, backend, tmp_path):
    """Labels cut after stage 1 (as a kill would leave them) are finished by a rerun with no stage-1 requests."""
    _, labels = run
    out = tmp_path / "out"
    out.mkdir()
    lines = []
    for rec in labels.values():
        partial = rec.model_copy(deep=True)
        partial.status, partial.segments, partial.answered_times, partial.video, partial.repairs = (
            "pending",
            None,
            None,
            None,
            [],
        )
        for stage in ("segment", "diversify"):
            partial.provenance.pop(stage)
            partial.usage.pop(stage)
        lines.append(partial.model_dump_json())
    (out / "labels.jsonl").write_text("\n".join(lines) + "\n")
    cfg = config.model_copy(update={"output": out})
    asked = len(backend.requests)
    summary = relabel(cfg, make_backend=lend(backend))
    new = backend.requests[asked:]
    assert summary.done == len(labels) and not any(r.id.startswith("decompose/") for r in new)
    resumed = read_labels(out / "labels.jsonl")
    for i, rec in labels.items():  # seeded decoding: the same answers as the uninterrupted run
        assert resumed[i].segments == rec.segments and resumed[i].plan == rec.plan


def test_export_rebuilds_datasets_from_labels_alone(run, config, tmp_path):
    from typer.testing import CliRunner

    from tread_local.cli import app

    out = tmp_path / "out"
    shutil.copytree(config.output_dir, out, ignore=shutil.ignore_patterns("D_*"))
    result = CliRunner().invoke(app, ["export", "--dataset", str(config.dataset), "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert len(open_lerobot_v3(out / "D_A")) == sum(len(r.segments) for r in run[1].values())


def test_real_lerobot_reads_d_a_and_d_h_with_the_source_frames(run, config):
    """The exported datasets load in lerobot 0.4.4's LeRobotDataset with frames equal to the source's."""
    pytest.importorskip("lerobot")
    pytest.importorskip("torchcodec")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, labels = run
    source = {ep.index: ep for ep in open_lerobot_v3(config.dataset)}
    segments = [
        (r.episode_index, s) for r in sorted(labels.values(), key=lambda r: r.episode_index) for s in r.segments
    ]
    for name, task_of in (("D_A", lambda s: s.label), ("D_H", lambda s: s.chosen)):
        root = config.output_dir / name
        ds = LeRobotDataset(f"local/{name}", root=root, video_backend="torchcodec")
        assert ds.meta.total_episodes == len(segments)
        # check the longest sub-episode of each dataset frame by frame
        e = max(range(len(segments)), key=lambda i: segments[i][1].end_frame - segments[i][1].start_frame)
        src_index, seg = segments[e]
        src = source[src_index]
        first = int(ds.meta.episodes[e]["dataset_from_index"])
        states = src.arrays()["observation.state"]
        for cam in src.cameras:
            want = src.frames(cam, list(range(seg.start_frame, seg.end_frame)))
            for i in range(seg.end_frame - seg.start_frame):
                item = ds[first + i]
                got = (item[cam].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                assert np.array_equal(got, want[i]), f"{name} episode {e} frame {i} {cam}"
                assert item["task"] == task_of(seg)
                np.testing.assert_array_equal(item["observation.state"].numpy(), states[seg.start_frame + i])
