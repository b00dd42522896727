"""The run configuration: one YAML file validated by pydantic, plus command-line overrides."""

from __future__ import annotations

import re
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tread_local.backends.options import BackendName
from tread_local.cards import TINY_CARD
from tread_local.errors import ConfigError, validation_lines
from tread_local.kinematics.signals import StateLayout
from tread_local.paths import PROMPTS_DIR

SettingsT = TypeVar("SettingsT", bound=BaseModel)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModelSection(_Section):
    card: str = TINY_CARD  # a name in model_cards/ or a path to a card YAML
    weights: str | None = None  # overrides the card's weights (local folder or hub id)
    adapter: str | None = None  # overrides the card's LoRA adapter folder (a peft adapter; every backend applies it)


class BackendSection(_Section):
    # None: the card's backend. dryrun: no model, the simplest schema-valid answers (pipeline timing).
    name: BackendName | None = None
    # The engine's settings: checked against its options model (tread_local/backends/options.py)
    # where a run resolves its engine (tread_local/engine.py).
    options: dict[str, Any] = Field(default_factory=dict)


class SamplingOverrides(_Section):
    """Overrides of the card's sampling defaults; unset fields keep the card's value."""

    temperature: float | None = Field(None, ge=0.0, le=2.0)
    top_p: float | None = Field(None, gt=0.0, le=1.0)
    max_tokens: int | None = Field(None, ge=1)
    seed: int | None = None


class DecomposeSection(_Section):
    max_subtasks: int = Field(8, ge=1, le=16)
    # The task said from the episode's video instead of its instruction (stage 1 asks for both at once; the later
    # stages and D_L's task_aug rows use it): never, where the instruction is empty, shorter than
    # derive_min_words words or a placeholder ("debug", "todo", ...), or always. lerobot-annotate's
    # derive_task_from_video.
    derive_task: Literal["off", "if_short", "always"] = "off"
    derive_min_words: int = Field(3, ge=1, le=20)


class SheetSettings(_Section):
    """Contact sheets (segment.input: sheets): frames tiled into grids, each with its time printed in its top-left
    corner (lerobot-annotate's defaults: 2 fps, 5 columns, 20 frames a sheet, 224-pixel tiles)."""

    fps: float = Field(2.0, gt=0.0, le=10.0)  # frames per second of the episode put on the sheets
    columns: int = Field(5, ge=1, le=10)
    frames_per_sheet: int = Field(20, ge=1, le=100)
    tile: int = Field(224, ge=32, le=1024)  # tile width in pixels; its height keeps the frame's aspect
    # sheets per episode at most (the few-shot examples' come on top): longer episodes get their frames spread
    # over these at a lower rate, which the labels record (video.subsampled)
    max_sheets: int = Field(4, ge=1, le=16)


class SegmentSection(_Section):
    few_shot: Path = PROMPTS_DIR / "fewshot" / "default.yaml"  # examples shown before each query
    time_resolution_s: float = Field(0.1, gt=0.0, le=5.0)  # grid of the answer's times
    min_segment_s: float = Field(0.3, ge=0.0)  # shorter sub-tasks are dropped (recorded as a repair)
    # What stage 2 is shown of an episode, few-shot examples alike: the card's video, or contact sheets of its frames
    # with their times printed on them (images: the card's media_per_prompt.images must hold them)
    input: Literal["video", "sheets"] = "video"
    sheets: SheetSettings = SheetSettings()


class RefineSection(_Section):
    """Kinematic boundary refinement (tread_local/kinematics/refine.py): after stage 2's repair, a
    boundary moves only to strong evidence within window_s: a gripper command flip, or where the arm
    sets off after holding still through one (each event taking at most the nearest boundary);
    recorded as a `kinematic_snap` repair in labels.jsonl (so exports use it and reruns stay
    byte-identical). Applies to episodes segmented while it is set; `tread eval` always reports the
    effect of refining with window_s, whatever this says. `state` names which columns of
    observation.state and action are what (LIBERO's layout by default); the kinematic baselines of
    `tread eval` read it too."""

    kinematic: bool = False
    window_s: float = Field(0.5, gt=0.0, le=5.0)  # seconds either side of a boundary searched for an event
    state: StateLayout = StateLayout()


