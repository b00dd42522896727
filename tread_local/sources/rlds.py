"""RLDS input: a TFDS builder folder (``dataset_info.json``, ``features.json``, tfrecord shards), e.g. an
Open X-Embodiment dataset or the RLDS copy of LIBERO, read through a LeRobot v3.0 copy.

The stages never read the shards: TensorFlow cannot share their process (tread_local/tf_child.py).
`RldsSource.d_copy` converts the split once, in a child process (sources/rlds_tf.py), to a
LeRobot v3.0 dataset at ``<output>/D``, kept while the source's files and its options
(``source.options``, RldsOptions) are unchanged, as a LIBERO HDF5 copy is (sources/copy.py). The copy holds, per
step, each chosen image as the video ``observation.images.<name>`` (``observation/wrist_image`` ->
``observation.images.wrist_image``), the state as ``observation.state`` and the action as ``action``
(their dtypes kept), and as the episode's task the language of its first step (or the episode-level
key). Episodes are numbered as the source's split holds them, shard by shard and record by record,
and labels.jsonl uses those numbers (and the copy's mp4 files for the frames identity a rerun compares:
a conversion writes the same bytes for the same steps); an episode that cannot be read (a truncated shard, a missing
field, no language, no steps) is left out of the copy with a one-line error naming the file,
episode and field, and the others are complete.

Only the features are read here (JSON); which image, language, state and action features to use is
checked against them before TensorFlow starts. The RLDS written back (hooks/rlds.py) copies the
source's own steps, so that D_A / D_H keep its feature names and encoded images.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pydantic import Field

from tread_local.episodes import Episode, EpisodeError
from tread_local.formats.lerobot_v3 import DatasetError, LeRobotV3Dataset
from tread_local.sources.base import D_DIR, Source, SourceOptions, VideoMode
from tread_local.sources.copy import (
    SOURCE_MAP_PATH,
    Conversion,
    check_output,
    conversion,
    fingerprint,
    read_record,
    reused_copy,
    write_record,
)
from tread_local.sources.lerobot_v3 import dataset_episodes
from tread_local.tf_child import run_tf_child

INFO_FILE = "dataset_info.json"
FEATURES_FILE = "features.json"
FORMAT = "rlds"
STATE_FEATURE = "observation.state"
ACTION_FEATURE = "action"
IMAGE_CLASS = "tensorflow_datasets.core.features.image_feature.Image"
TEXT_CLASS = "tensorflow_datasets.core.features.text_feature.Text"
EPISODE_PREFIX = "episode_metadata/"


class RldsOptions(SourceOptions):
    """`source.options` of RLDS input: which step features the LeRobot v3.0 copy at `<output>/D` holds. Paths are
    "/"-separated inside a step, as Open X-Embodiment names them; the language may also be an episode-level
    key, `episode_metadata/<name>`."""

    split: str = "train"  # the TFDS split relabelled
    # RGB image features; None: every uint8 3-channel Image under observation/ (features.json's order)
    images: list[str] | None = None
    language: str = "language_instruction"  # a step's (its first step's value is the episode's task)
    state: str = "observation/state"
    action: str = "action"
    fps: int = Field(10, ge=1)  # RLDS stores no control rate (LIBERO's RLDS copy: 20, Bridge: 5)


def is_rlds_dir(path: str | Path) -> bool:
    """Whether `path` is a TFDS builder folder (dataset_info.json and features.json)."""
    path = Path(path)
    return (path / INFO_FILE).is_file() and (path / FEATURES_FILE).is_file()


@dataclass(frozen=True)
class Feature:
    path: str  # "/"-separated, inside a step ("observation/image") or the episode ("episode_metadata/...")
    kind: str  # "image", "tensor" or "text"
    dtype: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class RldsPlan:
    """What the conversion reads, checked against features.json: the child's job, the record's options."""

    root: str
    split: str
    files: tuple[str, ...]  # the split's shards, in order
    shard_lengths: tuple[int, ...]
    images: dict[str, str]  # RLDS step path -> LeRobot video key
    language: str
    state: str
    action: str
    fps: int

    @property
    def names(self) -> dict[str, str]:
        """Each copied RLDS step path -> its LeRobot feature (video key, observation.state, action)."""
        return {**self.images, self.state: STATE_FEATURE, self.action: ACTION_FEATURE}

    def rlds_path(self, lerobot_key: str) -> str:
        """The source's name of a copy feature."""
        return {v: k for k, v in self.names.items()}[lerobot_key]


