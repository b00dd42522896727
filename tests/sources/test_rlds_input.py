"""RLDS (TFDS builder folder) input: a dataset written by tensorflow-datasets' own writer, OXE-style (two
jpeg cameras, state, joint_state, action, language per step, episode_metadata), relabelled end to end; the
LeRobot copy at <output>/D and when it is kept; `tread hooks octo` writing D / D_A / D_H back with the
source's feature names and steps; bad input failing alone.

Frames show a 16-bit code as 4 x 4 black/white blocks (tread_local/testing/coded_frames.py), which survive
jpeg and the copy's lossy video. TensorFlow is only ever imported in child processes, as tread_local does.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import shutil
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import SchemaAnswers, one_line_error, reencode_video
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import build_mixture
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.hooks.octo import REPORT_FILE
from tread_local.hooks.rlds import export_rlds
from tread_local.labels import read_labels
from tread_local.sources import open_source
from tread_local.sources.copy import SOURCE_MAP_PATH
from tread_local.testing.coded_frames import frame_code, read_codes
from tread_local.testing.source_writers import rlds_arrays as source_arrays
from tread_local.testing.source_writers import run_script, write_rlds

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("tensorflow_datasets") is None,
    reason="the rlds extra (requirements-rlds.txt) is not installed",
)

cli = CliRunner()
OCTO_PYTHON = Path(__file__).resolve().parents[2] / ".venv" / "octo-tf215" / "bin" / "python"  # scripts/setup.sh
TASKS = ("put the bowl on the plate", "open the top drawer")
LENGTHS = (30, 24, 27, 26)

# Reads builder folders with tfds.builder_from_directory: every step field of every episode of every split.
READER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import tensorflow_datasets as tfds

    job = json.loads(sys.argv[1])
    out, arrays = {}, {}
    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, prefix + k + "/")
            else:
                yield prefix + k, v
    for tag, path in job["builders"].items():
        b = tfds.builder_from_directory(path)
        eps = []
        read = [(split, ep) for split in sorted(b.info.splits) for ep in tfds.as_numpy(b.as_dataset(split=split))]
        for e, (split, ep) in enumerate(read):
            steps = [dict(flat(s)) for s in ep["steps"]]
            for key in steps[0]:
                if not isinstance(steps[0][key], bytes):
                    arrays[f"{tag}/{e}/{key}"] = np.stack([s[key] for s in steps])
            eps.append({
                "split": split,
                "meta": {k: (v.decode() if isinstance(v, bytes) else int(v)) for k, v in flat(ep["episode_metadata"])},
                "text": {k: sorted({s[k].decode() for s in steps}) for k in steps[0] if isinstance(steps[0][k], bytes)},
                "keys": sorted(steps[0]),
            })
        serialized = b.info.features["steps"].feature.get_serialized_info()
        out[tag] = {"episodes": eps, "features": sorted(dict(flat(serialized)))}
    np.savez(job["arrays"], **arrays)
    print(json.dumps(out))
    """
)


