"""The openpi route for a materialised mixture: a LeRobot v2.1 copy, norm stats and a TrainConfig.

openpi pins a LeRobot v2.1 reader (lerobot 0cf8648 in its pyproject.toml) and loads one dataset by
repo id from ``$HF_LEROBOT_HOME/<repo_id>`` (``training/data_loader.py``, ``create_torch_dataset``:
``LeRobotDatasetMetadata(repo_id)`` then ``LeRobotDataset(repo_id, delta_timestamps={key: [t / fps for t in
range(action_horizon)] for key in action_sequence_keys})``). ``tread hooks openpi --mixture MIXDIR``
writes, under ``MIXDIR/openpi/``::

    <repo_id>/                                   the mixture as LeRobot v2.1 (formats/lerobot_v21.py);
                                                 so HF_LEROBOT_HOME=MIXDIR/openpi
    assets/<config>/<repo_id>/norm_stats.json    openpi's norm stats (hooks/norm_stats.py), where the
                                                 config's assets_base_dir points: openpi loads them from
                                                 <assets_base_dir>/<config name>/<asset_id = repo_id>
    <config>.py                                  a block to append to openpi's training/config.py
    <config>.txt                                 the instructions printed by the command

The mixture's repetitions are kept, so uniform sampling over the v2.1 copy's frames gives the
mixture's ratio, as with the v3.0 mixture.

The config block. Every name it uses without defining is one that openpi's
``src/openpi/training/config.py`` has at module level (``OPENPI_NAMES`` says where each comes from);
the fields set are, by class (checked by hand against openpi's source; tests/hooks/test_openpi_v21.py
checks that the block compiles, uses only those names, and holds the values below):

* ``TrainConfig`` (training/config.py): ``name``, ``model``, ``data``, ``weight_loader``,
  ``lr_schedule``, ``batch_size``, ``num_train_steps``, ``assets_base_dir``, ``wandb_enabled`` (False:
  openpi's default, True, stops the run at start where nobody ran `wandb login`).
* ``DataConfig`` (training/config.py): ``prompt_from_task`` (adds ``PromptFromLeRobotTask``: prompt =
  ``meta.tasks[task_index]``), ``action_sequence_keys`` (openpi's default ``("actions",)`` is LIBERO's
  column name; ours is ``action``).
* ``DataConfigFactory`` (training/config.py): ``repo_id``, ``base_config``, ``create_base_config``,
  ``create``. ``TreadLiberoDataConfig`` is openpi's ``LeRobotLiberoDataConfig`` with the repack mapping
  built from this dataset's feature names (``_transforms.RepackTransform``: new key -> flattened old
  key, "/"-separated, so dotted LeRobot names are fine), the same ``libero_policy.LiberoInputs(
  model_type=...)`` / ``LiberoOutputs()`` and ``ModelTransformFactory()(model_config)``, and no
  ``extra_delta_transform`` (the norm stats here are of the stored actions).
* ``pi0_fast.Pi0FASTConfig(action_dim, action_horizon, max_token_len)`` (models/pi0_fast.py), as
  openpi's ``pi0_fast_libero`` (action_dim = the dataset's action size, 10, 180); ``pi0_config.Pi0Config()``
  (models/pi0_config.py) for pi0, as ``pi0_libero``.
* ``weight_loaders.CheckpointWeightLoader(params_path)`` (training/weight_loaders.py) with openpi's
  base checkpoints; ``_optimizer.CosineDecaySchedule(warmup_steps, peak_lr, decay_steps, decay_lr)``
  (training/optimizer.py): the paper's 30k steps, batch 32, peak lr 2.5e-5 (openpi's default, where
  ``--lr`` is not given), 1000 warm-up steps and cosine decay to 2.5e-6 over the run.

Cameras: openpi's LIBERO inputs take a main and a wrist image. Without ``--image-key`` / ``--wrist-key``
the wrist camera is the one whose feature name says "wrist" (lerobot's LIBERO copies, tread-local's
sample data) or the wrist camera tread-local's own LIBERO HDF5 converter writes
(``observation.images.image2``, lerobot/libero's name for eye_in_hand_rgb); the main one is the other.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from tread_local.atomic import write_atomic
from tread_local.formats.features import NAMES, either
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.formats.lerobot_v21 import ENCODINGS, V21Report, write_v21
from tread_local.formats.openpi_norm import NORM_STATS_FILE, OPENPI_ROLES, openpi_features
from tread_local.hooks.lerobot import check_mixture, pick_cameras
from tread_local.hooks.norm_stats import compute_norm_stats, serialize
from tread_local.hooks.render import render
from tread_local.hooks.settings import HookError, TrainSettings

OPENPI_PEAK_LR = 2.5e-5  # _optimizer.CosineDecaySchedule's default peak_lr, as pi0_libero and pi0_fast_libero train
OPENPI_DIR = "openpi"  # under the mixture folder; HF_LEROBOT_HOME points here
# openpi key -> the feature it reads, by LeRobot's names (a dataset may use openpi's own: formats/features.py)
LEROBOT_FEATURES: dict[str, str] = {key: NAMES[role][0] for key, role in OPENPI_ROLES.items()}

# Names the config block uses without defining them -> where openpi's training/config.py gets them.
OPENPI_NAMES: dict[str, str] = {
    "dataclasses": "stdlib; `import dataclasses` in training/config.py",
    "pathlib": "stdlib; `import pathlib` in training/config.py",
    "override": "`from typing_extensions import override` in training/config.py",
    "_model": "`import openpi.models.model as _model` (models/model.py: BaseModelConfig.model_type)",
    "_transforms": "`import openpi.transforms as _transforms` (transforms.py: Group, RepackTransform)",
    "libero_policy": "`import openpi.policies.libero_policy as libero_policy` (LiberoInputs, LiberoOutputs)",
    "pi0_fast": "`import openpi.models.pi0_fast as pi0_fast` (models/pi0_fast.py: Pi0FASTConfig)",
    "pi0_config": "`import openpi.models.pi0_config as pi0_config` (models/pi0_config.py: Pi0Config)",
    "weight_loaders": "`import openpi.training.weight_loaders as weight_loaders` (CheckpointWeightLoader)",
    "_optimizer": "`import openpi.training.optimizer as _optimizer` (optimizer.py: CosineDecaySchedule)",
    "DataConfig": "class in training/config.py",
    "DataConfigFactory": "class in training/config.py",
    "ModelTransformFactory": "class in training/config.py",
    "TrainConfig": "class in training/config.py",
    "_CONFIGS": "the list of named configs in training/config.py",
    "_CONFIGS_DICT": "name -> config, built from _CONFIGS in training/config.py; get_config and cli read it",
}


@dataclass(frozen=True)
class OpenpiPolicy:
    model: str  # the model config expression; {action_dim} is filled in
    weights: str  # openpi's base checkpoint (params_path of CheckpointWeightLoader)
    action_horizon: int
    max_token_len: int


POLICIES: dict[str, OpenpiPolicy] = {
    # pi0_fast_libero in openpi's training/config.py
    "pi0_fast": OpenpiPolicy(
        "pi0_fast.Pi0FASTConfig(action_dim={action_dim}, action_horizon=10, max_token_len=180)",
        "gs://openpi-assets/checkpoints/pi0_fast_base/params",
        10,
        180,
    ),
    # pi0_libero: Pi0Config's defaults (action_dim 32: openpi pads actions to it; horizon 50; 48 tokens)
    "pi0": OpenpiPolicy("pi0_config.Pi0Config()", "gs://openpi-assets/checkpoints/pi0_base/params", 50, 48),
}


@dataclass(frozen=True)
class OpenpiExport:
    config_name: str
    repo_id: str
    home: Path  # HF_LEROBOT_HOME: the dataset is home / repo_id
    dataset: V21Report
    norm_stats: Path
    config_file: Path
    instructions_file: Path
    instructions: str
    cameras: dict[str, str]  # openpi key (image, wrist_image) -> dataset feature

    def __rich__(self) -> str:
        """What `tread hooks openpi` prints to stderr (the instructions go to stdout as they are)."""
        d = self.dataset
        return (
            f"written: {d.root} ({d.episodes} episodes, {d.frames} frames, {d.videos_encoded} videos encoded, "
            f"{d.videos_linked} hard-linked, {d.bytes} bytes, {d.seconds:.1f} s), {self.norm_stats}, {self.config_file}"
        )


def config_block(
    name: str,
    repo_id: str,
    policy: str,
    action_dim: int,
    cameras: dict[str, str],
    assets_base_dir: Path,
    settings: TrainSettings | None = None,
    mixdir: Path | None = None,
    instructions: str = "",
    features: Mapping[str, str] = LEROBOT_FEATURES,
) -> str:
    """Python source to append to openpi's src/openpi/training/config.py (see the module doc)."""
    p, s = POLICIES[policy], settings or TrainSettings()
    text = render(
        "openpi_config.py.j2",
        name=name,
        repo_id=repo_id,
        mixdir=mixdir,
        instructions=instructions,
        model=p.model.format(action_dim=action_dim),
        weights=p.weights,
        cameras=cameras,
        state_key=features["state"],
        action_key=features["actions"],
        s=s,
        peak_lr=OPENPI_PEAK_LR if s.lr is None else s.lr,
        assets_base_dir=str(assets_base_dir),
    )
    compile(text, f"<openpi config block {name}>", "exec")  # a syntax error here is a bug of this writer
    return text


