"""Parse `lerobot-train` and `lerobot-eval` command lines with lerobot 0.6.1 itself, as those programs parse them, and
print what lerobot makes of each as one JSON line; run in a subprocess by tests/hooks/test_norm_stats_hooks.py with
lerobot 0.6.1 first on the path (one process for every command: lerobot's start-up takes seconds):

    PYTHONPATH=.venv/lerobot-v61 python lerobot_v61_commands.py JOBS.json

JOBS.json: a list of {"program": "lerobot-train" | "lerobot-eval", "args": [...]}. Each command goes through
`lerobot.configs.parser.wrap` (draccus, the `.path` handling, the config classes' __post_init__ checks) with the
command line in `sys.argv`, as `lerobot-train` / `lerobot-eval` run it. A training command is then validated
(`TrainPipelineConfig.validate`: optimizer and scheduler presets, output folder), its policy given the dataset's
features as `make_policy` gives them (`validate_features` adds pi0.5's empty cameras), and the dataset's first 64
frames of state and action normalised by the policy's own `NormalizerProcessorStep` with the dataset's
meta/stats.json, as its pre-processor does (pi0.5's QUANTILES reads q01/q99 there). Its policy config is then saved
where lerobot-train leaves the last checkpoint (`<output_dir>/checkpoints/last/pretrained_model/config.json`), so an
evaluation command after it loads that checkpoint's config through `--policy.path` as lerobot-eval would.
A command lerobot refuses prints {"error": <its message>}. The first line is {"version": lerobot's version}.
"""

import contextlib
import dataclasses
import io
import json
import logging
import sys
from pathlib import Path

logging.disable(logging.WARNING)  # "Device 'cuda' is not available" and the like: the checks do not use a device


def _scalars(obj) -> dict:
    fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    return {k: v for k, v in fields.items() if isinstance(v, int | float | str | Path | type(None))}


def _train(cfg) -> dict:
    import torch
    from lerobot.configs import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor.converters import create_transition
    from lerobot.processor.factory import make_default_policy_processor_steps
    from lerobot.utils.feature_utils import dataset_to_policy_features

    cfg.validate()
    policy = cfg.policy
    ds = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, video_backend="torchcodec")
    features = dataset_to_policy_features(ds.meta.features)  # as policies/factory.py make_policy sets them
    policy.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    policy.input_features = {k: ft for k, ft in features.items() if k not in policy.output_features}
    policy.validate_features()
    normalize = make_default_policy_processor_steps(policy, ds.meta.stats).normalize
    rows = ds.hf_dataset.select(range(min(64, len(ds.hf_dataset))))
    state = torch.stack([torch.as_tensor(x) for x in rows["observation.state"]])
    action = torch.stack([torch.as_tensor(x) for x in rows["action"]])
    out = normalize(create_transition(observation={"observation.state": state}, action=action))
    checkpoint = Path(cfg.output_dir) / "checkpoints" / "last" / "pretrained_model"
    checkpoint.mkdir(parents=True, exist_ok=True)
    policy._save_pretrained(checkpoint)
    return {
        "policy": {"type": policy.type, **_scalars(policy)},
        "normalization_mapping": {str(k): str(v.value) for k, v in policy.normalization_mapping.items()},
        "input_features": sorted(policy.input_features),
        "image_features": sorted(policy.image_features),
        "optimizer_lr": cfg.optimizer.lr,
        "scheduler": _scalars(cfg.scheduler),
        "train": {k: v for k, v in _scalars(cfg).items() if k in ("steps", "batch_size", "save_freq", "seed")},
        "raw": {"state": state.tolist(), "action": action.tolist()},
        "normalized": {
            "state": out[TransitionKey.OBSERVATION]["observation.state"].tolist(),
            "action": out[TransitionKey.ACTION].tolist(),
        },
        "checkpoint": str(checkpoint),
    }


def _eval(cfg) -> dict:
    from lerobot.envs.utils import env_to_policy_features

    env_features = env_to_policy_features(cfg.env)  # the observation keys the environment gives the policy
    return {
        "env": {"type": cfg.env.type, **_scalars(cfg.env)},
        "env_cameras": sorted(k for k, ft in env_features.items() if ft.type.value == "VISUAL"),
        "eval": _scalars(cfg.eval),
        "rename_map": cfg.rename_map,
        "policy": {"type": cfg.policy.type, **_scalars(cfg.policy)},
        "pretrained_path": str(cfg.policy.pretrained_path),
        "image_features": sorted(cfg.policy.image_features),
        "output_dir": str(cfg.output_dir),
    }


def main(jobs: list[dict]) -> None:
    import lerobot
    import lerobot.policies  # registers every policy config, as the programs' imports do
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.train import TrainPipelineConfig

    def train(cfg: TrainPipelineConfig):
        return cfg

    def evaluate(cfg: EvalPipelineConfig):
        return cfg

    print(json.dumps({"version": lerobot.__version__}), flush=True)
    programs = {"lerobot-train": (parser.wrap()(train), _train), "lerobot-eval": (parser.wrap()(evaluate), _eval)}
    for job in jobs:
        parse, describe = programs[job["program"]]
        sys.argv = [job["program"], *job["args"]]
        said = io.StringIO()  # parser.wrap prints a refused value's message to stderr before it exits
        try:
            with contextlib.redirect_stderr(said):
                cfg = parse()
            result = describe(cfg)
        except (Exception, SystemExit) as e:  # draccus exits on an unknown flag
            cause = e.__cause__ or e.__context__
            result = {"error": f"{type(e).__name__}: {e}" + (f" ({cause})" if cause else "") + said.getvalue()}
        print(json.dumps(result, default=str), flush=True)


if __name__ == "__main__":
    main(json.loads(Path(sys.argv[1]).read_text()))
