"""openpi norm_stats.json against numpy (sample dataset and a mixture), and the lerobot-train hook
checked flag by flag against the installed lerobot 0.4.4 source's config dataclasses (read with
`ast`: lerobot.configs.train does not import in this venv, whose lerobot is installed without its
dependencies), each policy's config built from the script's flags by the installed lerobot, and every
generated lerobot-train and lerobot-eval command parsed and checked by lerobot 0.6.1 itself (one side process,
tests/lerobot_scripts/lerobot_v61_commands.py, with .venv/lerobot-v61 first on the path)."""

from __future__ import annotations

import ast
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import SUBSET, SchemaAnswers, relabel_subset
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import build_mixture
from tread_local.formats.lerobot_v3 import DatasetError, LeRobotV3Dataset
from tread_local.formats.openpi_norm import NORM_STATS_FILE
from tread_local.hooks.lerobot import (
    EVALUATIONS,
    LIBERO_CAMERAS,
    POLICIES,
    HookError,
    TrainSettings,
    eval_commands,
    lerobot_eval_args,
    lerobot_train_args,
    script_args,
    write_eval_script,
    write_train_script,
)
from tread_local.hooks.norm_stats import compute_norm_stats, write_norm_stats
from tread_local.labels import read_labels
from tread_local.sources import open_source
from tread_local.testing.source_writers import REPO

OPENPI_FEATURES = {"state": "observation.state", "actions": "action"}  # the sample data's names


def _numpy_stats(root: Path) -> dict[str, dict[str, np.ndarray]]:
    ds = LeRobotV3Dataset(root)
    out = {}
    for key, feature in OPENPI_FEATURES.items():
        x = np.concatenate([ds.read_arrays(m.index)[feature] for m in ds.episodes]).astype(np.float64)
        out[key] = {
            "mean": x.mean(0),
            "std": x.std(0),
            "q01": np.quantile(x, 0.01, axis=0),
            "q99": np.quantile(x, 0.99, axis=0),
            "x": x,
        }
    return out


def _check_file(root: Path) -> None:
    data = json.loads((root / NORM_STATS_FILE).read_text())
    assert list(data) == ["norm_stats"] and set(data["norm_stats"]) == {"state", "actions"}
    want = _numpy_stats(root)
    meta_stats = json.loads((root / "meta" / "stats.json").read_text())
    for key, feature in OPENPI_FEATURES.items():
        got = data["norm_stats"][key]
        assert set(got) == {"mean", "std", "q01", "q99"}
        for name in ("mean", "std", "q01", "q99"):
            np.testing.assert_allclose(got[name], want[key][name], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(
                got[name], meta_stats[feature][name], rtol=1e-6, atol=1e-7
            )  # the writer's exact stats
        # openpi's histogram quantile (left edge of the first of 5000 bins whose cumulative count reaches q * n)
        # lies within one bin below the order statistic x_(ceil(q n)); the exact one interpolates x_(k), x_(k+1)
        x = want[key]["x"]
        n = len(x)
        for name, q in (("q01", 0.01), ("q99", 0.99)):
            for d in range(x.shape[1]):
                col = np.sort(x[:, d])
                edges = np.linspace(col[0] - 1e-10, col[-1] + 1e-10, 5001)
                approx = edges[np.searchsorted(np.cumsum(np.histogram(col, bins=edges)[0]), q * n)]
                order = col[max(math.ceil(q * n), 1) - 1]
                assert order - (edges[1] - edges[0]) - 1e-12 <= approx <= order + 1e-12
                low = math.floor((n - 1) * q)
                assert col[low] - 1e-12 <= got[name][d] <= col[min(low + 1, n - 1)] + 1e-12


def test_norm_stats_of_the_sample_dataset(sample_dataset, tmp_path):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(sample_dataset, root)  # the session's sample dataset stays untouched
    written = write_norm_stats(root)
    path, stats = written.path, written.stats
    assert path == root / NORM_STATS_FILE and stats["state"].count == sum(
        m.length for m in LeRobotV3Dataset(root).episodes
    )
    _check_file(root)
    assert not [p for p in root.iterdir() if p.name.endswith(".tmp")]
    # the file openpi's deserialiser would read: plain lists under norm_stats.<key>.<stat>
    assert json.loads(path.read_text())["norm_stats"]["actions"]["q99"] == stats["actions"].as_json()["q99"]


def test_missing_feature_is_a_clear_error(sample_dataset, tmp_path):
    root = Path(shutil.copytree(sample_dataset, tmp_path / "no_state"))
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["joints"] = info["features"].pop("observation.state")
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"field 'features': no numeric feature 'observation.state' \(or 'state'\)"):
        compute_norm_stats(root)


