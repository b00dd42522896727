"""Mixtures of D with D_A / D_H: ratio parsing, weights, Re-Mix, and a materialised mixture read
back by the real lerobot LeRobotDataset with the source's frames, actions and tasks."""

from __future__ import annotations

import itertools
import json
import math
import random
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import SUBSET, SUBSET_SELECTIONS, SchemaAnswers, one_line_error, relabel_subset
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.errors import TreadError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.datasets import sub_episodes
from tread_local.export.mix import (
    MIXTURE_FILE,
    MixError,
    Mixture,
    build_mixture,
    mix_spec,
    parse_ratio,
    plan_mixture,
    remix_weights,
    repeat_to,
    sampling_weights,
)
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset, SubEpisode
from tread_local.labels import read_labels
from tread_local.sources import open_source
from tread_local.sources.lerobot_v3 import open_lerobot_v3

RATIOS = ("1:2", "1:1.5", "1:1.1")


# ------------------------------------------------------------------ ratios and weights (no data)


@pytest.mark.parametrize(("text", "d", "x"), [("1:2", 1, 2), ("1:1.5", 1, 1.5), (" 2 : 2.2 ", 2, 2.2), ("3:1", 3, 1)])
def test_ratio_parses(text, d, x):
    ratio = parse_ratio(text)
    assert (ratio.d, ratio.augmented) == (d, x)
    assert math.isclose(sum(ratio.shares()), 1.0)


@pytest.mark.parametrize(
    ("text", "phrase"),
    [
        ("0:1", "ratio.D (before the colon)"),
        ("1:0", "ratio.D_X (after the colon)"),
        ("1:-2", "ratio.D_X (after the colon)"),
        ("-1:2", "ratio.D (before the colon)"),
        ("1:nan", "finite"),
        ("a:2", "valid number"),
        ("1", "need two numbers"),
        ("1:2:3", "need two numbers"),
        ("1:", "need two numbers"),
    ],
)
def test_bad_ratio_is_a_clear_error(text, phrase):
    with pytest.raises(MixError) as e:
        parse_ratio(text)
    assert repr(text) in str(e.value) and phrase in str(e.value)


def test_spec_rejects_bad_settings():
    with pytest.raises(MixError, match="field 'variant'"):
        mix_spec("D_X", "1:2")
    with pytest.raises(MixError, match="field 'smoothing'"):
        mix_spec("D_A", "1:2", smoothing=1.5)
    with pytest.raises(MixError, match="field 'step'"):
        mix_spec("D_H", "1:2", step=0)


def test_weights_are_frame_shares():
    assert sampling_weights("D_A", parse_ratio("1:2")) == pytest.approx({"D": 1 / 3, "D_A": 2 / 3})
    assert sampling_weights("D_H", parse_ratio("2:4")) == pytest.approx({"D": 1 / 3, "D_H": 2 / 3})
    assert sampling_weights("D_A", parse_ratio("1:1.1")) == pytest.approx({"D": 1 / 2.1, "D_A": 1.1 / 2.1})


def test_remix_update_matches_a_hand_computed_step():
    initial = {"D": 1 / 3, "D_A": 2 / 3}
    reference, proxy = {"D": 1.2, "D_A": 0.9}, {"D": 1.4, "D_A": 0.8}  # excess 0.2 and 0 (clipped)
    # by hand: w' = (1/3 e^0.04, 2/3 e^0) / sum; w'' = 0.95 w' + 0.05 initial
    a, b = (1 / 3) * math.exp(0.2 * 0.2), (2 / 3) * 1.0
    want = {"D": 0.95 * a / (a + b) + 0.05 / 3, "D_A": 0.95 * b / (a + b) + 0.05 * 2 / 3}
    got = remix_weights(initial, reference, proxy)
    assert got == pytest.approx(want, abs=1e-12) and math.isclose(sum(got.values()), 1.0)
    assert got["D"] > initial["D"]  # the domain the proxy lags on gains weight
    # no excess anywhere: the weights stay; smoothing 1: back to the initial weights
    assert remix_weights(initial, reference, {"D": 1.0, "D_A": 0.5}) == pytest.approx(initial)
    assert remix_weights(initial, reference, proxy, step=3.0, smoothing=1.0) == pytest.approx(initial)
    with pytest.raises(MixError, match=r"unknown domain.*D_H.*missing domain.*D_A"):
        remix_weights(initial, {"D": 1.0, "D_H": 1.0}, proxy)