def plan_rlds(source: str | Path, options: RldsOptions) -> RldsPlan:
    """The checked plan for converting `source` with the options' keys; DatasetError (one line naming
    the file and field) when a key is missing or of the wrong kind."""
    root = Path(source)
    info = _load(root / INFO_FILE)
    steps, metadata = _features(root / FEATURES_FILE)
    where = root / FEATURES_FILE
    images = options.images
    if images is None:
        images = [f.path for f in steps.values() if f.path.startswith("observation/") and _rgb(f)]
        if not images:
            raise DatasetError(f"{where}: field 'steps/observation': no RGB image feature (set source.options.images)")
    for path in images:
        if path not in steps or not _rgb(steps[path]):
            found = [f.path for f in steps.values() if f.kind == "image"]
            raise DatasetError(
                f"{where}: field 'steps/{path}' (source.options.images): not an RGB uint8 image feature "
                f"(image features: {', '.join(found) or 'none'})"
            )
    text = metadata if options.language.startswith(EPISODE_PREFIX) else steps
    if text.get(options.language, Feature("", "", "", ())).kind != "text":
        found = [
            ("" if f.path.startswith(EPISODE_PREFIX) else "steps/") + f.path
            for f in (*steps.values(), *metadata.values())
            if f.kind == "text"
        ]
        raise DatasetError(
            f"{where}: field '{_shown(options.language)}' (source.options.language): no text feature "
            f"(text features: {', '.join(found) or 'none'})"
        )
    for name, path in (("state", options.state), ("action", options.action)):
        feature = steps.get(path)
        if feature is None or feature.kind != "tensor" or len(feature.shape) > 1 or feature.dtype not in _NUMERIC:
            found = [f.path for f in steps.values() if f.kind == "tensor" and len(f.shape) <= 1]
            raise DatasetError(
                f"{where}: field 'steps/{path}' (source.options.{name}): not a numeric scalar or vector feature "
                f"(such features: {', '.join(found) or 'none'})"
            )
    files, lengths = _split_files(root, info, options.split)
    keys = {path: "observation.images." + path.removeprefix("observation/").replace("/", ".") for path in images}
    return RldsPlan(
        str(root.resolve()),
        options.split,
        files,
        lengths,
        keys,
        options.language,
        options.state,
        options.action,
        options.fps,
    )


def rlds_files(plan: RldsPlan) -> tuple[Path, ...]:
    """The files a copy depends on: dataset_info.json, features.json and the split's shards."""
    root = Path(plan.root)
    return (root / INFO_FILE, root / FEATURES_FILE, *(Path(f) for f in plan.files))


def rlds_origin(copy_root: str | Path) -> RldsPlan | None:
    """The plan of the RLDS source whose LeRobot copy `copy_root` is (its record), checked unchanged since;
    None when it is no RLDS copy."""
    record = read_record(Path(copy_root))
    if record.get("format") != FORMAT:
        return None
    plan = RldsPlan(**{**record["plan"], "files": tuple(record["plan"]["files"])})
    if record["files"] != fingerprint(rlds_files(plan)):
        raise DatasetError(
            f"{plan.root}: the RLDS source changed since {copy_root} was made from it; run `tread export` again"
        )
    return plan


@dataclass(frozen=True)
class RldsSource(Source):
    format = FORMAT
    options_model = RldsOptions
    options: RldsOptions

    @classmethod
    def detect(cls, path: Path) -> bool:
        return is_rlds_dir(path)

    def episodes(self, camera: str | None, out: Path) -> list[Episode]:
        """The episodes of the RLDS split, read from its LeRobot copy at `<out>/D` (made first when missing or
        stale), numbered as the source numbers them; `camera` (a copy video key) first in Episode.cameras. An
        episode the copy left out is one that fails its check with its error."""
        copy = self._copy(out)
        dataset = LeRobotV3Dataset(copy.root)
        episodes = dataset_episodes(dataset, camera, copy.source_episodes)
        cameras = episodes[0].cameras if episodes else (camera or dataset.video_keys[0],)
        for index, error in copy.skipped:
            unread = functools.partial(_unreadable, error)
            episodes.append(Episode(str(dataset.root), index, "", dataset.fps, 0, cameras, unread, unread, error))
        return sorted(episodes, key=lambda ep: ep.index)

    def d_copy(self, out: Path, video_mode: VideoMode) -> Conversion:
        """D at `<out>/D`: kept if complete and made from the same files with the same options, else (re)written
        in a TensorFlow child process (video encoded: `video_mode` does not apply)."""
        return self._copy(out)

    def _copy(self, out: Path) -> Conversion:
        out = out / D_DIR
        plan = plan_rlds(self.path, self.options)
        options, files = _options(plan), rlds_files(plan)
        before = fingerprint(files)
        kept = reused_copy(out, {"format": FORMAT, "source": plan.root, "options": options, "files": before})
        if kept is not None:
            return kept
        check_output(Path(plan.root), out)
        (out / SOURCE_MAP_PATH).unlink(missing_ok=True)  # an old copy stays marked unfinished until the new one is done
        report = run_tf_child(
            "tread_local.sources.rlds_tf",
            {"plan": asdict(plan), "out": str(out)},
            DatasetError,
            f"RLDS conversion of {plan.root}",
        )
        if fingerprint(files) != before:
            raise DatasetError(f"{plan.root}: the source changed while it was converted; run again")
        record = {
            "format": FORMAT,
            "source": plan.root,
            "options": options,
            "fps": plan.fps,
            "files": before,
            "plan": asdict(plan),
            "episodes": [{"source_episode": i, "file": f} for i, f in report["written"]],
            "skipped": [{"source_episode": i, "file": f, "error": why} for i, f, why in report["skipped"]],
        }
        write_record(out, record)
        return conversion(out, record, report["frames"], reused=False)


