"""`tread remix` (tread_local/remix): the update rule against hand-computed numbers, the direction Re-Mix predicts
on synthetic domains, resuming, and the command's mixture read by Mixture.load and `tread hooks lerobot`."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from conftest import SUBSET, SchemaAnswers, relabel_subset
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.export.mix import MIXTURE_FILE, Mixture, MixtureDataset, RemixRun, build_mixture
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset, NewEpisode, write_dataset
from tread_local.labels import read_labels
from tread_local.remix.data import DataSettings, load_mixture_data
from tread_local.remix.train import RemixConfig, run_remix
from tread_local.remix.update import domain_means, proxy_objective, running_mean, update_weights
from tread_local.sources import open_source

# ------------------------------------------------------------------ the update rule (no data)


def test_update_rule_matches_hand_computed_steps():
    """Two steps from alpha_0 = (0.25, 0.75), step size 0.5, smoothing 0.1.

    Step 1: domains (0, 0, 1, 1), proxy (1.0, 0.5, 2.0, 1.0), reference (0.6, 0.9, 1.2, 1.5):
      excess (0.4, -0.4, 0.8, -0.5), clipped (0.4, 0, 0.8, 0);
      per-domain mean, divided by the domain's non-zero count: m = (0.4 / 1, 0.8 / 1) = (0.4, 0.8);
      0.25 * e^0.2 = 0.305350690, 0.75 * e^0.4 = 1.118868523, sum 1.424219213 -> (0.214398659, 0.785601341);
      smoothed: 0.9 * 0.214398659 + 0.1 * 0.25 = 0.217958793, 0.9 * 0.785601341 + 0.1 * 0.75 = 0.782041207.
      Proxy objective, unclipped excess: means ((0.4 - 0.4) / 2, (0.8 - 0.5) / 2) = (0, 0.15),
      weighted by alpha_1: 0.782041207 * 0.15 = 0.117306181.
    Step 2: domains (0, 1, 1, 1), proxy (0.5, 1.0, 1.2, 0.3), reference (0.7, 0.4, 1.0, 0.9):
      excess (-0.2, 0.6, 0.2, -0.6), clipped (0, 0.6, 0.2, 0); m = (0 / max(0, 1), 0.8 / 2) = (0, 0.4)
      (0.4, not 0.8 / 3: upstream's divisor counts the non-zero clipped losses);
      0.217958793 * e^0 = 0.217958793, 0.782041207 * e^0.2 = 0.955187287, sum 1.173146080
      -> (0.185789986, 0.814210014); smoothed: (0.192210987, 0.807789013).
    Mean over the steps: ((0.217958793 + 0.192210987) / 2, (0.782041207 + 0.807789013) / 2)
      = (0.205084890, 0.794915110)."""
    alpha0 = torch.tensor([0.25, 0.75], dtype=torch.float64)
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    d1, d2 = torch.tensor([0, 0, 1, 1]), torch.tensor([0, 1, 1, 1])
    p1, r1 = t(1.0, 0.5, 2.0, 1.0), t(0.6, 0.9, 1.2, 1.5)
    a1, m1 = update_weights(alpha0, alpha0, p1, r1, d1, 0.5, 0.1)
    assert m1.tolist() == pytest.approx([0.4, 0.8], abs=1e-12)
    assert a1.tolist() == pytest.approx([0.217958793, 0.782041207], abs=1e-9)
    assert float(proxy_objective(p1, r1, d1, a1)) == pytest.approx(0.117306181, abs=1e-9)
    a2, m2 = update_weights(a1, alpha0, t(0.5, 1.0, 1.2, 0.3), t(0.7, 0.4, 1.0, 0.9), d2, 0.5, 0.1)
    assert m2.tolist() == pytest.approx([0.0, 0.4], abs=1e-12)
    assert a2.tolist() == pytest.approx([0.192210987, 0.807789013], abs=1e-9)
    average = running_mean(running_mean(alpha0, a1, 0), a2, 1)  # alpha_0 drops out after the first step
    assert average.tolist() == pytest.approx([0.205084890, 0.794915110], abs=1e-9)


def test_domain_means_and_gradient_reach_the_proxy_only():
    assert domain_means(torch.tensor([1.0, 0.0, 3.0]), torch.tensor([2, 2, 2]), 3).tolist() == [0.0, 0.0, 2.0]
    proxy = torch.tensor([1.0, 2.0], requires_grad=True)
    reference = torch.tensor([0.5, 0.5], requires_grad=True)
    proxy_objective(proxy, reference, torch.tensor([0, 1]), torch.tensor([0.3, 0.7])).backward()
    assert proxy.grad.tolist() == pytest.approx([0.3, 0.7]) and reference.grad is None


# ------------------------------------------------------------------ synthetic domains

SIZE, FRAMES = 32, 40


def _fake_encoder(texts):  # a fixed unit vector per text: the instruction is not under test here
    rows = [np.random.default_rng(int(hashlib.sha256(t.encode()).hexdigest()[:8], 16)).normal(size=384) for t in texts]
    return np.stack([r / np.linalg.norm(r) for r in rows])


def _domain(root, learnable: bool, episodes: int, seed: int):
    rng = np.random.default_rng(seed)

    def episode(e):
        state = rng.uniform(-1, 1, size=(FRAMES, 2)).astype(np.float32)
        frames = np.zeros((FRAMES, SIZE, SIZE, 3), np.uint8)
        frames[..., 0] = ((state[:, 0] + 1) * 127).astype(np.uint8)[:, None, None]  # the state, shown as colour
        if learnable:  # a function of the state
            action = np.stack([state[:, 0], -state[:, 1], state[:, 0] * state[:, 1]], 1)
        else:  # pure noise
            action = rng.normal(size=(FRAMES, 3))
        task = f"{'reach' if learnable else 'wander'} {e % 2}"
        arrays = {"observation.state": state, "action": action.astype(np.float32)}
        return NewEpisode(task=task, frames={"observation.images.image": frames}, arrays=arrays)

    write_dataset(root, fps=10, episodes=(episode(e) for e in range(episodes)))
    return MixtureDataset(name="", path=root, episodes=episodes, frames=episodes * FRAMES, weight=1, frame_weight=1)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """D: actions pure noise, weight 0.7; D_A: actions a function of the state, under-weighted at 0.3. D has more
    frames (16 episodes to 6), so that a reference of 150 steps cannot memorise its noise (and then show an excess
    loss there that nothing learnable causes)."""
    root = tmp_path_factory.mktemp("remix")
    weights = {"D": 0.7, "D_A": 0.3}
    datasets = []
    for name, learnable, seed in (("D", False, 1), ("D_A", True, 2)):
        d = _domain(root / name, learnable, 6 if learnable else 16, seed)
        w = weights[name]
        datasets.append(d.model_copy(update={"name": name, "weight": w, "frame_weight": w / d.frames}))
    mixture = Mixture(variant="D_A", ratio="7:3", weights=weights, datasets=datasets, remix=None, materialised=None)
    mixture.write(root / "mix" / MIXTURE_FILE)
    return root / "mix"


def _tiny(**train) -> RemixConfig:
    return RemixConfig.model_validate(
        {
            "data": {"image_size": SIZE},
            "policy": {"channels": [8, 16], "hidden": [64, 64], "instruction_dim": 8, "bins": 16},
            "train": {"reference_steps": 150, "proxy_steps": 150, "batch_size": 32, "save_every": 50, **train},
        }
    )


@pytest.fixture(scope="module")
def learned(synthetic, one_torch_thread):
    return run_remix(synthetic, _tiny(), synthetic.parent / "run", encoder=_fake_encoder)


def test_noise_goes_down_and_the_learnable_domain_up(learned):
    w, run = learned.mixture.weights, learned.mixture.remix
    assert isinstance(run, RemixRun) and run.initial_weights == pytest.approx({"D": 0.7, "D_A": 0.3})
    # From 0.7 / 0.3 (about 0.615 / 0.385 for this seed): the noise down, the learnable domain up. Not all the
    # way: once the proxy has caught up on the learnable domain, its excess falls below the noise's, whose clipped
    # per-sample excess (mean over its positive samples, as upstream) stays near 0.4, and the noise's weight
    # climbs back over the last half of the steps; the step average keeps the early, larger, move.
    assert w["D"] < 0.65 and w["D_A"] > 0.35, w
    assert sum(w.values()) == pytest.approx(1.0) and len(learned.trajectory) == 150
    assert run.weight_range["D"][0] < 0.5  # at its lowest, the noise had lost more than a quarter of its weight
    mean = np.mean([t["alpha"]["D_A"] for t in learned.trajectory])
    assert w["D_A"] == pytest.approx(mean)  # the result is the mean over the proxy's steps
    excess = np.mean([[t["excess"]["D"], t["excess"]["D_A"]] for t in learned.trajectory], 0)
    assert excess[1] > excess[0]  # the learnable domain's clipped excess loss is the larger
    loaded = Mixture.load(learned.mixture_dir / MIXTURE_FILE)
    assert loaded.weights == pytest.approx(w) and loaded.dataset("D_A").frame_weight * 6 * FRAMES == pytest.approx(
        w["D_A"]
    )


def test_interrupted_run_resumes_to_the_same_weights(synthetic, learned, one_torch_thread):
    out = synthetic.parent / "interrupted"

    def stop(phase, step):
        if phase == "proxy" and step == 70:  # after the checkpoint at 50: 51..70 are trained again
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_remix(synthetic, _tiny(), out, encoder=_fake_encoder, on_step=stop)
    assert (out / "reference.pt").is_file() and not (out / "mixture").exists()
    steps = []
    resumed = run_remix(synthetic, _tiny(), out, encoder=_fake_encoder, on_step=lambda p, s: steps.append((p, s)))
    assert steps[0] == ("proxy", 51) and len(steps) == 100  # the reference was not trained again
    assert resumed.mixture.weights == pytest.approx(learned.mixture.weights, abs=1e-6)
    with pytest.raises(Exception, match="other settings"):
        run_remix(synthetic, _tiny(seed=1), out, encoder=_fake_encoder)


# ------------------------------------------------------------------ the command, on a relabelled sample dataset


@pytest.fixture(scope="module")
def mixed(sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("remix-cli") / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out)})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    return build_mixture(cfg, open_source(cfg.dataset), list(read_labels(out / "labels.jsonl").values()), "D_A", "1:2")


def test_cli_remix_writes_a_mixture_hooks_accept(mixed, tmp_path, one_torch_thread):
    sets = ["data.image_size=32", "policy.channels=[8]", "train.reference_steps=20", "train.proxy_steps=20"]
    args = ["remix", "--mixture", str(mixed.path), "--output", str(tmp_path / "run")]
    args += [x for s in sets for x in ("--set", s)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    folder = tmp_path / "run" / "mixture"
    mixture = Mixture.load(folder / MIXTURE_FILE)
    assert isinstance(mixture.remix, RemixRun) and mixture.remix.proxy_steps == 20
    assert (
        mixture.materialised is not None and mixture.materialised.share_error <= mixture.materialised.share_error_bound
    )
    assert mixture.materialised.requested_share["D_A"] == pytest.approx(mixture.weights["D_A"])
    assert mixture.datasets == [
        d.model_copy(update={"weight": mixture.weights[d.name], "frame_weight": mixture.weights[d.name] / d.frames})
        for d in mixed.mixture.datasets
    ]
    lines = (tmp_path / "run" / "trajectory.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == list(range(1, 21))
    hooks = CliRunner().invoke(app, ["hooks", "lerobot", "--mixture", str(folder)])
    assert hooks.exit_code == 0, hooks.output
    again = CliRunner().invoke(app, args)  # a rerun continues from the finished checkpoints: the same weights
    assert again.exit_code == 0 and Mixture.load(folder / MIXTURE_FILE).weights == mixture.weights


@pytest.mark.parametrize(
    ("extra", "phrase"),
    [
        (["--set", "train.batch_size=0"], "field 'train.batch_size'"),
        (["--set", "policy.width=3"], "field 'policy.width'"),
        (["--mixture-missing"], "no mixture file"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(mixed, tmp_path, extra, phrase):
    mixture = tmp_path / "empty" if extra == ["--mixture-missing"] else mixed.path
    mixture.mkdir(exist_ok=True)
    args = ["remix", "--mixture", str(mixture), "--output", str(tmp_path / "run")]
    result = CliRunner().invoke(app, args + ([] if extra == ["--mixture-missing"] else extra))
    assert result.exit_code == 2 and phrase in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_remix_trains_on_the_d_episodes_the_run_selected(sample_dataset, tmp_path, one_torch_thread):
    """Re-Mix on a weights-only mixture of a run that relabelled some episodes: its D is those episodes' frames, and
    the mixture it writes records them as the initial one does."""
    out = tmp_path / "out"
    cfg = relabel_subset(sample_dataset, out, "episodes")
    records = list(read_labels(out / "labels.jsonl").values())
    mix = build_mixture(cfg, open_source(cfg.dataset), records, "D_H", "1:2", materialise=False)
    initial = Mixture.load(mix.mixture_file)
    data = load_mixture_data(initial, mix.mixture_file, DataSettings(image_size=8), _fake_encoder)
    source = LeRobotV3Dataset(sample_dataset)
    actions = np.concatenate([source.read_arrays(i)["action"] for i in SUBSET]).astype(np.float64)
    d = data.domains[0]
    assert (d.name, d.episodes, len(d.actions)) == ("D", len(SUBSET), len(actions))
    want = (actions - actions.mean(0)) / np.where(actions.std(0) > 1e-6, actions.std(0), 1.0)
    np.testing.assert_allclose(d.actions.numpy(), want, rtol=1e-5, atol=1e-5)
    result = run_remix(mix.path, _tiny(reference_steps=2, proxy_steps=2), tmp_path / "run", encoder=_fake_encoder)
    assert result.mixture.dataset("D").episode_indices == SUBSET == initial.dataset("D").episode_indices