def test_repeat_to_stays_within_half_the_longest_episode():
    rng = random.Random(0)
    for _ in range(200):
        items = [SubEpisode(i, 0, rng.randint(1, 90), "t") for i in range(rng.randint(1, 12))]
        multiplier = rng.uniform(0, 4)
        got = repeat_to(items, multiplier)
        total = sum(i.end - i.start for i in items)
        assert abs(sum(i.end - i.start for i in got) - multiplier * total) <= max(i.end for i in items) / 2 + 1e-9
        counts = Counter(got)
        assert all(math.floor(multiplier) <= counts[i] <= math.floor(multiplier) + 1 for i in items)


def test_plan_repeats_d_when_it_needs_more_copies():
    d = [SubEpisode(i, 0, 50, "d") for i in range(4)]  # 200 frames
    x = [SubEpisode(i, 0, 25, "x") for i in range(8)]  # 200 frames
    plan = plan_mixture(d, x, "D_A", parse_ratio("3:1"))
    assert plan.frames == {"D": 600, "D_A": 200}
    plan = plan_mixture(d, x, "D_A", parse_ratio("1:1.5"))
    assert plan.frames == {"D": 200, "D_A": 300} and plan.effective()["share_error"] == pytest.approx(0)


# ------------------------------------------------------------------ a tiny run, mixed


@pytest.fixture(scope="module")
def run(sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("mix") / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out)})
    summary = relabel(cfg, make_backend=lend(SchemaAnswers()))  # the mixture is under test, not the model
    assert summary.failed == 0
    return cfg, list(read_labels(out / "labels.jsonl").values())


@pytest.mark.parametrize("variant", ["D_A", "D_H"])
def test_weights_only_mixture_file(run, variant):
    cfg, records = run
    result = build_mixture(cfg, open_source(cfg.dataset), records, variant, "1:2", materialise=False)
    mixture = json.loads(result.mixture_file.read_text())
    assert result.path == cfg.output_dir / f"mix_{variant}_1-2" and not (result.path / "meta").exists()
    assert mixture["unit"] == "frames" and mixture["ratio"] == "1:2" and mixture["materialised"] is None
    d, x = mixture["datasets"]
    source = LeRobotV3Dataset(cfg.dataset)
    assert (d["name"], d["path"], d["episodes"], d["frames"]) == (
        "D",
        str(cfg.dataset),
        len(source.episodes),
        sum(m.length for m in source.episodes),
    )
    items = sub_episodes(records, variant)
    assert (x["name"], x["path"], x["episodes"]) == (variant, str(cfg.output_dir / variant), len(items))
    assert x["frames"] == sum(i.end - i.start for i in items)
    assert (d["weight"], x["weight"]) == pytest.approx((1 / 3, 2 / 3))
    assert x["frame_weight"] * x["frames"] == pytest.approx(x["weight"])


def test_bad_input_writes_nothing(run, tmp_path):
    cfg, records = run
    before = sorted(p.name for p in cfg.output_dir.iterdir())
    losses = tmp_path / "losses.json"
    losses.write_text(json.dumps({"domains": {"D": {"reference": 1, "proxy": 2}, "D_X": {"reference": 1, "proxy": 1}}}))
    with pytest.raises(
        MixError, match=r"losses.json: field 'domains': unknown domain\(s\) D_X; missing domain\(s\) D_A"
    ):
        build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:2", losses=losses)
    losses.write_text(
        json.dumps({"domains": {"D": {"reference": 1, "proxy": -2}, "D_A": {"reference": 1, "proxy": 1}}})
    )
    with pytest.raises(MixError, match=r"field 'domains.D.proxy'"):
        build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:2", losses=losses)
    for ratio in ("0:1", "1:-1.5"):
        with pytest.raises(MixError, match=r"field 'ratio\.D"):
            build_mixture(cfg, open_source(cfg.dataset), records, "D_A", ratio)
    assert sorted(p.name for p in cfg.output_dir.iterdir()) == before