def read_rlds(builders: dict[str, Path], tmp: Path, python: str = sys.executable) -> tuple[dict, dict]:
    job = {"builders": {k: str(v) for k, v in builders.items()}, "arrays": str(tmp / "read.npz")}
    out = run_script(READER, job, tmp, python)
    with np.load(job["arrays"]) as z:
        return out, {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("rlds_source")
    return write_rlds(tmp, "oxe_toy", LENGTHS, [TASKS[e % 2] for e in range(len(LENGTHS))])


@pytest.fixture(scope="module")
def relabelled(source, tmp_path_factory):
    """The source relabelled (the schema's answers), then a D_A 1:1 mixture and `tread hooks octo` on it."""
    out = tmp_path_factory.mktemp("rlds_run") / "out"
    cfg = load_config(None, {"dataset": source["builder"], "output": str(out), "source": {"options": {"fps": 10}}})
    summary = relabel(cfg, make_backend=lend(SchemaAnswers()))
    assert summary.failed == 0
    mix = build_mixture(
        cfg,
        open_source(cfg.dataset, cfg.source.options),
        list(read_labels(out / "labels.jsonl").values()),
        "D_A",
        "1:1",
        materialise=False,
    )
    result = cli.invoke(app, ["hooks", "octo", "--mixture", str(mix.path)])
    assert result.exit_code == 0, result.output
    report = json.loads((mix.path / REPORT_FILE).read_text())
    return cfg, mix, report


def test_the_builder_folder_is_rlds_input(source) -> None:
    assert open_source(source["builder"]).format == "rlds"
    assert sum(source["lengths"]) == len(LENGTHS) and len(source["files"]) == 2


def test_the_copy_holds_the_chosen_features(source, tmp_path) -> None:
    copy = open_source(source["builder"], {"fps": 20}).d_copy(tmp_path, "hardlink")
    assert not copy.reused and copy.source_episodes == (0, 1, 2, 3) and copy.frames == sum(LENGTHS)
    dataset = LeRobotV3Dataset(copy.root)
    assert dataset.fps == 20
    assert dataset.video_keys == ("observation.images.image", "observation.images.wrist_image")
    for e, n in enumerate(LENGTHS):
        meta, arrays, want = dataset.episode(e), dataset.read_arrays(e), source_arrays(e, n)
        assert meta.length == n and meta.tasks == (TASKS[e % 2],)
        np.testing.assert_array_equal(arrays["observation.state"], want["state"])
        np.testing.assert_array_equal(arrays["action"], want["action"])
        assert arrays["action"].dtype == np.float32
        for c, key in enumerate(dataset.video_keys):
            assert read_codes(dataset.decode_frames(e, key, range(n))) == [frame_code(c, e, t) for t in range(n)]


class _Converts(Exception):
    """Raised instead of starting the conversion's TensorFlow child."""


def test_the_copy_is_kept_while_the_source_and_settings_are_unchanged(source, tmp_path, monkeypatch) -> None:
    """One real conversion (one camera chosen), kept while nothing changed; what would start another (other
    options, a touched source file, a copy marked unfinished) is seen as the child is about to start."""
    one_camera = {"images": ["observation/image"]}
    assert not open_source(source["builder"], one_camera).d_copy(tmp_path, "hardlink").reused
    assert LeRobotV3Dataset(tmp_path / "D").video_keys == ("observation.images.image",)
    assert open_source(source["builder"], one_camera).d_copy(tmp_path, "hardlink").reused
    source_map = tmp_path / "D" / SOURCE_MAP_PATH
    record = source_map.read_bytes()

    def child(*args: object) -> None:
        raise _Converts

    monkeypatch.setattr("tread_local.sources.rlds.run_tf_child", child)

    def converts(options: dict | None = None) -> bool:
        try:
            open_source(source["builder"], options).d_copy(tmp_path, "hardlink")
        except _Converts:
            source_map.write_bytes(record)  # the copy as it was: each case on its own
            return True
        return False

    assert converts()  # other options: both cameras
    source_map.unlink()  # as a conversion killed before its end leaves it
    assert converts(one_camera)
    assert not converts(one_camera)
    os.utime(source["files"][0])  # touched: a changed source
    assert converts(one_camera)


def test_frames_identity_is_the_copys_mp4_and_stays_when_the_copy_is_made_again(relabelled, tmp_path) -> None:
    """The stages read an RLDS source's frames from its LeRobot copy: the identity is the copy's mp4 (path, size, span),
    the same when the copy is opened again or made again of the builder folder copied elsewhere (the conversion writes
    the same bytes), other when an episode's mp4 changes."""
    cfg, _, _ = relabelled

    def identities(builder: str | Path, out: Path) -> dict[int, dict[str, str]]:
        episodes = open_source(builder, cfg.source.options).episodes(None, out)
        return {ep.index: {c: ep.frames_identity(c) for c in ep.cameras} for ep in episodes}

    first = identities(cfg.dataset, cfg.output_dir)  # the run's copy, kept
    camera, other = LeRobotV3Dataset(cfg.output_dir / "D").video_keys
    assert first[2][camera].startswith(f"videos/{camera}/chunk-000/file-002.mp4 ")
    assert {e: r.frames_identity for e, r in read_labels(cfg.output_dir / "labels.jsonl").items()} == {
        e: {camera: ids[camera]} for e, ids in first.items()
    }  # what the run recorded
    moved = Path(shutil.copytree(cfg.dataset, tmp_path / "elsewhere" / "oxe_toy"))
    assert identities(moved, tmp_path / "out") == first  # a new copy
    reencode_video(LeRobotV3Dataset(tmp_path / "out" / "D").video_file(2, camera))
    changed = identities(moved, tmp_path / "out")
    assert [e for e in first if changed[e] != first[e]] == [2] and changed[2][other] == first[2][other]


def test_rlds_input_is_relabelled_with_the_source_numbering(relabelled) -> None:
    cfg, _, _ = relabelled
    records = read_labels(cfg.output_dir / "labels.jsonl")
    assert sorted(records) == [0, 1, 2, 3] and all(r.status == "done" for r in records.values())
    assert [records[e].length for e in range(4)] == list(LENGTHS)
    assert (cfg.output_dir / "D" / "meta" / "info.json").is_file()
    d_a = LeRobotV3Dataset(cfg.output_dir / "D_A")
    assert len(d_a.episodes) == sum(len(r.segments) for r in records.values())


def test_the_rlds_written_back_keeps_the_source_names_and_steps(relabelled, source, tmp_path) -> None:
    """D and D_A as RLDS: the source's features (names, jpeg images, joint_state, episode_metadata), and
    each episode's steps equal the source's over its segment, but is_first / is_last (the segment's ends)
    and language_instruction (D_A: the sub-task label); the held-out source episodes in val in both."""
    cfg, mix, report = relabelled
    builders = {d["domain"]: Path(d["builder_dir"]) for d in report["datasets"]} | {"src": Path(source["builder"])}
    back, arrays = read_rlds(builders, tmp_path)
    assert back["D"]["features"] == back["D_A"]["features"] == back["src"]["features"]
    records = read_labels(cfg.output_dir / "labels.jsonl")
    segments = {(e, seg.start_frame): seg for e in sorted(records) for seg in records[e].segments}
    whole = {(e, 0): None for e in range(len(LENGTHS))}
    val = set(report["val_source_episodes"])
    assert len(val) == 1
    fields = [k for k in back["src"]["episodes"][0]["keys"] if k != "language_instruction"]
    for tag, items in (("D", whole), ("D_A", segments)):
        found = {
            (ep["meta"]["source_episode"], ep["meta"]["start_frame"]): i for i, ep in enumerate(back[tag]["episodes"])
        }
        assert sorted(found) == sorted(items)
        for (e, start), seg in items.items():
            i = found[e, start]
            ep = back[tag]["episodes"][i]
            end = LENGTHS[e] if seg is None else seg.end_frame
            assert ep["meta"]["end_frame"] == end and ep["split"] == ("val" if e in val else "train")
            assert ep["meta"]["file_path"] == f"demo_{e}.hdf5"  # the source's own episode_metadata
            assert ep["text"]["language_instruction"] == [TASKS[e % 2] if seg is None else seg.label]
            for key in fields:
                got, want = arrays[f"{tag}/{i}/{key}"], arrays[f"src/{e}/{key}"][start:end]
                if key == "is_first":
                    want = np.arange(start, end) == start
                elif key == "is_last":
                    want = np.arange(start, end) == end - 1
                np.testing.assert_array_equal(got, want, err_msg=f"{tag} episode {i} {key}")
    if not OCTO_PYTHON.is_file():
        pytest.fail(f"{OCTO_PYTHON}: no Octo reader environment (run scripts/setup.sh)")
    (tmp_path / "octo").mkdir()
    octo_back, octo_arrays = read_rlds(builders, tmp_path / "octo", str(OCTO_PYTHON))  # TF 2.15, tfds 4.9.2
    assert octo_back == back and octo_arrays.keys() == arrays.keys()
    for key, values in arrays.items():
        np.testing.assert_array_equal(octo_arrays[key], values, err_msg=key)
    kwargs = _octo_kwargs(mix.path / "octo_finetune_config.py")
    assert [k["image_obs_keys"] for k in kwargs] == [{"primary": "image", "wrist": "wrist_image"}] * 2
    assert [(k["proprio_obs_key"], k["language_key"]) for k in kwargs] == [("state", "language_instruction*")] * 2


def test_an_episode_level_language_key(tmp_path) -> None:
    """language: episode_metadata/<key>: the copy's tasks come from it, and the RLDS written back holds the
    new instruction there, the steps unchanged."""
    written = write_rlds(tmp_path, "oxe_meta", (12, 14), TASKS, episode_language=True)
    options = {"language": "episode_metadata/language_instruction"}
    line = one_line_error(cli.invoke(app, ["decompose", "-d", written["builder"], "-o", str(tmp_path / "o")]))
    assert (
        "field 'steps/language_instruction' (source.options.language)" in line
        and "episode_metadata/language_instruction" in line
    )
    copy = open_source(written["builder"], options).d_copy(tmp_path, "hardlink")
    assert [m.tasks for m in LeRobotV3Dataset(copy.root).episodes] == [(TASKS[0],), (TASKS[1],)]
    result = export_rlds(copy.root, tmp_path / "rlds_out", "tread_d", origin=copy.root)
    back, arrays = read_rlds({"D": result.builder_dir, "src": Path(written["builder"])}, tmp_path)
    assert [ep["meta"]["language_instruction"] for ep in back["D"]["episodes"]] == list(TASKS)
    assert back["D"]["features"] == back["src"]["features"]
    for e, n in enumerate((12, 14)):
        np.testing.assert_array_equal(arrays[f"D/{e}/observation/image"], arrays[f"src/{e}/observation/image"])
        assert len(arrays[f"D/{e}/action"]) == n


def _octo_kwargs(config_file: Path) -> list[dict]:
    """DATASET_KWARGS_LIST of the Octo config (a Python literal; the file imports Octo, absent here)."""
    assign = next(
        node
        for node in ast.parse(config_file.read_text()).body
        if isinstance(node, ast.Assign) and [ast.unparse(t) for t in node.targets] == ["DATASET_KWARGS_LIST"]
    )
    return ast.literal_eval(assign.value)


# ---- bad input ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """Six episodes in three shards: 1 has no steps, 2 an empty instruction, 4's record lacks the wrist
    image, and the last shard is cut short inside episode 5; 0 and 3 are fine. Relabelled."""
    tmp = tmp_path_factory.mktemp("rlds_bad")
    tasks = [TASKS[0], TASKS[1], "   ", TASKS[1], TASKS[0], TASKS[1]]
    written = write_rlds(
        tmp,
        "oxe_bad",
        lengths=(30, 0, 26, 28, 25, 27),
        tasks=tasks,
        shards=3,
        drop=[4, "steps/observation/wrist_image"],
        truncate=9,
    )
    cfg = load_config(None, {"dataset": written["builder"], "output": str(tmp / "out")})
    summary = relabel(cfg, make_backend=lend(SchemaAnswers()))
    return written, cfg, summary


def _shard(written: dict, episode: int) -> str:
    ends = np.cumsum(written["lengths"])
    return written["files"][int(np.searchsorted(ends, episode, side="right"))]


@pytest.mark.parametrize(
    ("episode", "field"),
    [
        (1, "field 'steps': no steps"),
        (2, "field 'steps/language_instruction': empty"),
        (4, "field 'steps/observation/wrist_image': missing"),
        (5, "record 1 of the shard: truncated or corrupt (DataLossError: truncated record at"),
    ],
    ids=["zero-length episode", "episode without language", "missing image key", "truncated shard"],
)
def test_a_bad_episode_fails_alone_with_a_one_line_error(bad, episode, field) -> None:
    written, cfg, summary = bad
    records = read_labels(cfg.output_dir / "labels.jsonl")
    error = records[episode].error
    assert records[episode].status == "failed" and "\n" not in error
    assert error.startswith(f"{_shard(written, episode)}: episode {episode}: ") and field in error
    assert summary.failed == 4
    copy = LeRobotV3Dataset(cfg.output_dir / "D")  # the others complete
    assert [(m.index, m.length) for m in copy.episodes] == [(0, 30), (1, 28)]
    assert [records[e].status for e in (0, 3)] == ["done", "done"]
    for c, key in enumerate(copy.video_keys):
        assert read_codes(copy.decode_frames(1, key, range(28))) == [frame_code(c, 3, t) for t in range(28)]


@pytest.mark.parametrize(
    ("setting", "where"),
    [
        (
            "source.options.images=[observation/top_image]",
            "field 'steps/observation/top_image' (source.options.images)",
        ),
        (
            "source.options.language=natural_language_instruction",
            "field 'steps/natural_language_instruction' (source.options.language)",
        ),
        ("source.options.state=observation/proprio", "field 'steps/observation/proprio' (source.options.state)"),
        ("source.options.split=val", "field 'splits': no split 'val'"),
    ],
)
def test_a_key_the_source_lacks_is_a_one_line_error(source, tmp_path, setting, where) -> None:
    line = one_line_error(
        cli.invoke(app, ["decompose", "--dataset", source["builder"], "-o", str(tmp_path / "o"), "--set", setting])
    )
    assert where in line and ("features.json" in line or "dataset_info.json" in line)


@pytest.mark.parametrize(
    ("setting", "line"),
    [
        ("rlds.fps=20", "error: config: field 'rlds.fps' is now 'source.options.fps'; rename it"),
        (
            "source.options.fps=0",
            "error: config: field 'source.options.fps': Input should be greater than or equal to 1",
        ),
        ("source.options.camera=x", "error: config: field 'source.options.camera': Extra inputs are not permitted"),
    ],
)
def test_the_source_options_are_the_detected_formats(source, tmp_path, setting, line) -> None:
    """source.options are checked against the RLDS options model once the format is detected, before any output
    folder is made; the old top-level rlds section names the new field."""
    out = tmp_path / "o"
    result = cli.invoke(app, ["decompose", "--dataset", source["builder"], "-o", str(out), "--set", setting])
    assert one_line_error(result) == line and not out.exists()
