"""Training hooks: the `lerobot-train` command (lerobot 0.4.4 and 0.6.1) for a materialised mixture, and the
`lerobot-eval` commands (lerobot 0.6.1) that evaluate what it trains on LIBERO.

``tread hooks lerobot --mixture MIXDIR`` writes ``MIXDIR/train_<policy>.sh`` and ``MIXDIR/eval_<policy>.sh``.
Every flag is a field of lerobot 0.4.4's and 0.6.1's config dataclasses: tests/hooks/test_norm_stats_hooks.py checks
them against the installed 0.4.4 package's source and parses every command with lerobot 0.6.1's own parser in a side
process (tests/lerobot_scripts/lerobot_v61_commands.py). ``TrainPipelineConfig`` (configs/train.py: ``steps``,
``batch_size``, ``output_dir``, ``job_name``, ``save_freq``, ``log_freq``, ``seed``), ``DatasetConfig``
(configs/default.py: ``repo_id``, ``root``), ``WandBConfig`` (``enable``), ``PreTrainedConfig`` (configs/policies.py:
``type`` is the draccus choice key, ``pretrained_path``, ``push_to_hub``, ``device``) and the policy's own config
(policies/pi0_fast/configuration_pi0_fast.py and the pi0 / smolvla / pi05 ones: ``optimizer_lr``,
``scheduler_warmup_steps``, ``scheduler_decay_steps``, ``scheduler_decay_lr``, ``chunk_size``, ``n_action_steps``,
``dtype``, ``gradient_checkpointing``, pi05's ``empty_cameras``); the same tests build each policy's config from the
script's flags with both lerobot releases, so their own checks run on them too.

The defaults (``TrainSettings`` in tread_local/hooks/settings.py, ``POLICIES`` below) follow the
paper's pi0-FAST fine-tune and openpi's recipe it mirrors: 30k steps, batch 32, AdamW at the policy's
own peak lr (2.5e-5 for pi0 and pi0-FAST, 1e-4 for SmolVLA) with 1000 warm-up steps and cosine
decay to 2.5e-6 over the run (lerobot's ``CosineDecayWithWarmupSchedulerConfig``, which the
policy's presets build from those fields while ``use_policy_training_preset`` is true, its default).
``scheduler_decay_steps`` is set to ``steps`` so the cosine ends with the run (lerobot would otherwise
rescale warm-up and decay itself when ``steps`` < ``scheduler_decay_steps``).

The evaluation commands are lerobot 0.6.1's ``lerobot-eval`` (configs/eval.py ``EvalPipelineConfig``; envs/configs.py
``LiberoEnv`` and ``LiberoPlusEnv``) on the run's last checkpoint (``<output_dir>/checkpoints/last/pretrained_model``,
whose config.json carries the trained settings), with ``--rename_map`` from LIBERO's camera keys (``image``: agentview,
``image2``: wrist) to the mixture's cameras where they differ.
"""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

from tread_local.atomic import write_atomic
from tread_local.export.mix import MIXTURE_FILE, Mixture
from tread_local.formats.features import NAMES, feature_for
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.formats.lerobot_v3.layout import STATS_PATH
from tread_local.hooks.render import render
from tread_local.hooks.settings import HookError, TrainSettings
from tread_local.sources.libero_hdf5 import WRIST_CAMERA as LIBERO_WRIST_CAMERA


@dataclass(frozen=True)
class PolicyHook:
    type: str  # lerobot's --policy.type (the config's register_subclass name)
    pretrained: str  # the hub id of the base weights that lerobot 0.4.4's implementation loads
    lr: float  # the policy config's own optimizer_lr: the peak lr where --lr is not given
    flags: tuple[tuple[str, str], ...] = ()  # more --policy.<field>=<value>, as upstream trains it
    # the camera slots the base model was trained with: the mixture's missing ones become --policy.empty_cameras
    # (0: the policy takes the cameras as they are)
    camera_slots: int = 0
    # the stats its normalisation reads from meta/stats.json for observation.state and action (lerobot's
    # NormalizationMode: MEAN_STD reads mean/std, QUANTILES q01/q99); the hook refuses a mixture without them
    stats: tuple[str, ...] = ("mean", "std")