def test_remix_weights_are_written_and_materialised(run, tmp_path):
    cfg, records = run
    losses = tmp_path / "losses.json"
    domains = {"D": {"reference": 1.2, "proxy": 1.4}, "D_H": {"reference": 0.9, "proxy": 0.95}}
    losses.write_text(json.dumps({"domains": domains}))
    result = build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:2", losses=losses, step=0.5, smoothing=0.1)
    mixture = json.loads(result.mixture_file.read_text())
    want = remix_weights({"D": 1 / 3, "D_H": 2 / 3}, {"D": 1.2, "D_H": 0.9}, {"D": 1.4, "D_H": 0.95}, 0.5, 0.1)
    assert result.path.name == "mix_D_H_1-2_remix"
    assert mixture["weights"] == pytest.approx(want) and mixture["remix"]["step"] == 0.5
    m = mixture["materialised"]
    assert m["share_error"] <= m["share_error_bound"]
    assert m["requested_share"]["D_H"] == pytest.approx(want["D_H"])


def test_a_materialised_mixture_replaces_its_folder_and_nothing_else(run):
    """The mixture's folder is replaced whole: a weights-only mixture with a hook's files beside it, or a
    materialised one; a folder of other files at that name is refused (one line) and kept."""
    cfg, records = run
    folder = build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:4", materialise=False).path
    (folder / "openpi").mkdir()
    (folder / "openpi" / "pi0_fast_mix_D_A_1-4.py").write_text("# a hook's output\n")
    result = build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:4")
    assert result.mixture.materialised is not None and not (folder / "openpi").exists()
    assert (
        build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:4").mixture.materialised.frames
        == result.mixture.materialised.frames
    )
    mine = cfg.output_dir / "mix_D_H_1-4"
    mine.mkdir()
    (mine / "notes.txt").write_text("notes")
    with pytest.raises(TreadError, match=r"mix_D_H_1-4: exists and is not a tread mixture; refusing to replace it"):
        build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:4")
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    shutil.rmtree(mine)


@pytest.fixture(scope="module")
def mixtures(run):
    cfg, records = run
    return {ratio: build_mixture(cfg, open_source(cfg.dataset), records, "D_A", ratio) for ratio in RATIOS}


@pytest.mark.parametrize("ratio", RATIOS)
def test_measured_frame_ratio_is_within_the_rounding_bound(run, mixtures, ratio):
    """Measured on the mixture lerobot reads: frames per domain from its episodes, against the request."""
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg, records = run
    result = mixtures[ratio]
    mixture = json.loads(result.mixture_file.read_text())
    m = mixture["materialised"]
    ds = LeRobotDataset(f"local/{result.path.name}", root=result.path, video_backend="torchcodec")
    assert ds.meta.total_episodes == len(m["episodes_of"]) and len(ds) == m["frames"]
    source = {ep.index: ep for ep in open_lerobot_v3(cfg.dataset)}
    allowed = {(i.source_episode, i.start, i.end, i.task) for i in sub_episodes(records, "D_A")}
    frames, longest = Counter(), 0
    for e, (domain, src, start, end) in enumerate(m["episodes_of"]):
        row = ds.meta.episodes[e]
        assert row["length"] == end - start
        if domain == "D":
            assert (start, end) == (0, source[src].length) and row["tasks"] == [source[src].instruction]
        else:
            assert (src, start, end, row["tasks"][0]) in allowed and len(row["tasks"]) == 1
        frames[domain] += end - start
        longest = max(longest, end - start)
    total = sum(frames.values())
    d, x = (float(v) for v in ratio.split(":"))
    want, got = x / (d + x), frames["D_A"] / total
    assert abs(got - want) <= longest / (2 * total)  # the bound of the largest-remainder rounding
    assert got == pytest.approx(m["effective_share"]["D_A"]) and m["share_error"] <= m["share_error_bound"]
    # every D episode and every sub-episode at least once; video linked, not copied
    assert {s for dom, s, *_ in m["episodes_of"] if dom == "D"} == set(source)
    assert {(s, a, b) for dom, s, a, b in m["episodes_of"] if dom == "D_A"} == {k[:3] for k in allowed}
    for mp4 in (cfg.dataset / "videos").rglob("*.mp4"):
        assert (result.path / mp4.relative_to(cfg.dataset)).stat().st_ino == mp4.stat().st_ino