@pytest.fixture(scope="module")
def mixture(sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("nsh") / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out)})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    records = list(read_labels(out / "labels.jsonl").values())
    return build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:2").path


def test_every_written_dataset_carries_its_norm_stats(mixture):
    """D_A, D_H and the mixture get norm_stats.json when written, equal to a recomputation."""
    for root in (mixture.parent / "D_A", mixture.parent / "D_H", mixture):
        written = json.loads((root / NORM_STATS_FILE).read_text())["norm_stats"]
        for key, stats in compute_norm_stats(root).items():
            for name, value in stats.as_json().items():
                np.testing.assert_allclose(written[key][name], value, rtol=1e-12, atol=1e-12)
        _check_file(root)


def test_norm_stats_of_a_mixture_and_the_cli(mixture):
    result = CliRunner().invoke(app, ["stats", str(mixture)])
    assert result.exit_code == 0, result.output
    assert "q99" in result.output and "actions" in result.output and "norm_stats.json" in result.output
    _check_file(mixture)
    bad = CliRunner().invoke(app, ["stats", str(mixture / "nope")])
    assert bad.exit_code == 2 and "does not exist" in bad.output


# ------------------------------------------------------------------ lerobot-train flags vs lerobot's source


def _lerobot_dir() -> Path:
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("lerobot is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def _dataclasses(root: Path):
    """{class name: (base names, {field: annotation source})} of every class in lerobot's config files,
    and {choice name: class name} of the PreTrainedConfig.register_subclass(...) decorators."""
    files = [root / "configs" / f for f in ("train.py", "default.py", "policies.py")]
    files += sorted((root / "policies").glob("*/configuration_*.py"))
    classes, registered = {}, {}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ClassDef):
                continue
            fields = {
                stmt.target.id: ast.unparse(stmt.annotation)
                for stmt in node.body
                if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
            }
            classes[node.name] = ([ast.unparse(b) for b in node.bases], fields)
            for dec in node.decorator_list:
                if isinstance(dec, ast.Call) and ast.unparse(dec.func).endswith("register_subclass") and dec.args:
                    registered[dec.args[0].value] = node.name
    return classes, registered


def _fields(classes, name: str) -> dict[str, str]:
    bases, fields = classes.get(name, ([], {}))
    merged = {}
    for base in bases:
        merged.update(_fields(classes, base.split(".")[-1]))
    return merged | fields


def _check_value(annotation: str, value: str) -> None:
    kinds = {t.strip() for t in annotation.split("|")}
    if kinds & {"int"}:
        int(value)
    elif kinds & {"float"}:
        float(value)
    elif kinds & {"bool"}:
        assert value in ("true", "false"), value
    else:
        assert kinds & {"str", "Path"}, annotation


def _check_flags(args: list[str], classes, registered) -> None:
    policy_type = next(a.split("=", 1)[1] for a in args if a.startswith("--policy.type="))
    assert policy_type in registered, f"--policy.type={policy_type}: lerobot registers {sorted(registered)}"
    for arg in args:
        assert arg.startswith("--") and "=" in arg, arg
        dotted, value = arg[2:].split("=", 1)
        if dotted == "policy.type":
            continue
        *path, last = dotted.split(".")
        cls = "TrainPipelineConfig"
        for part in path:
            annotation = _fields(classes, cls).get(part)
            assert annotation is not None, f"--{dotted}: {cls} has no field {part!r}"
            cls = annotation.split("|")[0].strip().split(".")[-1]
            if cls == "PreTrainedConfig":
                cls = registered[policy_type]
        fields = _fields(classes, cls)
        assert last in fields, f"--{dotted}: no field {last!r} in {cls} (lerobot {_lerobot_dir()})"
        _check_value(fields[last], value)


