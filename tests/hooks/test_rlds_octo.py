"""RLDS export and the Octo hook: read back with the real tensorflow_datasets (builder_from_directory) and
compared with the LeRobot v3.0 sources frame by frame; paraphrase keys through Octo's own key-sampling
formula; the mixture's sampling ratio; the T5 16-token warning; bad input.

TensorFlow is only ever imported in child processes (as tread_local does): importing it before triton
(vLLM's) in one process aborts that process, and other test files import vLLM later in the session.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest
from conftest import SUBSET, SchemaAnswers, relabel_subset
from typer.testing import CliRunner

from tread_local.atomic import check_replaceable
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import MIXTURE_FILE, Mixture, build_mixture
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.hooks.octo import (
    CONFIG_FILE,
    OCTO_MAX_TOKENS,
    REPORT_FILE,
    RLDS_DIR,
    RLDS_EXPORT,
    OctoHookError,
    config_source,
    effective_shares,
    estimate_t5_tokens,
    t5_counter,
)
from tread_local.hooks.rlds import (
    LANGUAGE_KEY,
    UNSAMPLED_KEY,
    RldsError,
    export_rlds,
    language_keys,
    plan_episodes,
    prepare_rlds,
    split_validation,
    step_instructions,
)
from tread_local.hooks.settings import OctoSettings
from tread_local.labels import read_labels, write_labels
from tread_local.sources import open_source

OCTO_PYTHON = Path(__file__).resolve().parents[2] / ".venv" / "octo-tf215" / "bin" / "python"  # scripts/setup.sh

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("tensorflow_datasets") is None,
    reason="the rlds extra (requirements-rlds.txt) is not installed",
)

LONG = "carefully pick up the small orange block from the table and then place it very gently onto the yellow plate"
EXTRA = "grab it and put it down over there"

# Read every builder folder back with tensorflow_datasets, and draw language keys with Octo's
# sample_match_keys_uniform (octo/data/utils/data_utils.py) applied the way make_dataset_from_rlds
# applies it: to the trajectory dict (steps batched) inside a tf.data map.
READER = textwrap.dedent(
    """
    import json, sys
    from fnmatch import fnmatch
    import numpy as np
    import tensorflow as tf
    import tensorflow_datasets as tfds

    job = json.loads(sys.argv[1])
    out, arrays = {}, {}
    for tag, path in job["builders"].items():
        b = tfds.builder_from_directory(path)
        eps = []
        splits = [split for split in ("train", "val") if split in b.info.splits]
        episodes = [(split, ep) for split in splits for ep in tfds.as_numpy(b.as_dataset(split=split))]
        for e, (split, ep) in enumerate(episodes):
            steps = list(ep["steps"])
            for key in ("image", "wrist_image", "state"):
                if key in steps[0]["observation"]:
                    arrays[f"{tag}/{e}/{key}"] = np.stack([s["observation"][key] for s in steps])
            arrays[f"{tag}/{e}/action"] = np.stack([s["action"] for s in steps])
            lang = sorted(k for k in steps[0] if k.startswith("language_instruction"))
            eps.append({
                "split": split,
                "meta": {k: int(v) for k, v in ep["episode_metadata"].items()},
                "lang": {k: sorted({s[k].decode() for s in steps}) for k in lang},
                "flags": {k: [bool(s[k]) for s in steps] for k in ("is_first", "is_last", "is_terminal")},
                "reward": [float(s["reward"]) for s in steps], "discount": [float(s["discount"]) for s in steps],
            })
        out[tag] = {"episodes": eps, "splits": {k: v.num_examples for k, v in b.info.splits.items()}}

    seen_keys = []
    def sample_match_keys_uniform(d, key_template):  # Octo's formula: upper end exclusive
        match_keys = [key for key in d.keys() if fnmatch(key, key_template)]
        seen_keys.append(match_keys)
        if len(match_keys) > 1:
            stacked = tf.stack([d[key] for key in match_keys])
            idx = tf.random.uniform((), 0, len(stacked) - 1, dtype=tf.int32)
            return stacked[idx], idx
        return d[match_keys[0]], tf.constant(0)

    tf.random.set_seed(0)
    path = job["builders"][job["sample"]]  # <data_dir>/<name>/<version>, opened as Octo opens it
    b = tfds.builder(path.split("/")[-2], data_dir="/".join(path.split("/")[:-2]))
    skip = {"steps": {"observation": {"image": tfds.decode.SkipDecoding(), "wrist_image": tfds.decode.SkipDecoding()}}}
    trajs = b.as_dataset(split="train", decoders=skip).map(lambda ep: ep["steps"].batch(1_000_000).get_single_element())
    drawn = trajs.cache().repeat(job["repeats"]).map(lambda t: sample_match_keys_uniform(t, "language_instruction*"))
    draws = [(s[0].decode(), int(i)) for s, i in tfds.as_numpy(drawn)]
    out["sampling"] = {"keys": seen_keys[0], "draws": draws, "builder": type(b).__name__}
    np.savez(job["arrays"], **arrays)
    print(json.dumps(out))
    """
)


def read_back(
    builders: dict[str, Path], sample: str, tmp: Path, repeats: int = 60, python: str = sys.executable
) -> tuple[dict, dict]:
    job = {
        "builders": {k: str(v) for k, v in builders.items()},
        "sample": sample,
        "repeats": repeats,
        "arrays": str(tmp / "arrays.npz"),
    }
    script = (
        tmp / "read_rlds.py"
    )  # a file, not `-c`: AutoGraph (tf.data's map) reads the function's source to convert len()
    script.write_text(READER)
    proc = subprocess.run(
        [python, str(script), json.dumps(job)],
        capture_output=True,
        text=True,
        check=False,
        env={"TF_CPP_MIN_LOG_LEVEL": "2", "PATH": "/usr/bin:/bin", "HOME": str(tmp)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(job["arrays"]) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(proc.stdout.strip().splitlines()[-1]), arrays


@pytest.fixture(scope="module")
def run(sample_dataset, tmp_path_factory):
    """A finished run whose paraphrases are edited: episode 0 gets a third one, episode 1 a long one (> 16 T5
    tokens), episode 2 keeps two (so its keys are filled by cycling)."""
    out = tmp_path_factory.mktemp("octo") / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out)})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    records = read_labels(out / "labels.jsonl")
    for record in records.values():  # two paraphrases each, the chosen one and another, whatever the fake answered
        for seg in record.segments:
            seg.paraphrases = [seg.chosen, next(p for p in seg.paraphrases if p != seg.chosen)]
    for i, extra in ((0, EXTRA), (1, LONG), (3, EXTRA)):
        for seg in records[i].segments:
            seg.paraphrases.append(extra)
    write_labels(out / "labels.jsonl", records)
    return cfg, list(read_labels(out / "labels.jsonl").values())


@pytest.fixture(scope="module")
def hook(run):
    """`tread hooks octo --all-paraphrases` on a D_H mixture (1:2), through the CLI; plus D_A exported on its own."""
    cfg, records = run
    mix = build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:2", materialise=False)
    result = CliRunner().invoke(app, ["hooks", "octo", "--mixture", str(mix.path), "--all-paraphrases"])
    assert result.exit_code == 0, result.output
    d_a = export_rlds(
        cfg.output_dir / "D_A",
        cfg.output_dir / "rlds_d_a",
        "tread_d_a",
        "D_A",
        records,
        labels_path=cfg.output_dir / "labels.jsonl",
    )
    report = json.loads((mix.path / REPORT_FILE).read_text())
    builders = {d["domain"]: Path(d["builder_dir"]) for d in report["datasets"]} | {"D_A": d_a.builder_dir}
    back, arrays = read_back(builders, "D_H", mix.path.parent)
    return mix, result.output, report, back, arrays, builders


def test_a_rerun_of_the_hook_may_replace_its_rlds_folder(hook):
    """What TFDS wrote into <mixture>/rlds/ is the kind of folder the hook replaces (RLDS_EXPORT's marks)."""
    rlds = hook[0].path / RLDS_DIR
    assert RLDS_EXPORT.holds(rlds)
    check_replaceable(rlds, RLDS_EXPORT)


def test_octos_tensorflow_reads_the_export_alike(hook, tmp_path):
    """Octo's own versions (TensorFlow 2.15, tensorflow-datasets 4.9.2, numpy 1.24: .venv/octo-tf215 from
    requirements-octo.txt) read what tensorflow-datasets 4.9.10 wrote: the same episodes, steps, keys, splits,
    pixels and numbers, and Octo's key sampling over them draws the same."""
    if not (OCTO_PYTHON.parent.parent / "lib").is_dir():
        pytest.fail(f"{OCTO_PYTHON}: no Octo reader environment (run scripts/setup.sh)")
    _, _, _, back, arrays, builders = hook
    versions = subprocess.run(
        [
            str(OCTO_PYTHON),
            "-c",
            "import tensorflow as t, tensorflow_datasets as d; print(t.__version__, d.__version__)",
        ],
        capture_output=True,
        text=True,
        check=True,
        env={"TF_CPP_MIN_LOG_LEVEL": "2", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    ).stdout.split()
    assert versions == ["2.15.0", "4.9.2"]
    octo_back, octo_arrays = read_back(builders, "D_H", tmp_path, python=str(OCTO_PYTHON))
    assert octo_back == back
    assert sorted(octo_arrays) == sorted(arrays)
    for key, value in arrays.items():
        np.testing.assert_array_equal(octo_arrays[key], value, err_msg=key)


def _ds_of(cfg, domain: str) -> LeRobotV3Dataset:
    return LeRobotV3Dataset(cfg.dataset if domain == "D" else cfg.output_dir / domain)


@pytest.mark.parametrize("domain", ["D", "D_A", "D_H"])
def test_every_frame_state_action_and_instruction_equal_the_source(run, hook, domain):
    cfg, records = run
    _, _, report, back, arrays, _ = hook
    dataset, source = _ds_of(cfg, domain), LeRobotV3Dataset(cfg.dataset)
    planned = plan_episodes(dataset, domain, records)
    # the hook's D and D_H hold the report's source episodes out as val; D_A, exported alone, has train only
    val = set(report["val_source_episodes"]) if domain != "D_A" else set()
    episodes = [e for e in planned if e.source_episode not in val] + [e for e in planned if e.source_episode in val]
    got = back[domain]["episodes"]
    assert len(got) == len(dataset.episodes) == len(episodes)
    n_val = sum(e.source_episode in val for e in planned)
    assert [ep["split"] for ep in got] == ["train"] * (len(planned) - n_val) + ["val"] * n_val
    assert back[domain]["splits"] == {"train": len(planned) - n_val} | ({"val": n_val} if val else {})
    assert (0 < n_val < len(planned)) == (domain != "D_A")
    primary, wrist = dataset.video_keys
    for e, (plan, ep) in enumerate(zip(episodes, got, strict=True)):
        n = plan.end_frame - plan.start_frame
        assert ep["meta"] == {
            "episode": plan.episode,
            "source_episode": plan.source_episode,
            "start_frame": plan.start_frame,
            "end_frame": plan.end_frame,
        }
        # pixels: the exported dataset's own decoded frames, and the source's frames of that range
        frames = range(plan.start_frame, plan.end_frame)
        for key, cam in (("image", primary), ("wrist_image", wrist)):
            assert arrays[f"{domain}/{e}/{key}"].dtype == np.uint8
            np.testing.assert_array_equal(
                arrays[f"{domain}/{e}/{key}"], dataset.decode_frames(plan.episode, cam, range(n))
            )
            np.testing.assert_array_equal(
                arrays[f"{domain}/{e}/{key}"], source.decode_frames(plan.source_episode, cam, frames)
            )
        src = source.read_arrays(plan.source_episode)
        np.testing.assert_array_equal(
            arrays[f"{domain}/{e}/state"],
            src["observation.state"][plan.start_frame : plan.end_frame].astype(np.float32),
        )
        np.testing.assert_array_equal(
            arrays[f"{domain}/{e}/action"], src["action"][plan.start_frame : plan.end_frame].astype(np.float32)
        )
        assert ep["lang"][LANGUAGE_KEY] == [dataset.episode(plan.episode).tasks[0]]
        assert ep["flags"]["is_first"] == [True] + [False] * (n - 1)
        assert ep["flags"]["is_last"] == ep["flags"]["is_terminal"] == [False] * (n - 1) + [True]
        assert ep["reward"] == [0.0] * (n - 1) + [1.0] and ep["discount"] == [1.0] * n


def test_paraphrase_keys_hold_every_paraphrase(run, hook):
    _, records = run
    _, _, _, back, _, _ = hook
    by_episode = {r.episode_index: r for r in records}
    keys = language_keys(3)
    assert keys == [LANGUAGE_KEY, "language_instruction_2", "language_instruction_3", UNSAMPLED_KEY]
    for ep in back["D_H"]["episodes"]:
        assert sorted(ep["lang"]) == keys
        seg = next(
            s for s in by_episode[ep["meta"]["source_episode"]].segments if s.start_frame == ep["meta"]["start_frame"]
        )
        values = [ep["lang"][k][0] for k in keys]
        assert values[0] == values[-1] == seg.chosen  # the unsampled key repeats language_instruction
        assert set(values) == {seg.chosen, *seg.paraphrases} - {seg.label}  # every paraphrase (the label was dropped)
    assert [sorted(ep["lang"]) for ep in back["D_A"]["episodes"]] == [[LANGUAGE_KEY]] * len(back["D_A"]["episodes"])
    assert [sorted(ep["lang"]) for ep in back["D"]["episodes"]] == [[LANGUAGE_KEY]] * len(back["D"]["episodes"])


def test_d_h_holds_the_chosen_paraphrase_by_default_as_the_papers(run, hook):
    """Algorithm 1 keeps one paraphrase per sub-trajectory: by default D_H's only language key is the chosen one."""
    cfg, records = run
    by_episode = {r.episode_index: r for r in records}
    job = prepare_rlds(cfg.output_dir / "D_H", "tread_d_h", "D_H", records, labels_path=cfg.output_dir / "labels.jsonl")
    assert job.spec["keys"] == [LANGUAGE_KEY]
    for plan in job.episodes:
        seg = next(s for s in by_episode[plan.source_episode].segments if s.start_frame == plan.start_frame)
        assert plan.instructions == (seg.chosen,) and len(seg.paraphrases) > 1
    assert hook[2]["paraphrases"] == "all"  # the fixture's --all-paraphrases reached the export and the report


def test_octo_sampler_reaches_every_paraphrase_and_never_the_copy(run, hook):
    """Octo's formula over the keys as tf.data hands them over: sorted, the copy last, so it is never drawn and
    every real paraphrase of the training episodes is."""
    _, records = run
    _, _, report, back, _, _ = hook
    s = back["sampling"]
    assert s["builder"] == "ReadOnlyBuilder"  # tfds.builder(name, data_dir) found the export without its code
    assert s["keys"] == sorted(s["keys"]) and s["keys"][-1] == UNSAMPLED_KEY
    k = len(s["keys"]) - 1
    idx = {i for _, i in s["draws"]}
    assert idx == set(range(k))  # 0..k-1 drawn, never k (the copy)
    trained = [r for r in records if r.episode_index not in report["val_source_episodes"]]
    reachable = {t for r in trained for seg in r.segments for t in [seg.chosen, *seg.paraphrases] if t != seg.label}
    assert {t for t, _ in s["draws"]} == reachable


def test_val_split_holds_whole_source_episodes_out_with_a_seeded_draw():
    assert split_validation(range(4), 0.05, 0) == split_validation(
        [3, 2, 1, 0, 0], 0.05, 0
    )  # order, repeats: no matter
    assert len(split_validation(range(4), 0.05, 0)) == 1  # at least one
    assert len(split_validation(range(100), 0.05, 0)) == 5
    assert len(split_validation(range(3), 0.9, 0)) == 2  # at most n - 1: train keeps one
    draws = {split_validation(range(100), 0.05, seed) for seed in range(5)}
    assert len(draws) > 1 and all(v <= set(range(100)) for v in draws)
    with pytest.raises(RldsError, match="at least 2 source episodes"):
        split_validation([7], 0.05, 0)
    with pytest.raises(OctoHookError, match="Octo settings: field 'val_fraction'"):
        OctoSettings(val_fraction=0)


def test_step_values_follow_the_keys():
    assert step_instructions(["a"]) == ["a"] and language_keys(1) == [LANGUAGE_KEY]
    assert step_instructions(["a", "b", "c"]) == ["a", "b", "c", "a"]
    keys = language_keys(12)
    assert max(keys) == UNSAMPLED_KEY and len(set(keys)) == 13  # also past 9 (_10 sorts before _2)


def _load_config(path: Path) -> dict:
    """Run the written Octo config with stand-ins for ml_collections and octo.utils.spec (not installed here)."""
    fakes = {
        "ml_collections": types.SimpleNamespace(ConfigDict=dict),
        "ml_collections.config_dict": types.SimpleNamespace(
            FieldReference=lambda value=None, default=None: value if value is not None else default,
            placeholder=lambda t: None,
        ),
        "octo": types.ModuleType("octo"),
        "octo.utils": types.ModuleType("octo.utils"),
        "octo.utils.spec": types.SimpleNamespace(
            ModuleSpec=types.SimpleNamespace(
                create=lambda name, *a, **kw: {
                    "module": name.split(":")[0],
                    "name": name.split(":")[1],
                    "args": a,
                    "kwargs": kw,
                }
            )
        ),
    }
    saved = {k: sys.modules.get(k) for k in fakes}
    sys.modules.update(fakes)
    try:
        namespace: dict = {}
        exec(compile(path.read_text(), str(path), "exec"), namespace)  # the file this test wrote
        return namespace["get_config"]()
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def test_config_has_the_papers_settings_and_the_mixture(run, hook):
    mix, _, _, back, _, _ = hook
    mixture = json.loads((mix.path / MIXTURE_FILE).read_text())
    config = _load_config(mix.path / CONFIG_FILE)
    assert config["pretrained_path"] == "hf://rail-berkeley/octo-small-1.5"
    assert (config["num_steps"], config["batch_size"]) == (50_000, 256)
    lr = config["optimizer"]["learning_rate"]
    assert (lr["name"], lr["peak_value"], lr["warmup_steps"], lr["decay_steps"], lr["init_value"]) == (
        "cosine",
        3e-4,
        2000,
        50_000,
        0.0,
    )
    inter = config["interleaved_dataset_kwargs"]
    assert inter["balance_weights"] is False and inter["batch_size"] == 256
    names = [d["name"] for d in inter["dataset_kwargs_list"]]
    assert names == ["tread_d", "tread_d_h"]
    for kw in inter["dataset_kwargs_list"]:
        assert kw["image_obs_keys"] == {"primary": "image", "wrist": "wrist_image"} and kw["proprio_obs_key"] == "state"
        assert kw["language_key"] == "language_instruction*" and Path(kw["data_dir"], kw["name"], "1.0.0").is_dir()
    assert config["update_config"]["model"]["observation_tokenizers"]["proprio"]["kwargs"]["obs_keys"] == ["proprio"]
    # The ratio Octo realises: make_interleaved_dataset's normalised weights (balance_weights=False), with the
    # training frames read back (num_transitions of the train split)
    # training frames read back: the mixture's less the held-out val episodes, which leave the shares as they are
    frames = {d: [len(ep["reward"]) for ep in back[d]["episodes"] if ep["split"] == "train"] for d in ("D", "D_H")}
    val_frames = {d: [len(ep["reward"]) for ep in back[d]["episodes"] if ep["split"] == "val"] for d in ("D", "D_H")}
    assert [sum(frames[d]) + sum(val_frames[d]) for d in ("D", "D_H")] == [d["frames"] for d in mixture["datasets"]]
    assert all(val_frames.values())
    train_frames = [sum(frames[d]) for d in ("D", "D_H")]
    shares = effective_shares(inter["sample_weights"], train_frames)
    assert shares == pytest.approx([mixture["weights"]["D"], mixture["weights"]["D_H"]])
    assert shares == pytest.approx([1 / 3, 2 / 3])
    if train_frames[0] != train_frames[1]:  # balancing would count the frames twice
        assert effective_shares(inter["sample_weights"], train_frames, balance_weights=True) != pytest.approx(shares)


def test_the_octo_config_keeps_the_projects_style(hook, tmp_path):
    """octo_finetune_config.py passes ruff check and ruff format --check with the project's settings
    (pyproject.toml): the one the hook wrote, and one for a mixture at a path no line can hold (spaces, both
    quotes, wide characters), whose long values are Python literals as ruff writes them."""
    from conftest import ruff_problems

    mix = hook[0]
    assert ruff_problems(mix.path / CONFIG_FILE) == ""
    mixture = Mixture.load(mix.path / MIXTURE_FILE)
    kwargs_list = _load_config(mix.path / CONFIG_FILE)["interleaved_dataset_kwargs"]["dataset_kwargs_list"]
    awkward = Path('/data/my robot\'s "demos"/ロボット データ') / ("a long folder name " * 4).strip() / "mix_D_H_1-2"
    kwargs_list = [{**kw, "data_dir": str(awkward / RLDS_DIR)} for kw in kwargs_list]
    for pretrained in ("hf://rail-berkeley/octo-small-1.5", "/models/" + "octo-base " * 12):
        text = config_source(awkward, mixture, kwargs_list, [0.25, 0.75], OctoSettings(pretrained=pretrained))
        config = tmp_path / CONFIG_FILE
        config.write_text(text)
        assert ruff_problems(config) == "", text
        loaded = _load_config(config)
        assert loaded["pretrained_path"] == pretrained
        assert loaded["interleaved_dataset_kwargs"]["dataset_kwargs_list"] == kwargs_list


def test_long_instructions_are_warned_about(run, hook):
    _, output, report, _, _, _ = hook
    over = report["instructions_over_limit"]
    assert report["token_limit"] == OCTO_MAX_TOKENS and report["token_counter"]
    assert over and {w["text"] for w in over} == {LONG}
    w = over[0]
    assert (w["dataset"], w["source_episode"], w["segment"]) == ("tread_d_h", 1, 0) and w["tokens"] > OCTO_MAX_TOKENS
    warnings = [ln for ln in output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == len(over) and "source episode 1, segment 0" in warnings[0] and LONG in warnings[0]


def test_token_counts():
    assert estimate_t5_tokens("pick up the bowl") == 5  # 4 words + </s>
    assert estimate_t5_tokens("put the counterclockwise-rotated spatula, 2 cm left.") > 10
    assert estimate_t5_tokens(LONG) > OCTO_MAX_TOKENS >= estimate_t5_tokens("put the orange block on the yellow plate")


def test_a_given_sentencepiece_model_is_used(tmp_path):
    import sentencepiece

    corpus = [
        f"pick up the {c} block and put it on the {d} plate" for c in ("red", "blue", "green") for d in ("big", "small")
    ]
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus * 20),
        model_prefix=str(tmp_path / "spiece"),
        vocab_size=40,
        model_type="unigram",
        hard_vocab_limit=False,
        minloglevel=2,
    )
    counter = t5_counter(tmp_path / "spiece.model")
    sp = sentencepiece.SentencePieceProcessor(model_file=str(tmp_path / "spiece.model"))
    assert (
        counter.method.startswith("sentencepiece:")
        and counter.count("pick up the red block") == len(sp.encode("pick up the red block")) + 1
    )
    with pytest.raises(OctoHookError, match="T5 tokenizer not found"):
        t5_counter(tmp_path / "nope.model")


# ------------------------------------------------------------------ bad input: one line, nothing written


def test_stale_labels_are_named(run):
    cfg, records = run
    changed = [r.model_copy(deep=True) for r in records]
    changed[2].segments[0].chosen = "something else entirely"
    with pytest.raises(RldsError, match=r": episode \d+: fields 'length'/'tasks'.*episode 2 segment 0.*stale"):
        plan_episodes(_ds_of(cfg, "D_H"), "D_H", changed)
    with pytest.raises(RldsError, match=r"needs the run's labels\.jsonl"):
        plan_episodes(_ds_of(cfg, "D_H"), "D_H", None)


def test_bad_camera_or_name_writes_nothing(run, tmp_path):
    cfg, _ = run
    with pytest.raises(RldsError, match=r"info.json: field 'features': no camera 'nope'"):
        export_rlds(cfg.dataset, tmp_path / "rlds", "tread_d", primary="nope")
    with pytest.raises(RldsError, match="lower-case identifier"):
        export_rlds(cfg.dataset, tmp_path / "rlds", "Tread-D")
    assert not (tmp_path / "rlds").exists() or not any((tmp_path / "rlds").iterdir())


def test_undecodable_video_fails_in_the_child_and_keeps_the_old_export(run, tmp_path):
    import shutil

    cfg, _ = run
    broken = tmp_path / "D"
    shutil.copytree(cfg.dataset, broken)
    ds = LeRobotV3Dataset(broken)
    video = ds.video_file(ds.episodes[-1].index, ds.video_keys[1])
    video.write_bytes(video.read_bytes()[:2000])
    old = tmp_path / "rlds" / "tread_d"
    old.mkdir(parents=True)
    (old / "marker").write_text("old")
    with pytest.raises(RldsError) as e:
        export_rlds(broken, tmp_path / "rlds", "tread_d")
    message = str(e.value)
    assert "\n" not in message and str(video) in message and "episode" in message
    assert (
        sorted(p.name for p in (tmp_path / "rlds").iterdir()) == ["tread_d"] and (old / "marker").read_text() == "old"
    )


def test_a_weights_only_mixture_of_a_subset_run_exports_its_d_episodes(sample_dataset, tmp_path):
    """The mixture the Octo section recommends (`tread mix --with D_H --no-materialise`) of a run that relabelled some
    episodes (the paper's `select`): D's RLDS export holds those episodes, whole (by their frames: no other two of the
    sample's episodes have as many), and the val split holds out one of them. Not read back with TensorFlow here (a
    second child process): the hook's own checks and the tests above do that."""
    out = tmp_path / "out"
    cfg = relabel_subset(sample_dataset, out, "select")
    records = list(read_labels(out / "labels.jsonl").values())
    mix = build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:2", materialise=False)
    result = CliRunner().invoke(app, ["hooks", "octo", "--mixture", str(mix.path)])
    assert result.exit_code == 0, result.output
    report = json.loads((mix.path / REPORT_FILE).read_text())
    d, d_h = report["datasets"]
    lengths = [m.length for m in LeRobotV3Dataset(sample_dataset).episodes]
    assert (d["domain"], d["episodes"], d["steps"] + d["val_steps"]) == ("D", 2, sum(lengths[i] for i in SUBSET))
    assert [a + b for i, a in enumerate(lengths) for b in lengths[i + 1 :]].count(sum(lengths[i] for i in SUBSET)) == 1
    segments = [s for rec in records for s in rec.segments]
    assert (d_h["episodes"], d_h["steps"] + d_h["val_steps"]) == (len(segments), d["steps"] + d["val_steps"])
    assert len(report["val_source_episodes"]) == 1 and set(report["val_source_episodes"]) <= set(SUBSET)


def test_cli_bad_mixture_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["hooks", "octo", "--mixture", str(tmp_path)])
    assert result.exit_code == 2
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and MIXTURE_FILE in errors[0] and "Traceback" not in result.output


def test_tensorflow_never_loaded_in_this_process(hook):
    assert not {"tensorflow", "tensorflow_datasets"} & set(sys.modules)  # see the module doc