def test_real_lerobot_reads_the_mixture_with_the_source_rows(run, mixtures):
    """Frames (within codec rounding), actions, states and tasks of a D episode and of a repeated
    sub-episode copy equal the source's."""
    pytest.importorskip("lerobot")
    pytest.importorskip("torchcodec")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg, _ = run
    result = mixtures["1:1.5"]
    episodes_of = json.loads(result.mixture_file.read_text())["materialised"]["episodes_of"]
    ds = LeRobotDataset(f"local/{result.path.name}", root=result.path, video_backend="torchcodec")
    source = {ep.index: ep for ep in open_lerobot_v3(cfg.dataset)}
    # actions and states of every episode, without decoding video
    actions = np.stack([a.numpy() for a in ds.hf_dataset["action"]])
    states = np.stack([s.numpy() for s in ds.hf_dataset["observation.state"]])
    for e, (_, src, start, end) in enumerate(episodes_of):
        first = int(ds.meta.episodes[e]["dataset_from_index"])
        arrays = source[src].arrays()
        np.testing.assert_array_equal(actions[first : first + end - start], arrays["action"][start:end])
        np.testing.assert_array_equal(states[first : first + end - start], arrays["observation.state"][start:end])
    # frames: the first D episode and the last episode (a repetition of a sub-episode)
    worst = 0
    for e in (0, len(episodes_of) - 1):
        _, src, start, end = episodes_of[e]
        first = int(ds.meta.episodes[e]["dataset_from_index"])
        for cam in source[src].cameras:
            want = source[src].frames(cam, list(range(start, end)))
            for i in range(end - start):
                item = ds[first + i]
                got = (item[cam].permute(1, 2, 0).numpy() * 255).round().astype(np.int64)
                worst = max(worst, int(np.abs(got - want[i].astype(np.int64)).max()))
                assert item["task"] == ds.meta.episodes[e]["tasks"][0]
                assert int(item["episode_index"]) == e
    assert worst <= 3
    counts = Counter(tuple(x) for x in episodes_of)
    assert counts[tuple(episodes_of[-1])] >= 2  # the last one is a repetition


def test_cli_mix(run, tmp_path):
    from typer.testing import CliRunner

    from tread_local.cli import app

    cfg, _ = run
    args = ["mix", "--dataset", str(cfg.dataset), "--output", str(cfg.output_dir), "--with", "D_H"]
    bad = CliRunner().invoke(app, [*args, "--ratio", "0:1"])
    assert bad.exit_code == 2 and "ratio.D" in bad.output
    ok = CliRunner().invoke(app, [*args, "--ratio", "1:1.1", "--no-materialise"])
    assert ok.exit_code == 0, ok.output
    mixture = json.loads((cfg.output_dir / "mix_D_H_1-1.1" / MIXTURE_FILE).read_text())
    assert mixture["weights"] == pytest.approx({"D": 1 / 2.1, "D_H": 1.1 / 2.1})


# ------------------------------------------------------------------ a run of some of the episodes


@pytest.fixture(scope="module")
def subset(sample_dataset, tmp_path_factory):
    """A run that relabelled SUBSET, by `select`, and its D_H mixture's file (weights only)."""
    out = tmp_path_factory.mktemp("mix-subset") / "out"
    cfg = relabel_subset(sample_dataset, out, "select")
    records = list(read_labels(out / "labels.jsonl").values())
    return cfg, build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:2", materialise=False).mixture_file


@pytest.mark.parametrize("how", list(SUBSET_SELECTIONS))
def test_mix_without_config_mixes_the_episodes_the_run_selected(sample_dataset, tmp_path, how):
    """`tread mix --dataset --output` on a run of some episodes (by `episodes`, or the paper's `select`) writes the
    mixture.json that `tread mix --config` does: D is the relabelled episodes, recorded by index."""
    out = tmp_path / "out"
    relabel_subset(sample_dataset, out, how)
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps({"dataset": str(sample_dataset), "output": str(out), **SUBSET_SELECTIONS[how]}))
    written = {}
    for args in (["--config", str(config)], ["--dataset", str(sample_dataset), "--output", str(out)]):
        result = CliRunner().invoke(app, ["mix", *args, "--with", "D_H", "--no-materialise"])
        assert result.exit_code == 0 and "warning" not in result.output, result.output
        written[args[0]] = (out / "mix_D_H_1-2" / MIXTURE_FILE).read_text()
    assert written["--dataset"] == written["--config"]
    d = Mixture.load(out / "mix_D_H_1-2" / MIXTURE_FILE).dataset("D")
    source = LeRobotV3Dataset(sample_dataset)
    assert (d.episodes, d.episode_indices) == (2, SUBSET)
    assert d.frames == sum(source.episode(i).length for i in SUBSET)


