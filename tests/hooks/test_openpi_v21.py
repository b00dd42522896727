"""The openpi route: a LeRobot v2.1 copy of a mixture read back by a real v2.1 lerobot release
(0.3.3, in a subprocess with .venv/lerobot-v21 first on PYTHONPATH; see tests/lerobot_scripts/lerobot_v21_reader.py),
frame by frame against the v3.0 source; the mixture's ratio in the copy; the openpi config block;
bad input."""

from __future__ import annotations

import ast
import builtins
import json
import os
import shutil
import types
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import HORIZON, SUBSET, SchemaAnswers, _openpi_stubs, read_v21, relabel_subset
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.episodes import EpisodeError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import MIXTURE_FILE, build_mixture
from tread_local.formats.lerobot_v3 import (
    DatasetError,
    LeRobotV3Dataset,
    SubEpisode,
    write_subepisodes,
)
from tread_local.formats.lerobot_v21 import video_files, write_v21
from tread_local.hooks.lerobot import HookError, TrainSettings, pick_cameras
from tread_local.hooks.norm_stats import compute_norm_stats, serialize
from tread_local.hooks.openpi import OPENPI_NAMES, config_block, export_openpi
from tread_local.labels import read_labels
from tread_local.sources import open_source

LOSSY_MAX = 48  # h264 yuv420p CRF 18 re-encoding of the sample's frames: 35-36 measured, at sharp colour edges
LOSSY_MEAN = 2.5  # mean absolute pixel difference: about 1.4 measured


def check_against(source: LeRobotV3Dataset, info: dict, got: dict[str, np.ndarray], exact: bool) -> int:
    """Every frame, state, action and task of the v2.1 read equals the v3.0 source's (frames within
    the lossy bound unless exact); item-level reads agree. Returns the largest pixel difference."""
    assert info["len"] == sum(m.length for m in source.episodes) == len(got["index"])
    np.testing.assert_array_equal(got["index"], np.arange(info["len"]))
    worst, first, diffs = 0, 0, []
    firsts = {}
    for e, meta in enumerate(source.episodes):
        rows = slice(first, first + meta.length)
        firsts[e] = first
        arrays = source.read_arrays(meta.index)
        np.testing.assert_array_equal(got["state"][rows], arrays["observation.state"])
        np.testing.assert_array_equal(got["action"][rows], arrays["action"])
        assert (got["episode_index"][rows] == e).all()
        want_tasks = source.episode_table(meta.index)["task_index"].to_numpy()
        assert [info["tasks"][str(t)] for t in got["task_index"][rows]] == [source.tasks[t] for t in want_tasks]
        assert info["episodes"][str(e)] == {"episode_index": e, "tasks": list(meta.tasks), "length": meta.length}
        for cam in source.video_keys:
            want = source.decode_frames(meta.index, cam, range(meta.length)).astype(np.int16)
            diff = np.abs(got[f"frames_{cam}"][rows].astype(np.int16) - want)
            worst = max(worst, int(diff.max()))
            diffs.append(diff.mean())
        first += meta.length
    # items read whole with ds[i] (first and last of each episode): same frames, the action chunk with
    # lerobot's padding at the episode's end, the task string
    episode_of = np.repeat(np.arange(len(source.episodes)), [m.length for m in source.episodes])
    for n, i in enumerate(got["item_index"]):
        e = int(episode_of[i])
        end = firsts[e] + source.episodes[e].length
        for cam in source.video_keys:
            np.testing.assert_array_equal(got[f"item_{cam}"][n], got[f"frames_{cam}"][i])
        steps = np.minimum(np.arange(i, i + HORIZON), end - 1)
        np.testing.assert_array_equal(got["item_action"][n], got["action"][steps])
        np.testing.assert_array_equal(got["item_action_is_pad"][n], np.arange(i, i + HORIZON) >= end)
        assert info["item_tasks"][n] == info["tasks"][str(got["task_index"][i])]
    if exact:
        assert worst == 0
    else:
        assert worst <= LOSSY_MAX and float(np.mean(diffs)) <= LOSSY_MEAN
    return worst


# ------------------------------------------------------------------ a mixture, exported losslessly


@pytest.fixture(scope="module")
def mixture(sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("opv21") / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out)})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    records = list(read_labels(out / "labels.jsonl").values())
    return build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:2").path