class DiversifySection(_Section):
    k: int = Field(3, ge=1, le=10)  # paraphrases per sub-task
    choose: Literal["random", "first"] = "random"  # which paraphrase becomes D_H's task
    seed: int = 0  # for choose=random; the choice depends only on (seed, episode, sub-task)
    # Rephrasings of the whole instruction per episode (one more request, on the episode's first frame): D_L's
    # task_aug rows, which lerobot 0.6 draws the task from. 0: none asked.
    task_rephrasings: int = Field(0, ge=0, le=10)


class RetrySection(_Section):
    """An answer a written rule rejects is asked for once more, sampled: greedy decoding would
    repeat it. The retry uses the run's seed + 1 and at least this temperature."""

    temperature: float = Field(0.7, gt=0.0, le=2.0)


class SelectSection(_Section):
    """Which episodes a run relabels, after `episodes` (the paper's selection: 5 demos per LIBERO-90 task,
    the STUDY_SCENE tasks left out, is `{per_task: 5, exclude: [STUDY_SCENE]}` on LIBERO's HDF5 files)."""

    # Regular expressions (re.search); an episode is left out when one matches its instruction or, for
    # LIBERO HDF5 input, the name of its file (which holds the scene, e.g. STUDY_SCENE1_...).
    exclude: list[str] = Field(default_factory=list)
    per_task: int | None = Field(None, ge=1)  # at most this many episodes per instruction; None: all
    seed: int = 0  # which ones: the same seed and source pick the same episodes

    @field_validator("exclude", mode="after")
    @classmethod
    def _compiles(cls, patterns: list[str]) -> list[str]:
        for i, pattern in enumerate(patterns):
            try:
                re.compile(pattern)
            except re.error as e:
                raise ValueError(f"item {i}, {pattern!r}: not a regular expression ({e})") from None
        return patterns


class SourceSection(_Section):
    # The input format's settings: checked against the detected format's options model (e.g. RLDS's split and
    # feature keys: tread_local/sources/rlds.py RldsOptions) where a command opens the source (sources.open_source).
    options: dict[str, Any] = Field(default_factory=dict)


class ExportSection(_Section):
    video_mode: Literal["hardlink", "symlink", "copy"] = "hardlink"
    language: bool = True  # D_L: D with lerobot 0.6's language columns (subtask, plan, task_aug rows)


class ExecutorSection(_Section):
    """Where the stages run. `local`: in this process, with one engine. `ray`: the episode list is cut
    into shards of `shard_size` episodes, each run by one of `workers` Ray actors (one engine each)
    with the same run_stages into `<output>/shards/<id>/`, then merged into `<output>` (see
    tread_local/executors/ray_executor.py). A finished shard is never run again."""

    kind: Literal["local", "ray"] = "local"
    # None: a Ray cluster on this machine, started for the run (or the one this process already
    # joined); "auto": the cluster `ray start` made on this node; "ray://host:10001": a remote one.
    address: str | None = None
    workers: int = Field(2, ge=1)  # Ray actors, each holding one engine (and in_flight requests)
    shard_size: int = Field(64, ge=1)  # episodes per shard: the unit retried after a lost worker
    # GPUs per actor (vLLM tensor parallel size); None: the card's tensor_parallel on a cluster with GPUs, else 0.
    gpus_per_worker: int | None = Field(None, ge=0)
    cpus_per_worker: float = Field(1.0, gt=0.0)  # Ray CPU resources per actor
    max_retries: int = Field(
        3, ge=0
    )  # per shard: retries (on another worker) after its worker died; per actor: Ray restarts


class RunConfig(_Section):
    # the source dataset: a LeRobot v3.0 folder, LIBERO HDF5 file(s) (a file or a folder), or an RLDS
    # (TFDS) builder folder (dataset_info.json, features.json, tfrecord shards)
    dataset: Path
    output: Path | None = None  # default: "<dataset>.tread" beside the dataset
    camera: str | None = None  # video key shown to the VLM; default: the dataset's first camera
    episodes: list[int] | None = None  # episode indices to relabel; default: all
    select: SelectSection = SelectSection()  # then by pattern and per task
    # Requests the engine holds at once, across episodes and stages (the runner streams: while they
    # are answered, the next ones are prepared). On a GPU, vLLM batches what it holds.
    in_flight: int = Field(64, ge=1)
    # Processes that prepare requests (decode frames, encode, hash): None: one per CPU core this
    # process may use (a Ray worker: its cpus_per_worker); 0: a thread of this process.
    prepare_workers: int | None = Field(None, ge=0)
    # The prompt templates, a folder with one of <stage>/system.j2 and user.j2 per stage: a copy of
    # the project's prompts/ to try other wordings in (a stage whose templates changed is redone).
    prompts: Path = PROMPTS_DIR
    model: ModelSection = ModelSection()
    backend: BackendSection = BackendSection()
    sampling: SamplingOverrides = SamplingOverrides()
    decompose: DecomposeSection = DecomposeSection()
    segment: SegmentSection = SegmentSection()
    refine: RefineSection = RefineSection()
    diversify: DiversifySection = DiversifySection()
    retry: RetrySection = RetrySection()
    source: SourceSection = SourceSection()  # the input format's options
    export: ExportSection = ExportSection()
    executor: ExecutorSection = ExecutorSection()

    @field_validator("dataset", "output", mode="after")
    @classmethod
    def _expand(cls, v: Path | None) -> Path | None:
        return None if v is None else v.expanduser()

    @property
    def output_dir(self) -> Path:
        return self.output or self.dataset.with_name(self.dataset.name + ".tread")