_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def export_openpi(
    mixdir: str | Path,
    policy: str = "pi0_fast",
    *,
    repo_id: str | None = None,
    config_name: str | None = None,
    video: str = "h264",
    image_key: str | None = None,
    wrist_key: str | None = None,
    settings: TrainSettings | None = None,
) -> OpenpiExport:
    """Write MIXDIR/openpi/ (see the module doc). Everything is checked before anything is written;
    the dataset, the stats and the config block are each written atomically."""
    mixdir = Path(mixdir).absolute()
    settings = settings or TrainSettings()
    if policy not in POLICIES:
        raise HookError(f"policy {policy!r}: not one of {', '.join(POLICIES)}")
    if video not in ENCODINGS:
        raise HookError(f"--video {video!r}: not one of {', '.join(ENCODINGS)}")
    check_mixture(mixdir)
    repo_id = repo_id or f"tread/{mixdir.name}"
    parts = repo_id.split("/")
    if len(parts) != 2 or not all(_NAME_RE.match(x) and x not in (".", "..") for x in parts):
        raise HookError(f"--repo-id {repo_id!r}: need <namespace>/<name> of letters, digits, '_', '-', '.'")
    name = config_name or f"{policy}_{mixdir.name}"
    if not _NAME_RE.match(name):
        raise HookError(f"--config-name {name!r}: use letters, digits, '_', '-', '.'")
    dataset = LeRobotV3Dataset(mixdir)
    cameras = pick_cameras(dataset, image_key, wrist_key)
    written = mixdir / NORM_STATS_FILE  # what `tread mix` wrote with the mixture; computed again only if absent
    stats = (
        written.read_text() if written.is_file() else serialize(compute_norm_stats(mixdir))
    )  # DatasetError: state / action missing or not finite
    features = openpi_features(dataset.numeric_keys)
    if features is None:
        raise HookError(
            f"{dataset.root / 'meta/info.json'}: field 'features': openpi trains on the state and the action, "
            f"{either('state')} and {either('action')} (numeric features: {', '.join(dataset.numeric_keys) or 'none'})"
        )
    action_dim = int(dataset.features[features["actions"]]["shape"][0])

    home = mixdir / OPENPI_DIR
    assets = home / "assets"
    report = write_v21(mixdir, home / repo_id, video=video)
    norm_path = assets / name / repo_id / "norm_stats.json"
    write_atomic(norm_path, stats)
    config_file = home / f"{name}.py"
    text = instructions(name, repo_id, home, norm_path, config_file, report)
    write_atomic(
        config_file, config_block(name, repo_id, policy, action_dim, cameras, assets, settings, mixdir, text, features)
    )
    instructions_file = home / f"{name}.txt"
    write_atomic(instructions_file, text)
    return OpenpiExport(name, repo_id, home, report, norm_path, config_file, instructions_file, text, cameras)


def instructions(name: str, repo_id: str, home: Path, norm_path: Path, config_file: Path, report: V21Report) -> str:
    """The instructions `tread hooks openpi` prints and writes to <config>.txt
    (templates/openpi_instructions.txt.j2)."""
    return render(
        "openpi_instructions.txt.j2",
        name=name,
        repo_id=repo_id,
        home=home,
        norm_path=norm_path,
        config_file=config_file,
        report=report,
    )