SUB_ITEMS = [
    SubEpisode(0, 5, 40, "reach"),
    SubEpisode(1, 10, 30, "grasp"),
    SubEpisode(0, 5, 40, "reach again"),
    SubEpisode(2, 0, 31, "all"),
]


@pytest.fixture(scope="module")
def reads(mixture, sample_dataset, tmp_path_factory):
    """The mixture exported by export_openpi losslessly, and sub-episodes of D (frame ranges starting
    inside an episode, one repeated) by write_v21 with the default video, both read by lerobot 0.3.3."""
    tmp = tmp_path_factory.mktemp("read_v21")
    result = export_openpi(mixture, "pi0_fast", video="lossless")
    subs = tmp / "subs"
    write_subepisodes(sample_dataset, subs, SUB_ITEMS)
    sub_report = write_v21(subs, result.home / "local" / "subs")
    (info, got), sub_read = read_v21(result.home, [result.repo_id, "local/subs"], tmp)
    return (result, info, got), (subs, sub_report, sub_read)


@pytest.fixture(scope="module")
def lossless(reads):
    return reads[0]


def test_real_v21_reader_gets_the_mixture_exactly(mixture, sample_dataset, lossless):
    result, info, got = lossless
    assert result.dataset.root == mixture / "openpi" / result.repo_id and result.repo_id == f"tread/{mixture.name}"
    check_against(LeRobotV3Dataset(mixture), info, got, exact=True)
    # and against the original dataset D, through the mixture's episode list (D whole, then D_A's copies)
    episodes_of = json.loads((mixture / MIXTURE_FILE).read_text())["materialised"]["episodes_of"]
    d = LeRobotV3Dataset(sample_dataset)
    first = 0
    for e, (domain, src, start, end) in enumerate(episodes_of):
        rows = slice(first, first + end - start)
        np.testing.assert_array_equal(got["action"][rows], d.read_arrays(src)["action"][start:end])
        for cam in d.video_keys:
            np.testing.assert_array_equal(got[f"frames_{cam}"][rows], d.decode_frames(src, cam, range(start, end)))
        if domain == "D":
            assert info["episodes"][str(e)]["tasks"] == [d.episode(src).tasks[0]]
        first += end - start
    assert info["stats_keys"] == sorted(LeRobotV3Dataset(mixture).features)  # lerobot aggregated every feature's stats


def test_the_mixture_ratio_survives_the_export(mixture, lossless):
    _, info, got = lossless
    m = json.loads((mixture / MIXTURE_FILE).read_text())["materialised"]
    assert len(info["episodes"]) == len(m["episodes_of"]) == m["episodes"]
    frames = Counter()
    for e, (domain, _, start, end) in enumerate(m["episodes_of"]):
        assert info["episodes"][str(e)]["length"] == end - start == int((got["episode_index"] == e).sum())
        frames[domain] += end - start
    total = sum(frames.values())
    assert total == m["frames"] == info["len"]
    for domain, share in m["effective_share"].items():
        assert frames[domain] / total == pytest.approx(share)
        assert abs(frames[domain] / total - m["requested_share"][domain]) <= m["share_error_bound"]
    assert frames["D_A"] / frames["D"] == pytest.approx(2.0)  # 1:2 with D_A's frames = D's: one exact repeat


def test_repeated_frame_ranges_share_one_mp4(mixture, lossless):
    result = lossless[0]
    episodes_of = json.loads((mixture / MIXTURE_FILE).read_text())["materialised"]["episodes_of"]
    cams = LeRobotV3Dataset(mixture).video_keys
    first_of: dict[tuple, int] = {}
    for e, (_, src, start, end) in enumerate(episodes_of):
        paths = video_files(result.dataset.root, e, cams)
        e0 = first_of.setdefault((src, start, end), e)
        for cam, path in paths.items():
            same = os.path.samefile(path, video_files(result.dataset.root, e0, cams)[cam])
            assert same, f"episode {e} repeats episode {e0}'s frames but has its own {path.name}"
    ranges = len(first_of)
    assert len(episodes_of) > ranges  # repeats exist
    assert result.dataset.videos_encoded == ranges * len(cams)
    assert result.dataset.videos_linked == (len(episodes_of) - ranges) * len(cams)
    inodes = {p.stat().st_ino for p in (result.dataset.root / "videos").rglob("*.mp4")}
    assert len(inodes) == ranges * len(cams)


