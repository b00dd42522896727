"""Training hooks: the `lerobot-train` command (lerobot 0.4.4) for a materialised mixture.

``tread hooks lerobot --mixture MIXDIR`` writes ``MIXDIR/train_<policy>.sh``. Every flag is a field
of lerobot 0.4.4's config dataclasses (checked by tests/hooks/test_norm_stats_hooks.py against the installed
package's source): ``TrainPipelineConfig`` (configs/train.py: ``steps``, ``batch_size``, ``output_dir``,
``job_name``, ``save_freq``, ``log_freq``, ``seed``), ``DatasetConfig`` (configs/default.py:
``repo_id``, ``root``), ``WandBConfig`` (``enable``), ``PreTrainedConfig`` (configs/policies.py:
``type`` is the draccus choice key, ``pretrained_path``, ``push_to_hub``, ``device``) and the policy's
own config (policies/pi0_fast/configuration_pi0_fast.py and the pi0 / smolvla ones: ``optimizer_lr``,
``scheduler_warmup_steps``, ``scheduler_decay_steps``, ``scheduler_decay_lr``, ``chunk_size``,
``n_action_steps``, ``dtype``, ``gradient_checkpointing``); the same test builds each policy's config
from the script's ``--policy.*`` flags with the installed lerobot, so its own checks run on them too.

The defaults (``TrainSettings`` in tread_local/hooks/settings.py, ``POLICIES`` below) follow the
paper's pi0-FAST fine-tune and openpi's recipe it mirrors: 30k steps, batch 32, AdamW at the policy's
own peak lr (2.5e-5 for pi0 and pi0-FAST, 1e-4 for SmolVLA) with 1000 warm-up steps and cosine
decay to 2.5e-6 over the run (lerobot's ``CosineDecayWithWarmupSchedulerConfig``, which the
policy's presets build from those fields while ``use_policy_training_preset`` is true, its default).
``scheduler_decay_steps`` is set to ``steps`` so the cosine ends with the run (lerobot would otherwise
rescale warm-up and decay itself when ``steps`` < ``scheduler_decay_steps``).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

from tread_local.atomic import write_atomic
from tread_local.export.mix import MIXTURE_FILE, Mixture
from tread_local.formats.features import NAMES, feature_for
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.hooks.render import render
from tread_local.hooks.settings import HookError, TrainSettings


@dataclass(frozen=True)
class PolicyHook:
    type: str  # lerobot's --policy.type (the config's register_subclass name)
    pretrained: str  # the hub id of the base weights that lerobot 0.4.4's implementation loads
    lr: float  # the policy config's own optimizer_lr: the peak lr where --lr is not given
    flags: tuple[tuple[str, str], ...] = ()  # more --policy.<field>=<value>, as upstream trains it


# pi0 and pi0-FAST (~3B parameters) in bfloat16 with gradient checkpointing, as lerobot's pi0 / pi0-FAST docs
# train them (in float32 with AdamW at batch 32 they do not fit one 80 GB GPU). pi0-FAST predicts and executes
# chunks of 10 actions, the action horizon of openpi's pi0_fast_libero (lerobot's default is 50); pi0 keeps 50,
# that of pi0_libero. SmolVLA keeps its own settings (lr 1e-4, chunks of 50, float32: it has no dtype field).
_BIG_MODEL = (("dtype", "bfloat16"), ("gradient_checkpointing", "true"))
POLICIES: dict[str, PolicyHook] = {
    # lerobot 0.4's pi0_fast (the openpi port) loads "lerobot/pi0fast-base"; "lerobot/pi0fast_base"
    # (underscore) holds the weights of the older, removed `pi0fast` implementation.
    "pi0_fast": PolicyHook(
        "pi0_fast", "lerobot/pi0fast-base", 2.5e-5, (("chunk_size", "10"), ("n_action_steps", "10"), *_BIG_MODEL)
    ),
    "pi0": PolicyHook("pi0", "lerobot/pi0_base", 2.5e-5, _BIG_MODEL),
    "smolvla": PolicyHook("smolvla", "lerobot/smolvla_base", 1e-4),
}


def check_mixture(mixdir: Path) -> Mixture:
    """mixture.json of a materialised mixture at `mixdir` (a LeRobot v3.0 dataset), else HookError."""
    path = mixdir / MIXTURE_FILE
    mixture = Mixture.load(path, HookError)
    if mixture.materialised is None or not (mixdir / "meta" / "info.json").is_file():
        raise HookError(
            f"{path}: field 'materialised': this mixture has no dataset (run `tread mix` without --no-materialise)"
        )
    return mixture


def lerobot_train_args(
    mixdir: Path,
    policy: str = "pi0_fast",
    settings: TrainSettings = TrainSettings(),
    output_dir: Path | None = None,
    pretrained_path: str | None = None,
) -> list[str]:
    """The `lerobot-train` arguments (without the program name) for the mixture at `mixdir`."""
    if policy not in POLICIES:
        raise HookError(f"policy {policy!r}: not one of {', '.join(POLICIES)}")
    hook = POLICIES[policy]
    mixdir = Path(mixdir).absolute()
    output_dir = (
        Path(output_dir).absolute() if output_dir is not None else mixdir.parent / "train" / f"{mixdir.name}_{policy}"
    )
    s = settings
    return [
        f"--dataset.repo_id=local/{mixdir.name}",  # any id: with --dataset.root lerobot reads the local folder
        f"--dataset.root={mixdir}",
        f"--policy.type={hook.type}",
        f"--policy.pretrained_path={pretrained_path or hook.pretrained}",
        "--policy.push_to_hub=false",
        f"--policy.device={s.device}",
        *(f"--policy.{name}={value}" for name, value in hook.flags),
        f"--policy.optimizer_lr={hook.lr if s.lr is None else s.lr:g}",
        f"--policy.scheduler_warmup_steps={s.warmup_steps}",
        f"--policy.scheduler_decay_steps={s.steps}",
        f"--policy.scheduler_decay_lr={s.decay_lr:g}",
        f"--steps={s.steps}",
        f"--batch_size={s.batch_size}",
        f"--save_freq={min(s.save_freq, s.steps)}",
        f"--log_freq={s.log_freq}",
        f"--seed={s.seed}",
        f"--output_dir={output_dir}",
        f"--job_name={mixdir.name}_{policy}",
        "--wandb.enable=false",
    ]


def train_script(mixdir: Path, args: list[str], policy: str) -> str:
    """The text of train_<policy>.sh (templates/lerobot_train.sh.j2): `lerobot-train`, one quoted argument a line."""
    return render(
        "lerobot_train.sh.j2", mixdir=Path(mixdir).absolute(), policy=policy, hook=POLICIES[policy], args=args
    )


def write_train_script(
    mixdir: str | Path,
    policy: str = "pi0_fast",
    settings: TrainSettings = TrainSettings(),
    output_dir: Path | None = None,
    pretrained_path: str | None = None,
) -> tuple[Path, list[str]]:
    """Write `<mixdir>/train_<policy>.sh` (executable, atomically); returns its path and the arguments."""
    mixdir = Path(mixdir)
    check_mixture(mixdir)
    numeric = LeRobotV3Dataset(mixdir).numeric_keys
    renamed = {
        NAMES[role][0]: found for role in NAMES if (found := feature_for(role, numeric)) not in (None, NAMES[role][0])
    }
    if renamed:
        raise HookError(
            f"{mixdir / 'meta/info.json'}: field 'features': lerobot's policies read "
            + ", ".join(f"{want!r} where this mixture has {found!r}" for want, found in renamed.items())
            + " (openpi's LIBERO names): train it with `tread hooks openpi`"
        )
    args = lerobot_train_args(mixdir, policy, settings, output_dir, pretrained_path)
    path = mixdir / f"train_{policy}.sh"
    write_atomic(path, train_script(mixdir, args, policy))
    path.chmod(0o755)
    return path, args


def script_args(text: str) -> list[str]:
    """The lerobot-train arguments of a script written by `train_script` (for checks)."""
    body = text.split("lerobot-train \\\n", 1)[1].replace("\\\n", " ")
    args = shlex.split(body)
    return [a for a in args if a != "$@"]