@pytest.mark.parametrize("policy", sorted(POLICIES))
def test_every_lerobot_train_flag_is_a_field_of_lerobots_configs(mixture, policy, tmp_path):
    classes, registered = _dataclasses(_lerobot_dir())
    assert "TrainPipelineConfig" in classes and "DatasetConfig" in classes
    settings = TrainSettings(steps=3000, batch_size=16)
    path, args = write_train_script(mixture, policy, settings, output_dir=tmp_path / "run")
    assert path == mixture / f"train_{policy}.sh" and os.access(path, os.X_OK)
    assert script_args(path.read_text()) == args
    _check_flags(args, classes, registered)
    flags = dict(a[2:].split("=", 1) for a in args)
    assert flags["dataset.root"] == str(mixture.absolute()) and flags["policy.type"] == POLICIES[policy].type
    assert flags["steps"] == flags["policy.scheduler_decay_steps"] == "3000" and flags["batch_size"] == "16"
    assert LeRobotV3Dataset(flags["dataset.root"]).episodes  # the root is the mixture lerobot will read


def test_lerobot_builds_each_policys_config_from_the_scripts_flags(mixture, tmp_path):
    """The installed lerobot's own config classes, with their checks, take every --policy.* flag (in a
    subprocess: tests/lerobot_scripts/lerobot_policy_config.py), and hold the values upstream trains with."""
    flag_lists = []
    for policy in POLICIES:
        _, args = write_train_script(mixture, policy, output_dir=tmp_path / policy)
        flag_lists.append([a for a in args if a.startswith("--policy.")])
    too_long = [*flag_lists[0], "--policy.n_action_steps=11"]  # more than a chunk: lerobot's own check refuses it
    out = subprocess.run(
        [
            sys.executable,
            str(Path(__file__).parents[1] / "lerobot_scripts" / "lerobot_policy_config.py"),
            json.dumps([*flag_lists, too_long]),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    ).stdout
    *built, refused = [json.loads(line) for line in out.splitlines()]
    configs = dict(zip(POLICIES, built, strict=True))
    for policy, config in configs.items():
        assert "error" not in config, (policy, config)
        assert config["type"] == POLICIES[policy].type and config["pretrained_path"] == POLICIES[policy].pretrained
    pi0_fast, pi0, smolvla, pi05 = configs["pi0_fast"], configs["pi0"], configs["smolvla"], configs["pi05"]
    # pi0.5 as lerobot's LIBERO recipe: chunks of 50, 10 executed, a third (empty) camera beside the mixture's two
    assert (pi05["chunk_size"], pi05["n_action_steps"], pi05["empty_cameras"]) == (50, 10, 1)
    # openpi's pi0_fast_libero horizon; bfloat16 and gradient checkpointing as lerobot's pi0 docs train
    assert (pi0_fast["chunk_size"], pi0_fast["n_action_steps"]) == (10, 10)
    assert (pi0["chunk_size"], pi0["n_action_steps"]) == (50, 50)
    for config in (pi0_fast, pi0, pi05):
        assert (config["dtype"], config["gradient_checkpointing"], config["optimizer_lr"]) == ("bfloat16", True, 2.5e-5)
    assert (smolvla["optimizer_lr"], smolvla["chunk_size"]) == (1e-4, 50)  # SmolVLA's own defaults
    assert "n_action_steps" in refused["error"]


def test_the_script_runs_lerobot_train_only_where_it_can_start(mixture, tmp_path):
    """Exit 2 with a message where lerobot-train is missing or its environment lacks lerobot (as in
    tread-local's .venv); where it starts, it gets the script's arguments and the extra ones."""
    path, args = write_train_script(mixture, "pi0_fast", output_dir=tmp_path / "run")
    bin_dir, fake = tmp_path / "bin", tmp_path / "fake"
    bin_dir.mkdir()

    def run(interpreter: str, **env: str) -> subprocess.CompletedProcess:
        train = bin_dir / "lerobot-train"
        train.write_text(f"#!{interpreter}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
        train.chmod(0o755)
        return subprocess.run(
            ["bash", str(path), "--steps=7"],
            capture_output=True,
            text=True,
            check=False,
            env={"PATH": f"{bin_dir}:/usr/bin:/bin", **env},
        )

    missing = subprocess.run(
        ["bash", str(path)], capture_output=True, text=True, check=False, env={"PATH": "/usr/bin:/bin"}
    )
    assert missing.returncode == 2 and "lerobot-train not found" in missing.stderr
    broken = run(f"{sys.executable} -S")  # no site-packages: no lerobot
    assert broken.returncode == 2 and "cannot start" in broken.stderr and broken.stdout == ""
    (fake / "lerobot" / "scripts").mkdir(parents=True)
    for name in ("lerobot/__init__.py", "lerobot/scripts/__init__.py", "lerobot/scripts/lerobot_train.py"):
        (fake / name).write_text("")
    ok = run(f"{sys.executable} -S", PYTHONPATH=str(fake))
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout) == [*args, "--steps=7"]


def test_paper_defaults_and_cli(mixture):
    args = dict(a[2:].split("=", 1) for a in lerobot_train_args(mixture))
    assert (args["steps"], args["batch_size"], args["policy.optimizer_lr"]) == ("30000", "32", "2.5e-05")
    assert args["policy.scheduler_warmup_steps"] == "1000" and args["policy.scheduler_decay_steps"] == "30000"
    assert args["policy.pretrained_path"] == "lerobot/pi0fast-base"
    smolvla = dict(a[2:].split("=", 1) for a in lerobot_train_args(mixture, "smolvla"))
    assert smolvla["policy.optimizer_lr"] == "0.0001" and "policy.dtype" not in smolvla  # its own lr; no dtype field
    given = dict(a[2:].split("=", 1) for a in lerobot_train_args(mixture, "smolvla", TrainSettings(lr=3e-5)))
    assert given["policy.optimizer_lr"] == "3e-05"
    result = CliRunner().invoke(
        app, ["hooks", "lerobot", "--mixture", str(mixture), "--policy", "smolvla", "--steps", "500"]
    )
    assert result.exit_code == 0, result.output
    assert (
        "lerobot-train" in result.output and "--policy.type=smolvla" in result.output and "--steps=500" in result.output
    )
    bad = CliRunner().invoke(app, ["hooks", "lerobot", "--mixture", str(mixture.parent), "--policy", "pi0"])
    assert bad.exit_code == 2 and "no mixture file" in bad.output
    with pytest.raises(HookError, match="not one of"):
        lerobot_train_args(mixture, "act")
    for bad_settings in ({"steps": 0}, {"batch_size": 0}, {"warmup_steps": -1}, {"lr": 0.0}):
        with pytest.raises(HookError, match="training settings"):
            TrainSettings(**bad_settings)
    for hook in ("lerobot", "openpi"):  # both hooks' commands refuse them before writing anything
        bad = CliRunner().invoke(app, ["hooks", hook, "--mixture", str(mixture), "--steps", "0"])
        assert bad.exit_code == 2 and "training settings" in bad.output, bad.output


def test_the_flag_check_rejects_flags_lerobot_lacks():
    classes, registered = _dataclasses(_lerobot_dir())
    good = ["--policy.type=pi0_fast", "--steps=10"]
    _check_flags(good, classes, registered)
    for bad in ("--policy.optimizer_peak_lr=1e-4", "--dataset.path=/x", "--stepz=3", "--steps=ten"):
        with pytest.raises((AssertionError, ValueError)):
            _check_flags([*good, bad], classes, registered)
    with pytest.raises(AssertionError, match="lerobot registers"):
        _check_flags(["--policy.type=pi0fast"], classes, registered)  # lerobot <= 0.3's name


def test_the_train_script_reads_the_d_episodes_the_run_selected(sample_dataset, tmp_path):
    """`tread mix` (no --config) of a run that relabelled some episodes, then `tread hooks lerobot`: the dataset the
    script trains on holds D's selected episodes, with their instructions, and no other episode of D."""
    out = tmp_path / "out"
    relabel_subset(sample_dataset, out, "episodes")
    mixed = CliRunner().invoke(app, ["mix", "--dataset", str(sample_dataset), "--output", str(out), "--with", "D_A"])
    assert mixed.exit_code == 0, mixed.output
    result = CliRunner().invoke(app, ["hooks", "lerobot", "--mixture", str(out / "mix_D_A_1-2")])
    assert result.exit_code == 0, result.output
    args = dict(a[2:].split("=", 1) for a in script_args((out / "mix_D_A_1-2" / "train_pi0_fast.sh").read_text()))
    source = LeRobotV3Dataset(sample_dataset)
    instructions = {m.tasks for m in source.episodes}
    trained = [(m.tasks, m.length) for m in LeRobotV3Dataset(args["dataset.root"]).episodes if m.tasks in instructions]
    assert trained == [(source.episode(i).tasks, source.episode(i).length) for i in SUBSET]


# ------------------------------------------------------------------ lerobot 0.6.1 parses every command

V61_DIR = Path(os.environ.get("TREAD_LEROBOT_V61_DIR", REPO / ".venv" / "lerobot-v61"))  # scripts/setup.sh
V61_COMMANDS = Path(__file__).parents[1] / "lerobot_scripts" / "lerobot_v61_commands.py"
MEAN_STD = '--policy.normalization_mapping={"ACTION": "MEAN_STD", "STATE": "MEAN_STD", "VISUAL": "IDENTITY"}'


def _parse_v61(jobs: list[dict], tmp: Path) -> list[dict]:
    """What lerobot 0.6.1 makes of each command (one subprocess for all)."""
    if not (V61_DIR / "lerobot-0.6.1.dist-info").is_dir():
        pytest.fail(f"{V61_DIR}: no lerobot 0.6.1 (run scripts/setup.sh)")
    (tmp / "jobs.json").write_text(json.dumps(jobs))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(V61_DIR), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_CACHE": str(tmp / "hf_datasets"),
        "HF_LEROBOT_HOME": str(tmp / "lerobot_home"),
    }
    proc = subprocess.run(
        [sys.executable, str(V61_COMMANDS), str(tmp / "jobs.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    version, *results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert version == {"version": "0.6.1"} and len(results) == len(jobs)  # lerobot 0.6.1, not the venv's 0.4.4
    return results


def test_lerobot_061_parses_and_checks_every_generated_command(mixture, tmp_path):
    """Every policy's lerobot-train command and every lerobot-eval command after it, as lerobot 0.6.1's own parser
    and config classes take them (with validate(), the dataset's features and its meta/stats.json): the trained
    settings hold, pi0.5's QUANTILES normalisation finds q01/q99 and gives 2 (x - q01) / (q99 - q01) - 1, the
    evaluation loads the run's checkpoint with its settings and every LIBERO camera lands on one of its images.
    Flags lerobot refuses are refused here too."""
    jobs, where = [], []
    for policy in POLICIES:
        run = tmp_path / "runs" / policy
        _, args = write_train_script(mixture, policy, output_dir=run)
        jobs.append({"program": "lerobot-train", "args": args})
        where.append((policy, "train"))
        commands = eval_commands(write_eval_script(mixture, policy, output_dir=run).read_text())
        assert commands == {e: lerobot_eval_args(mixture, policy, e, output_dir=run) for e in EVALUATIONS}
        jobs += [{"program": "lerobot-eval", "args": commands[e]} for e in EVALUATIONS]
        where += [(policy, e) for e in EVALUATIONS]
    extra = {  # each its own run: lerobot-train refuses an output_dir that exists
        "mean_std": MEAN_STD,  # lerobot's LIBERO recipe, appended to the script
        "whole_chunk": "--policy.n_action_steps=50",  # a whole chunk: fine
        "too_long": "--policy.n_action_steps=51",  # more: PI05Config refuses it
        "no_field": "--policy.empty_camera=1",  # no such field
    }
    for name, flag in extra.items():
        args = lerobot_train_args(mixture, "pi05", output_dir=tmp_path / "runs" / f"pi05_{name}")
        jobs.append({"program": "lerobot-train", "args": [*args, flag]})
    bad_eval = lerobot_eval_args(mixture, "pi05", "libero", output_dir=tmp_path / "runs" / "pi05")
    jobs.append({"program": "lerobot-eval", "args": [*bad_eval, "--eval.n_episode=3"]})  # no such field
    *results, mean_std, whole_chunk, too_long, no_field, bad = _parse_v61(jobs, tmp_path)
    got = dict(zip(where, results, strict=True))
    assert not [(k, r["error"]) for k, r in got.items() if "error" in r]
    stats = json.loads((mixture / "meta" / "stats.json").read_text())
    cameras = LeRobotV3Dataset(mixture).video_keys
    for policy, hook in POLICIES.items():
        train = got[policy, "train"]
        assert train["policy"]["type"] == hook.type and train["policy"]["pretrained_path"] == hook.pretrained
        flags = dict(hook.flags)
        for name in ("chunk_size", "n_action_steps", "dtype"):
            if name in flags:
                assert str(train["policy"][name]) == flags[name], (policy, name)
        assert train["optimizer_lr"] == hook.lr and train["scheduler"]["num_decay_steps"] == train["train"]["steps"]
        assert len(train["image_features"]) == max(len(cameras), hook.camera_slots)
        modes = {"mean": "MEAN_STD", "q01": "QUANTILES"}[hook.stats[0]]
        assert train["normalization_mapping"] == {"VISUAL": "IDENTITY", "STATE": modes, "ACTION": modes}
        for key, feature in (("state", "observation.state"), ("action", "action")):
            x = np.array(train["raw"][key])
            lo, hi = (np.array(stats[feature][n]) for n in hook.stats)
            want = (
                2 * (x - lo) / np.where(hi > lo, hi - lo, 1e-8) - 1 if modes == "QUANTILES" else (x - lo) / (hi + 1e-8)
            )
            np.testing.assert_allclose(train["normalized"][key], want, rtol=1e-4, atol=1e-4)
        for evaluation, (_, env, tasks) in EVALUATIONS.items():
            ev = got[policy, evaluation]
            assert (ev["env"]["type"], ev["env"]["task"], ev["eval"]["n_episodes"]) == (env, tasks, 10)
            assert ev["pretrained_path"] == train["checkpoint"]  # the run's last checkpoint, its config.json
            assert ev["policy"]["n_action_steps"] == train["policy"]["n_action_steps"]
            assert ev["image_features"] == train["image_features"]
            assert ev["env_cameras"] == sorted(LIBERO_CAMERAS.values())
            landed = {ev["rename_map"].get(c, c) for c in ev["env_cameras"]}
            assert landed <= set(ev["image_features"]) and len(landed) == 2, (policy, evaluation, landed)
    assert "error" not in mean_std and mean_std["normalization_mapping"]["ACTION"] == "MEAN_STD"
    assert whole_chunk["policy"]["n_action_steps"] == 50 and "PI05Config" in too_long["error"]
    assert "empty_camera" in no_field["error"] and "n_episode" in bad["error"]


def test_pi05_needs_quantiles_in_the_mixtures_stats(mixture, tmp_path):
    """pi0.5 normalises with q01/q99: a mixture whose meta/stats.json lacks them is refused, naming the field."""
    copy = Path(shutil.copytree(mixture, tmp_path / mixture.name))
    stats_path = copy / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    assert {"q01", "q99"} <= set(stats["action"]) and {"q01", "q99"} <= set(stats["observation.state"])
    del stats["action"]["q99"]
    stats_path.write_text(json.dumps(stats))
    write_train_script(copy, "pi0", output_dir=tmp_path / "pi0")  # mean/std: still fine
    with pytest.raises(HookError, match=r"meta/stats.json: field 'action': no q99 \(pi05 normalises"):
        write_train_script(copy, "pi05", output_dir=tmp_path / "pi05")
    result = CliRunner().invoke(app, ["hooks", "lerobot", "--mixture", str(copy), "--policy", "pi05"])
    assert result.exit_code == 2 and "field 'action': no q99" in result.output


def test_the_cli_prints_the_evaluation_commands(mixture):
    result = CliRunner().invoke(app, ["hooks", "lerobot", "--mixture", str(mixture), "--policy", "pi05"])
    assert result.exit_code == 0, result.output
    assert "--policy.type=pi05" in result.output and "--policy.empty_cameras=1" in result.output
    assert result.output.count("lerobot-eval \\") == len(EVALUATIONS) and "--env.task=libero_10 " in result.output
    assert (mixture / "eval_pi05.sh").is_file() and os.access(mixture / "eval_pi05.sh", os.X_OK)
    with pytest.raises(HookError, match="not one of"):
        lerobot_eval_args(mixture, "pi05", "libero_90")


def test_the_eval_script_picks_one_evaluation(mixture, tmp_path):
    """`eval_<policy>.sh [name] [flags]` runs that evaluation's lerobot-eval with the extra flags; exit 2 otherwise."""
    path = write_eval_script(mixture, "pi05", output_dir=tmp_path / "run")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "lerobot-eval").write_text(f"#!{sys.executable} -S\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    (bin_dir / "lerobot-eval").chmod(0o755)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin"}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", str(path), *args], capture_output=True, text=True, check=False, env=env)

    want = lerobot_eval_args(mixture, "pi05", "libero_10", output_dir=tmp_path / "run")
    assert json.loads(run("libero_10", "--eval.n_episodes=2").stdout) == [*want, "--eval.n_episodes=2"]
    assert json.loads(run().stdout) == lerobot_eval_args(mixture, "pi05", "libero", output_dir=tmp_path / "run")
    unknown = run("libero_90")
    assert unknown.returncode == 2 and "not one of libero, libero_10, libero_plus" in unknown.stderr
    missing = subprocess.run(
        ["bash", str(path)], capture_output=True, text=True, check=False, env={"PATH": "/usr/bin:/bin"}
    )
    assert missing.returncode == 2 and "lerobot-eval not found" in missing.stderr