def _unreadable(error: str, *args: object) -> Any:
    raise EpisodeError(error)


_NUMERIC = {"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "float16", "float32", "float64"}


def _rgb(feature: Feature) -> bool:
    return feature.kind == "image" and feature.dtype == "uint8" and feature.shape[-1:] == (3,)


def _options(plan: RldsPlan) -> dict[str, Any]:
    return {k: v for k, v in asdict(plan).items() if k not in ("root", "files", "shard_lengths")}


def _shown(path: str) -> str:
    return path if path.startswith(EPISODE_PREFIX) else f"steps/{path}"


def _load(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(
            f"{path}: missing (an RLDS builder folder holds dataset_info.json and features.json)"
        ) from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not readable JSON ({' '.join(str(e).split())})") from None
    if not isinstance(value, dict):
        raise DatasetError(f"{path}: not a JSON object")
    return value


def _features(path: Path) -> tuple[dict[str, Feature], dict[str, Feature]]:
    """(step features by path, episode_metadata features by "episode_metadata/<path>") of features.json."""
    top = _load(path).get("featuresDict", {}).get("features", {})
    steps = top.get("steps", {}).get("sequence", {}).get("feature")
    if steps is None:
        raise DatasetError(f"{path}: field 'steps': no RLDS steps (a Dataset feature named steps)")
    return _flatten(steps, ""), _flatten(top.get("episode_metadata", {}), EPISODE_PREFIX)


def _flatten(node: dict[str, Any], prefix: str) -> dict[str, Feature]:
    out: dict[str, Feature] = {}
    for name, child in node.get("featuresDict", {}).get("features", {}).items():
        path = prefix + name
        if "featuresDict" in child:
            out |= _flatten(child, path + "/")
        elif child.get("pythonClassName") == IMAGE_CLASS:
            spec = child["image"]
            out[path] = Feature(path, "image", spec.get("dtype", "uint8"), _dims(spec))
        elif child.get("pythonClassName") == TEXT_CLASS:
            out[path] = Feature(path, "text", "string", ())
        elif "tensor" in child:
            out[path] = Feature(path, "tensor", child["tensor"].get("dtype", ""), _dims(child["tensor"]))
    return out


def _dims(spec: dict[str, Any]) -> tuple[int, ...]:
    return tuple(int(d) for d in spec.get("shape", {}).get("dimensions", []))


def _split_files(root: Path, info: dict[str, Any], split: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    splits = {s.get("name"): s for s in info.get("splits", [])}
    if split not in splits:
        raise DatasetError(
            f"{root / INFO_FILE}: field 'splits': no split {split!r} (source.options.split; "
            f"splits: {', '.join(map(str, splits)) or 'none'})"
        )
    if info.get("fileFormat", "tfrecord") != "tfrecord":
        raise DatasetError(f"{root / INFO_FILE}: field 'fileFormat': {info['fileFormat']!r}; tfrecord shards only")
    entry = splits[split]
    lengths = tuple(int(n) for n in entry.get("shardLengths", []))
    template = entry.get("filepathTemplate") or "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    names = [
        template.replace("{DATASET}", info.get("name", ""))
        .replace("{SPLIT}", split)
        .replace("{FILEFORMAT}", "tfrecord")
        .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{len(lengths):05d}")
        for i in range(len(lengths))
    ]
    missing = [n for n in names if not (root / n).is_file()]
    if missing:
        raise DatasetError(
            f"{root / missing[0]}: shard of split {split!r} missing ({len(missing)} of {len(names)} missing)"
        )
    return tuple(str((root / n).resolve()) for n in names), lengths