def test_norm_stats_and_instructions(mixture, lossless):
    result = lossless[0]
    assert result.norm_stats == mixture / "openpi" / "assets" / result.config_name / result.repo_id / "norm_stats.json"
    assert result.norm_stats.read_text() == serialize(compute_norm_stats(mixture))
    text = result.instructions_file.read_text()
    assert f"export HF_LEROBOT_HOME={mixture / 'openpi'}" in text
    assert f"uv run scripts/train.py {result.config_name} " in text and str(result.norm_stats) in text


# ------------------------------------------------------------------ the openpi config block


def _free_names(tree: ast.AST) -> set[str]:
    """Names the module reads but never binds (nor gets as builtins)."""
    bound = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    bound |= {n.name for n in ast.walk(tree) if isinstance(n, ast.ClassDef | ast.FunctionDef)}
    bound |= {a.arg for n in ast.walk(tree) if isinstance(n, ast.arguments) for a in n.args + n.kwonlyargs}
    read = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
    return read - bound - set(dir(builtins))


def _call_kwargs(tree: ast.AST, func: str) -> dict[str, ast.expr]:
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and ast.unparse(n.func) == func)
    return {k.arg: k.value for k in call.keywords}


def test_config_block_has_the_papers_settings_and_openpis_names(mixture, lossless):
    result = lossless[0]
    source = result.config_file.read_text()
    tree = ast.parse(source)
    compile(source, str(result.config_file), "exec")
    assert _free_names(tree) <= set(OPENPI_NAMES), _free_names(tree) - set(OPENPI_NAMES)
    kw = _call_kwargs(tree, "TrainConfig")
    lit = {
        k: ast.literal_eval(v)
        for k, v in kw.items()
        if k in ("name", "batch_size", "num_train_steps", "assets_base_dir", "wandb_enabled")
    }
    assert lit == {
        "name": result.config_name,
        "batch_size": 32,
        "num_train_steps": 30_000,
        "assets_base_dir": str(mixture / "openpi" / "assets"),
        "wandb_enabled": False,  # openpi's default (True) stops the run at start without a wandb login
    }
    model = {k: ast.literal_eval(v) for k, v in _call_kwargs(tree, "pi0_fast.Pi0FASTConfig").items()}
    assert model == {"action_dim": 7, "action_horizon": 10, "max_token_len": 180}
    lr = {k: ast.literal_eval(v) for k, v in _call_kwargs(tree, "_optimizer.CosineDecaySchedule").items()}
    assert lr == {"warmup_steps": 1000, "peak_lr": 2.5e-5, "decay_steps": 30_000, "decay_lr": 2.5e-6}
    base = {k: ast.literal_eval(v) for k, v in _call_kwargs(tree, "DataConfig").items()}
    assert base == {"prompt_from_task": True, "action_sequence_keys": ("action",)}

    # run it with stand-ins: it registers the config, and create() builds the LIBERO-style pipeline
    ns = _openpi_stubs()
    exec(compile(source, "block", "exec"), ns)
    cfg = ns["_CONFIGS_DICT"][result.config_name]
    assert ns["_CONFIGS"] == [cfg] and cfg.weight_loader == (
        "weights",
        "gs://openpi-assets/checkpoints/pi0_fast_base/params",
    )
    data = cfg.data.create(Path("/assets"), cfg.model)
    assert data.repo_id == result.repo_id and data.prompt_from_task and data.action_sequence_keys == ("action",)
    ((_, repack),) = data.repack_transforms[1]
    features = LeRobotV3Dataset(mixture).features  # the copy has the same feature names
    assert repack == {
        "observation/image": "observation.images.image",
        "observation/wrist_image": "observation.images.wrist_image",
        "observation/state": "observation.state",
        "actions": "action",
        "prompt": "prompt",
    }
    assert {v for k, v in repack.items() if k != "prompt"} <= set(features)
    assert data.data_transforms == ("group", (("LiberoInputs", "PI0_FAST"),), ("LiberoOutputs",))
    with pytest.raises(ValueError, match="defined twice"):
        exec(compile(source, "block", "exec"), ns)