def test_mix_warns_where_the_run_recorded_no_selection(subset, tmp_path):
    """Without summary.json (a run that never finished), D is every episode, with one line saying so; a malformed
    record is a one-line error naming the file and the field."""
    cfg, _ = subset
    out = Path(shutil.copytree(cfg.output_dir, tmp_path / "out"))
    summary = json.loads((out / "summary.json").read_text())
    args = ["mix", "--dataset", str(cfg.dataset), "--output", str(out), "--with", "D_A", "--no-materialise"]
    (out / "summary.json").write_text(json.dumps({**summary, "selection": {**summary["selection"], "per_task": 0}}))
    assert "summary.json: field 'selection.per_task'" in one_line_error(CliRunner().invoke(app, args))
    (out / "summary.json").unlink()
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "summary.json: no record of the run's episode selection" in warnings[0], warnings
    assert "2 of them unlabelled (e.g. [0, 2])" in warnings[0]
    assert Mixture.load(out / "mix_D_A_1-2" / MIXTURE_FILE).dataset("D").episode_indices == [0, 1, 2, 3]


def test_a_mixture_file_of_format_1_still_reads(run, subset, tmp_path):
    """A tread-mixture/1 file (no `episode_indices`) reads: its D is a materialised mixture's D episodes, or every
    episode of D's dataset; where a weights-only one held only some, which ones is unknown: one line naming the file
    and the field."""
    mixtures = {}
    for name, (cfg, _) in (("all", run), ("subset", subset)):
        records = list(read_labels(cfg.output_dir / "labels.jsonl").values())
        mixtures[name] = build_mixture(cfg, open_source(cfg.dataset), records, "D_A", "1:3").mixture
    for (name, mixture), materialised in itertools.product(mixtures.items(), (True, False)):
        old = mixture.model_dump(mode="json") | {"format": "tread-mixture/1"}
        for d in old["datasets"]:
            del d["episode_indices"]
        old["materialised"] = old["materialised"] if materialised else None
        path = tmp_path / f"{name}-{materialised}.json"
        path.write_text(json.dumps(old))
        loaded = Mixture.load(path)
        x = loaded.dataset("D_A")
        assert [m.index for m in loaded.episodes_in("D_A", path)] == list(range(x.episodes))
        if name == "subset" and not materialised:
            with pytest.raises(MixError) as e:
                loaded.episodes_in("D", path)
            assert str(e.value).startswith(f"{path}: field 'datasets[D].episode_indices': missing, and the mixture's 2")
            assert "\n" not in str(e.value)
        else:
            assert [m.index for m in loaded.episodes_in("D", path)] == (SUBSET if name == "subset" else [0, 1, 2, 3])


def test_bad_episode_indices_are_one_line_naming_the_field(subset, tmp_path):
    _, mixture_file = subset
    good = json.loads(mixture_file.read_text())
    path = tmp_path / MIXTURE_FILE
    for indices, phrase in (
        ([1, 1], "field 'datasets.0.episode_indices': Value error, an episode is listed twice"),
        ([1], "field 'datasets.0.episode_indices': Value error, 1 episodes, but field 'episodes' says 2"),
        ([1, -3], "field 'datasets.0.episode_indices.1'"),
    ):
        path.write_text(
            json.dumps({**good, "datasets": [{**good["datasets"][0], "episode_indices": indices}, good["datasets"][1]]})
        )
        with pytest.raises(MixError) as e:
            Mixture.load(path)
        assert str(e.value).startswith(f"{path}: {phrase}") and "\n" not in str(e.value), e.value
    path.write_text(
        json.dumps({**good, "datasets": [{**good["datasets"][0], "episode_indices": [1, 7]}, good["datasets"][1]]})
    )
    with pytest.raises(MixError, match=r"field 'datasets\[D\]\.episode_indices': episodes \[7\] are not in "):
        Mixture.load(path).episodes_in("D", path)