# pi0 and pi0-FAST (~3B parameters) in bfloat16 with gradient checkpointing, as lerobot's pi0 / pi0-FAST docs
# train them (in float32 with AdamW at batch 32 they do not fit one 80 GB GPU). pi0-FAST predicts and executes
# chunks of 10 actions, the action horizon of openpi's pi0_fast_libero (lerobot's default is 50); pi0 keeps 50,
# that of pi0_libero. SmolVLA keeps its own settings (lr 1e-4, chunks of 50, float32: it has no dtype field).
# pi0.5 as lerobot's LIBERO recipe (docs/source/pi05.mdx) trains it: chunks of 50, 10 of them executed, bfloat16,
# gradient checkpointing, and its three image slots (openpi's base, left and right wrist) filled with empty cameras;
# it keeps pi0.5's own QUANTILES normalisation (openpi's pi05_libero's too), whose q01/q99 every dataset
# tread-local writes carries, exact (formats/stats.py). The recipe's MEAN_STD mapping can follow the script.
_BIG_MODEL = (("dtype", "bfloat16"), ("gradient_checkpointing", "true"))
POLICIES: dict[str, PolicyHook] = {
    # lerobot 0.4's pi0_fast (the openpi port) loads "lerobot/pi0fast-base"; "lerobot/pi0fast_base"
    # (underscore) holds the weights of the older, removed `pi0fast` implementation.
    "pi0_fast": PolicyHook(
        "pi0_fast", "lerobot/pi0fast-base", 2.5e-5, (("chunk_size", "10"), ("n_action_steps", "10"), *_BIG_MODEL)
    ),
    "pi0": PolicyHook("pi0", "lerobot/pi0_base", 2.5e-5, _BIG_MODEL),
    "smolvla": PolicyHook("smolvla", "lerobot/smolvla_base", 1e-4),
    "pi05": PolicyHook("pi05", "lerobot/pi05_base", 2.5e-5, (("n_action_steps", "10"), *_BIG_MODEL), 3, ("q01", "q99")),
}

# lerobot 0.6.1's LIBERO environment (envs/configs.py LiberoEnv.features_map): its observation keys
LIBERO_CAMERAS = {"image": "observation.images.image", "wrist_image": "observation.images.image2"}
LIBERO_SUITES = (
    "libero_spatial,libero_object,libero_goal,libero_10"  # the four standard suites (docs/source/libero.mdx)
)
# name -> (what it measures, --env.type, --env.task); the paper's long-horizon (LIBERO-10) and language
# generalisation (LIBERO-plus: its language dimension rewrites each instruction with an LLM) checks included
EVALUATIONS: dict[str, tuple[str, str, str]] = {
    "libero": ("the four standard LIBERO suites", "libero", LIBERO_SUITES),
    "libero_10": ("long horizon: LIBERO-10 (LIBERO-Long) alone", "libero", "libero_10"),
    "libero_plus": (
        "language generalisation: LIBERO-plus's perturbed tasks (select its language variants with --env.task_ids)",
        "libero_plus",
        LIBERO_SUITES,
    ),
}
CHECKPOINT = Path("checkpoints/last/pretrained_model")  # lerobot-train's link to the last saved checkpoint
EVAL_EPISODES = 10  # per task, the published LIBERO protocol (docs/source/libero.mdx)


def check_mixture(mixdir: Path) -> Mixture:
    """mixture.json of a materialised mixture at `mixdir` (a LeRobot v3.0 dataset), else HookError."""
    path = mixdir / MIXTURE_FILE
    mixture = Mixture.load(path, HookError)
    if mixture.materialised is None or not (mixdir / "meta" / "info.json").is_file():
        raise HookError(
            f"{path}: field 'materialised': this mixture has no dataset (run `tread mix` without --no-materialise)"
        )
    return mixture


def _policy(policy: str) -> PolicyHook:
    if policy not in POLICIES:
        raise HookError(f"policy {policy!r}: not one of {', '.join(POLICIES)}")
    return POLICIES[policy]