# Settings that were renamed: an old config gets the new name, not "extra inputs are not permitted".
RENAMED = {"batch_size": "in_flight", "executor.in_flight": "in_flight"} | {
    f"rlds.{name}": f"source.options.{name}" for name in ("split", "images", "language", "state", "action", "fps")
}


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    *parents, leaf = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {key!r}: {p!r} is not a section")
    node[leaf] = value


def parse_override(text: str) -> tuple[str, Any]:
    """'segment.min_segment_s=0.5' -> ('segment.min_segment_s', 0.5); the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not KEY=VALUE")
    key, raw = text.split("=", 1)
    return key.strip(), yaml.safe_load(raw)


def dotted_parent(data: Any, key: str) -> tuple[dict[str, Any] | None, str]:
    """The mapping in nested `data` that holds dotted `key`'s last part, and that part (None where
    a section on the way is missing or not a mapping)."""
    *parents, leaf = key.split(".")
    node = data
    for name in parents:
        node = node.get(name) if isinstance(node, dict) else None
    return (node if isinstance(node, dict) else None), leaf


def path_fields(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Dotted names of the model's Path fields, its sections' included: what resolves against the
    folder of the settings file that gives them."""
    names: list[str] = []
    for name, field in model.model_fields.items():
        if Path in (typing.get_args(field.annotation) or (field.annotation,)):
            names.append(prefix + name)
        elif isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            names += path_fields(field.annotation, f"{prefix}{name}.")
    return names


def absolute_paths(settings: SettingsT) -> SettingsT:
    """The settings with every Path field made absolute (against this process's working folder):
    what processes that run elsewhere (Ray workers) are given."""
    data = settings.model_dump()
    for key in path_fields(type(settings)):
        node, leaf = dotted_parent(data, key)
        if node is not None and isinstance(node[leaf], Path):
            node[leaf] = node[leaf].absolute()
    return type(settings).model_validate(data)


def load_settings(
    model: type[SettingsT],
    path: Path | None,
    overrides: dict[str, Any] | None,
    what: str = "config",
    renamed: dict[str, str] | None = None,
) -> SettingsT:
    """Read a YAML settings file (`what`: how errors name it), resolve its relative paths (the
    model's Path fields) against its folder, apply dotted overrides (relative to the working folder,
    as command-line paths are), refuse `renamed` fields (old -> new dotted names) by their new name,
    validate with `model`."""
    renamed = renamed or {}
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except FileNotFoundError:
            raise ConfigError(f"{path}: {what} file not found") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a {what} must be a mapping of settings")
        for key in path_fields(model):
            node, leaf = dotted_parent(data, key)
            if node is not None and isinstance(node.get(leaf), str) and not Path(node[leaf]).expanduser().is_absolute():
                node[leaf] = str(path.parent / node[leaf])
    for key, value in (overrides or {}).items():
        _set_dotted(data, key, value)
    where = str(path) if path else what
    for old, new in renamed.items():
        node, leaf = dotted_parent(data, old)
        if node is not None and leaf in node:
            raise ConfigError(f"{where}: field '{old}' is now '{new}'; rename it")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError("\n".join(validation_lines(e, where))) from None


def load_config(path: Path | None = None, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Read a run config YAML (its paths resolve against its folder), apply overrides, validate. Its
    engine (card, backend options) is checked once, where a run resolves it (tread_local/engine.py)."""
    return load_settings(RunConfig, path, overrides, renamed=RENAMED)