def test_pi0_block_and_the_checker_catches_unknown_names(tmp_path):
    cams = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image"}
    source = config_block("pi0_x", "tread/x", "pi0", 7, cams, tmp_path, TrainSettings(steps=500, lr=1e-4))
    tree = ast.parse(source)
    assert ast.unparse(_call_kwargs(tree, "TrainConfig")["model"]) == "pi0_config.Pi0Config()"
    assert ast.literal_eval(_call_kwargs(tree, "TrainConfig")["num_train_steps"]) == 500
    schedule = {k: ast.literal_eval(v) for k, v in _call_kwargs(tree, "_optimizer.CosineDecaySchedule").items()}
    assert (schedule["decay_steps"], schedule["peak_lr"]) == (500, 1e-4)  # --lr replaces openpi's 2.5e-5
    assert _free_names(tree) <= set(OPENPI_NAMES)
    assert _free_names(ast.parse(source.replace("weight_loaders.", "weight_loader."))) - set(OPENPI_NAMES) == {
        "weight_loader"
    }


# A mixture folder whose path no line can hold: spaces, both quotes, wide characters (two columns each)
AWKWARD = Path('/data/my robot\'s "demos"/ロボット データ') / ("a long folder name " * 4).strip() / "mix_D_A_1-2"


def test_the_config_block_keeps_the_projects_style(lossless, tmp_path):
    """The block `tread hooks openpi` writes passes ruff check and ruff format --check with the project's
    settings (pyproject.toml): the one written for the mixture, and pi0 / pi0-FAST blocks for a mixture at a path
    no line can hold, with instructions that name it."""
    from conftest import ruff_problems

    result = lossless[0]
    assert ruff_problems(result.config_file) == ""
    cams = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image"}
    for policy in ("pi0", "pi0_fast"):
        text = config_block(
            f"{policy}_mix_D_A_1-2",
            "tread/mix_D_A_1-2",
            policy,
            7,
            cams,
            AWKWARD / "openpi" / "assets",
            TrainSettings(steps=123_456, lr=1.5e-5),
            AWKWARD,
            result.instructions.replace(str(result.home), str(AWKWARD / "openpi")),
        )
        block = tmp_path / f"{policy}.py"
        block.write_text(text)
        assert ruff_problems(block) == "", text
        tree = ast.parse(text)
        assert ast.literal_eval(_call_kwargs(tree, "TrainConfig")["assets_base_dir"]) == str(AWKWARD / "openpi/assets")
        assert _free_names(tree) <= set(OPENPI_NAMES)


@pytest.mark.parametrize(
    ("cameras", "image", "wrist"),
    [
        # tread-local's LIBERO HDF5 converter (lerobot/libero's names: image2 = eye_in_hand_rgb), in either order
        (
            ["observation.images.image", "observation.images.image2"],
            "observation.images.image",
            "observation.images.image2",
        ),
        (
            ["observation.images.image2", "observation.images.image"],
            "observation.images.image",
            "observation.images.image2",
        ),
        # lerobot's LIBERO copies and tread-local's sample data
        (
            ["observation.images.wrist_image", "observation.images.image"],
            "observation.images.image",
            "observation.images.wrist_image",
        ),
    ],
)
def test_cameras_are_found_by_the_names_tread_locals_converters_write(cameras, image, wrist):
    dataset = types.SimpleNamespace(root=Path("/d"), video_keys=cameras)
    assert pick_cameras(dataset, None, None) == {"image": image, "wrist_image": wrist}
    with pytest.raises(HookError, match="need a main and a wrist camera"):
        pick_cameras(types.SimpleNamespace(root=Path("/d"), video_keys=["observation.images.top"]), None, None)


# ------------------------------------------------------------------ the lossy default on sub-episodes


def test_default_h264_on_sub_episodes(reads):
    """Frame ranges that start inside an episode (from_timestamp > 0) and a repeat, with the default
    (lossy) video: numbers exact, pixels within the measured bound."""
    subs, report, (info, got) = reads[1]
    assert (report.episodes, report.frames, report.videos_encoded, report.videos_linked) == (4, 35 + 20 + 35 + 31, 6, 2)
    worst = check_against(LeRobotV3Dataset(subs), info, got, exact=False)
    assert worst > 0  # it is lossy: were it 0, the default would be lossless and the docs wrong
    assert (
        json.loads((report.root / "meta" / "info.json").read_text())["features"]["observation.images.image"]["info"][
            "video.pix_fmt"
        ]
        == "yuv420p"
    )