def run_dir(mixdir: Path, policy: str, output_dir: Path | None = None) -> Path:
    """lerobot-train's --output_dir: `output_dir`, else <mixdir>/../train/<mixture>_<policy>."""
    mixdir = Path(mixdir).absolute()
    return (
        Path(output_dir).absolute() if output_dir is not None else mixdir.parent / "train" / f"{mixdir.name}_{policy}"
    )


def lerobot_train_args(
    mixdir: Path,
    policy: str = "pi0_fast",
    settings: TrainSettings = TrainSettings(),
    output_dir: Path | None = None,
    pretrained_path: str | None = None,
) -> list[str]:
    """The `lerobot-train` arguments (without the program name) for the mixture at `mixdir`."""
    hook = _policy(policy)
    mixdir = Path(mixdir).absolute()
    output_dir = run_dir(mixdir, policy, output_dir)
    s = settings
    cameras = len(LeRobotV3Dataset(mixdir).video_keys) if hook.camera_slots else 0
    empty = [("empty_cameras", str(hook.camera_slots - cameras))] if cameras < hook.camera_slots else []
    return [
        f"--dataset.repo_id=local/{mixdir.name}",  # any id: with --dataset.root lerobot reads the local folder
        f"--dataset.root={mixdir}",
        f"--policy.type={hook.type}",
        f"--policy.pretrained_path={pretrained_path or hook.pretrained}",
        "--policy.push_to_hub=false",
        f"--policy.device={s.device}",
        *(f"--policy.{name}={value}" for name, value in (*hook.flags, *empty)),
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
    check_stats(mixdir, policy)
    args = lerobot_train_args(mixdir, policy, settings, output_dir, pretrained_path)
    path = mixdir / f"train_{policy}.sh"
    write_atomic(path, train_script(mixdir, args, policy))
    path.chmod(0o755)
    return path, args


def check_stats(mixdir: Path, policy: str) -> None:
    """HookError unless meta/stats.json holds the stats the policy's normalisation reads for state and action."""
    hook, path = _policy(policy), Path(mixdir) / STATS_PATH
    try:
        stats = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise HookError(f"{path}: {e} ({policy} normalises with the dataset's stats)") from None
    numeric = LeRobotV3Dataset(mixdir).numeric_keys
    for role in ("state", "action"):
        feature = feature_for(role, numeric)
        missing = [name for name in hook.stats if name not in stats.get(feature, {})]
        if missing:
            raise HookError(
                f"{path}: field {feature!r}: no {', '.join(missing)} ({policy} normalises state and action with "
                f"{'/'.join(hook.stats)}): run `tread stats {mixdir}` or rebuild the mixture with `tread mix`"
            )


def lerobot_eval_args(
    mixdir: Path,
    policy: str,
    evaluation: str,
    settings: TrainSettings = TrainSettings(),
    output_dir: Path | None = None,
) -> list[str]:
    """The `lerobot-eval` arguments (lerobot 0.6.1) of `evaluation` (EVALUATIONS) for the run that
    `lerobot_train_args` trains: its last checkpoint, LIBERO's camera keys renamed to the mixture's."""
    _policy(policy)
    if evaluation not in EVALUATIONS:
        raise HookError(f"evaluation {evaluation!r}: not one of {', '.join(EVALUATIONS)}")
    _, env, tasks = EVALUATIONS[evaluation]
    mixdir, run = Path(mixdir).absolute(), run_dir(mixdir, policy, output_dir)
    rename = {LIBERO_CAMERAS[k]: ours for k, ours in libero_cameras(mixdir).items() if LIBERO_CAMERAS[k] != ours}
    return [
        f"--policy.path={run / CHECKPOINT}",
        f"--policy.device={settings.device}",
        f"--env.type={env}",
        f"--env.task={tasks}",
        "--env.max_parallel_tasks=1",
        "--eval.batch_size=1",
        f"--eval.n_episodes={EVAL_EPISODES}",
        *([f"--rename_map={json.dumps(rename)}"] if rename else []),
        f"--seed={settings.seed}",
        f"--output_dir={run / 'eval' / evaluation}",
        f"--job_name={mixdir.name}_{policy}_{evaluation}",
    ]


def pick_cameras(
    dataset: LeRobotV3Dataset, image_key: str | None = None, wrist_key: str | None = None
) -> dict[str, str]:
    """{"image": the main camera, "wrist_image": the wrist camera} of `dataset` (openpi's LIBERO inputs and LIBERO's
    own cameras): the given keys, else the camera named *wrist* (or LIBERO HDF5's) and the other one; else HookError."""
    where = f"{dataset.root / 'meta/info.json'}: field 'features'"
    cams = list(dataset.video_keys)
    for given, flag in ((image_key, "--image-key"), (wrist_key, "--wrist-key")):
        if given is not None and given not in cams:
            raise HookError(
                f"{where}: {flag} {given!r} is not a video feature (video features: {', '.join(cams) or 'none'})"
            )
    wrist = wrist_key or next((c for c in cams if ("wrist" in c or c == LIBERO_WRIST_CAMERA) and c != image_key), None)
    image = image_key or next((c for c in cams if c != wrist), None)
    if image is None or wrist is None:
        raise HookError(
            f"{where}: need a main and a wrist camera for openpi's LIBERO inputs (video features: "
            f"{', '.join(cams) or 'none'}); name them with --image-key and --wrist-key (they may be the same)"
        )
    return {"image": image, "wrist_image": wrist}


def libero_cameras(mixdir: Path) -> dict[str, str]:
    """{"image": main camera, "wrist_image": wrist camera} of the mixture, as `tread hooks openpi` picks them;
    a camera that cannot be told apart keeps LIBERO's own key (nothing renamed)."""
    try:
        return pick_cameras(LeRobotV3Dataset(mixdir))
    except HookError:
        return dict(LIBERO_CAMERAS)


def eval_script(
    mixdir: Path, policy: str, settings: TrainSettings = TrainSettings(), output_dir: Path | None = None
) -> str:
    """The text of eval_<policy>.sh (templates/lerobot_eval.sh.j2): one `lerobot-eval` command per evaluation."""
    commands = {
        name: (what, lerobot_eval_args(mixdir, policy, name, settings, output_dir))
        for name, (what, _, _) in EVALUATIONS.items()
    }
    return render(
        "lerobot_eval.sh.j2",
        mixdir=Path(mixdir).absolute(),
        policy=policy,
        commands=commands,
        checkpoint=run_dir(mixdir, policy, output_dir) / CHECKPOINT,
    )


def write_eval_script(
    mixdir: str | Path,
    policy: str = "pi0_fast",
    settings: TrainSettings = TrainSettings(),
    output_dir: Path | None = None,
) -> Path:
    """Write `<mixdir>/eval_<policy>.sh` (executable, atomically) beside the training script; returns its path."""
    mixdir = Path(mixdir)
    check_mixture(mixdir)
    path = mixdir / f"eval_{policy}.sh"
    write_atomic(path, eval_script(mixdir, policy, settings, output_dir))
    path.chmod(0o755)
    return path


def eval_commands(text: str) -> dict[str, list[str]]:
    """{evaluation: lerobot-eval arguments} of a script written by `eval_script` (for checks)."""
    commands: dict[str, list[str]] = {}
    name = None
    for line in text.splitlines():
        if m := re.fullmatch(r"  (\w+)\)  #.*", line):
            name = m[1]
        elif name and line.strip() == "lerobot-eval \\":
            commands[name] = []
        elif name in commands and line.strip() != '"$@"':
            commands[name] += shlex.split(line.removesuffix("\\"))
        elif name in commands:
            name = None
    return commands


def script_args(text: str) -> list[str]:
    """The lerobot-train arguments of a script written by `train_script` (for checks)."""
    body = text.split("lerobot-train \\\n", 1)[1].replace("\\\n", " ")
    args = shlex.split(body)
    return [a for a in args if a != "$@"]