# ------------------------------------------------------------------ bad input and the CLI


def _nothing_left(parent: Path, name: str) -> None:
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if name in p.name]  # no staging folder either


def test_bad_input_is_one_line_and_writes_nothing(sample_dataset, mixture, lossless, tmp_path):
    v21 = lossless[0].dataset.root
    with pytest.raises(DatasetError, match=r"meta/info.json: field 'codebase_version' is 'v2.1'") as e:
        write_v21(v21, tmp_path / "again")
    assert "\n" not in str(e.value)
    _nothing_left(tmp_path, "again")
    with pytest.raises(DatasetError, match=r"not a LeRobot v3\.0 dataset"):
        write_v21(tmp_path, tmp_path / "out")
    broken = tmp_path / "broken"
    shutil.copytree(sample_dataset, broken)
    mp4 = next((broken / "videos").rglob("*.mp4"))
    mp4.unlink()
    with pytest.raises(
        EpisodeError, match=rf"{mp4}: episode \d+: video file missing \(fields 'videos/.*/chunk_index'"
    ) as e:
        write_v21(broken, tmp_path / "out")
    assert "\n" not in str(e.value)
    _nothing_left(tmp_path, "out")
    with pytest.raises(DatasetError, match="field 'video'"):
        write_v21(sample_dataset, tmp_path / "out", video="av1")
    with pytest.raises(HookError, match=r"--wrist-key 'cam' is not a video feature"):
        export_openpi(mixture, wrist_key="cam")
    with pytest.raises(HookError, match="no mixture file"):
        export_openpi(sample_dataset)
    with pytest.raises(HookError, match="not one of pi0_fast, pi0"):
        export_openpi(mixture, "pi0fast")


def test_cli_hooks_openpi(mixture, lossless):
    before = lossless[0].dataset.root.stat().st_ino
    bad = CliRunner().invoke(app, ["hooks", "openpi", "--mixture", str(mixture.parent), "--policy", "pi0"])
    assert bad.exit_code == 2 and "no mixture file" in bad.output
    ok = CliRunner().invoke(app, ["hooks", "openpi", "--mixture", str(mixture), "--policy", "pi0", "--steps", "500"])
    assert ok.exit_code == 0, ok.output
    assert "uv run scripts/train.py pi0_mix_D_A_1-2 " in ok.output and "HF_LEROBOT_HOME=" in ok.output
    block = (mixture / "openpi" / "pi0_mix_D_A_1-2.py").read_text()
    assert "model=pi0_config.Pi0Config()," in block and "num_train_steps=500," in block
    # the same repo_id was exported again (default h264 now), replacing the lossless copy whole
    root = mixture / "openpi" / f"tread/{mixture.name}"
    assert root.stat().st_ino != before
    assert (
        json.loads((root / "meta" / "info.json").read_text())["features"]["observation.images.image"]["info"][
            "video.pix_fmt"
        ]
        == "yuv420p"
    )


def test_the_v21_copy_holds_the_d_episodes_the_run_selected(sample_dataset, tmp_path):
    """`tread mix` (no --config) of a run that relabelled some episodes (the paper's `select`), then `tread hooks
    openpi`: its v2.1 copy holds D's selected episodes, with their instructions, and no other episode of D."""
    out = tmp_path / "out"
    relabel_subset(sample_dataset, out, "select")
    args = ["mix", "--dataset", str(sample_dataset), "--output", str(out), "--with", "D_H", "--ratio", "1:1"]
    mixed = CliRunner().invoke(app, args)
    assert mixed.exit_code == 0, mixed.output
    mixdir = out / "mix_D_H_1-1"
    result = CliRunner().invoke(app, ["hooks", "openpi", "--mixture", str(mixdir)])
    assert result.exit_code == 0, result.output
    lines = (mixdir / "openpi" / "tread" / mixdir.name / "meta" / "episodes.jsonl").read_text().splitlines()
    episodes = [json.loads(line) for line in lines]
    source = LeRobotV3Dataset(sample_dataset)
    instructions = {m.tasks for m in source.episodes}
    trained = [(tuple(e["tasks"]), e["length"]) for e in episodes if tuple(e["tasks"]) in instructions]
    assert trained == [(source.episode(i).tasks, source.episode(i).length) for i in SUBSET]
    assert len(episodes) == len(LeRobotV3Dataset(mixdir).episodes)
