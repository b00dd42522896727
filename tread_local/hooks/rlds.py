"""LeRobot v3.0 datasets (D, D_A, D_H) as RLDS datasets in TFDS format, for Octo and other RLDS loaders.

One RLDS episode per LeRobot episode, in the same order. Each step holds::

    observation/image        primary camera (uint8 HxWx3, PNG: lossless, so equal to the decoded mp4 frame)
    observation/wrist_image  second camera, when the dataset has one
    observation/state        float32 (the LeRobot ``observation.state``, or ``state``: formats/features.py)
    action                   float32 (the LeRobot ``action``, or ``actions``)
    language_instruction     the episode's task: D's instruction, D_A's sub-task label, D_H's chosen paraphrase
    language_instruction_2.. (D_H with all_paraphrases only) the segment's other paraphrases from labels.jsonl
    language_instruction_zz_unsampled  (the same) a copy of language_instruction, see below
    is_first, is_last, is_terminal (True on the last step), reward (1.0 on the last step, else 0.0), discount (1.0)

and ``episode_metadata`` holds ``source_episode`` (the episode of D, in labels.jsonl's numbering, that the
frames come from), ``start_frame``/``end_frame`` (the frame range in it, end exclusive) and ``episode``
(the episode's index in the exported LeRobot dataset). Key names follow openvla's LIBERO RLDS
(``image``, ``wrist_image``, ``state``), so its Octo/openvla configs map onto them unchanged.

RLDS input. When the run's D is the LeRobot copy of an RLDS source (``origin``, sources/rlds.py), the
steps are the source's own instead, read from its shards (sources/rlds_tf.py, images left encoded): every
step feature under its name, dtype and encoding (so images are the source's bytes), the source's
``episode_metadata`` beside the four numbers above; only ``is_first`` / ``is_last`` (the segment's ends)
and the language key (its name the source's, e.g. ``language_instruction``; the paraphrase keys follow
it) differ. An Octo config written for the source then needs only the new dataset names.

Paraphrases. By default D_H holds one instruction per segment, its chosen paraphrase: the paper's D_H
(Algorithm 1 chooses one of G(o1, l) per sub-trajectory), and what the LeRobot and openpi routes train on.
``all_paraphrases`` writes every paraphrase instead, as extra keys Octo draws from per trajectory: a
departure from the paper (more language variety, a different dataset).

Octo's sampler, with all_paraphrases. Octo's ``make_dataset_from_rlds(language_key="language_instruction*")``
picks one key per trajectory with ``sample_match_keys_uniform``: the matching keys (tf.data hands the
step dict over with its keys sorted), then ``tf.random.uniform((), 0, len(keys) - 1, tf.int32)``, whose
upper end is exclusive, so the **last** matching key is never picked. The extra key
``language_instruction_zz_unsampled`` sorts after every ``language_instruction_<n>`` and repeats
``language_instruction``; Octo then draws uniformly among the k real paraphrases. A segment with fewer
distinct paraphrases than the dataset's most fills its keys by cycling its own (so some weigh more);
``RldsResult.padded`` counts them.

Splits. ``val`` holds the episodes whose source episode is in ``val`` (the Octo hook draws them once for
all of a mixture's datasets, so no source episode trains in one dataset and validates in another),
``train`` the others. With ``val`` empty only ``train`` is written, and Octo makes its own
``train[:95%]`` / ``train[95%:]`` split, holding the last 5% of every sub-episode list out, whatever its
source. Octo's dataset statistics (``split="all"``) count every frame once; the mixture's weights do not
use them (``balance_weights=False``), so the held-out episodes do not shift the ratio.

TensorFlow runs in a child process (``python -m tread_local.hooks.rlds``): TensorFlow and triton
(vLLM's) both carry LLVM, and importing TensorFlow before triton in one process aborts it. Everything
that can be checked without TensorFlow (dataset, cameras, features, labels) is checked here first;
the dataset is built in a temporary folder next to the target and renamed into place, so a failure
leaves the target as it was.
"""

from __future__ import annotations

import os
import random
import shutil
import sys
import tempfile
from collections.abc import Collection, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from tread_local.errors import TreadError
from tread_local.formats.features import NAMES, either, feature_for
from tread_local.formats.lerobot_v3 import LeRobotV3Dataset
from tread_local.labels import EpisodeLabels
from tread_local.sources.copy import copy_numbering
from tread_local.sources.rlds import EPISODE_PREFIX, RldsPlan, rlds_origin
from tread_local.tf_child import child_main, run_tf_child

LANGUAGE_KEY = "language_instruction"
UNSAMPLED_SUFFIX = "_zz_unsampled"  # sorts last among language_instruction*; see the module doc
UNSAMPLED_KEY = LANGUAGE_KEY + UNSAMPLED_SUFFIX
VERSION = "1.0.0"
IMAGE_FORMATS = ("png", "jpeg")


class RldsError(TreadError, ValueError):
    """Bad export input (dataset, camera, feature, labels that do not match the dataset); one line."""


@dataclass(frozen=True)
class RldsEpisode:
    episode: int  # episode_index in the LeRobot dataset exported
    source_episode: int  # the episode of D it comes from (labels.jsonl numbering)
    start_frame: int  # in the source episode, inclusive
    end_frame: int  # exclusive
    instructions: tuple[str, ...]  # [0] is language_instruction, then language_instruction_2, ...
    segment: int | None = None  # the segment's position in its labels.jsonl record (D_A / D_H)


@dataclass(frozen=True)
class RldsResult:
    name: str  # the TFDS name (Octo's dataset_kwargs["name"])
    data_dir: Path  # Octo's dataset_kwargs["data_dir"]; the builder folder is data_dir/name/VERSION
    episodes: int
    steps: int  # train split: the frames of the episodes not held out
    val_steps: int
    val_episodes: int
    language_keys: tuple[str, ...]
    padded: int  # D_H segments whose keys were filled by cycling their paraphrases
    bytes: int
    seconds: float

    @property
    def builder_dir(self) -> Path:
        return self.data_dir / self.name / VERSION

    def to_dict(self) -> dict[str, object]:
        return {**asdict(self), "data_dir": str(self.data_dir), "builder_dir": str(self.builder_dir)}


def language_keys(k: int, base: str = LANGUAGE_KEY) -> list[str]:
    """Step keys for k instructions: language_instruction (`base`), _2 .. _k, and the unsampled copy when k > 1."""
    keys = [base] + [f"{base}_{i}" for i in range(2, k + 1)]
    return [*keys, base + UNSAMPLED_SUFFIX] if k > 1 else keys


def step_instructions(instructions: Sequence[str]) -> list[str]:
    """The values of `language_keys(len(instructions))` for one episode."""
    return list(instructions) + ([instructions[0]] if len(instructions) > 1 else [])


def split_validation(source_episodes: Collection[int], fraction: float, seed: int) -> frozenset[int]:
    """The source episodes held out for ``val``: round(fraction * n) of the n given, at least one and at most
    n - 1, drawn with a generator seeded by `seed` (the same draw in every process); RldsError for n < 2."""
    pool = sorted(set(source_episodes))
    if len(pool) < 2:
        raise RldsError(
            f"a held-out val split needs at least 2 source episodes in every dataset of the mixture, not {len(pool)}"
        )
    k = min(max(1, round(fraction * len(pool))), len(pool) - 1)
    return frozenset(random.Random(f"val\0{seed}").sample(pool, k))


def plan_episodes(
    dataset: LeRobotV3Dataset,
    variant: str,
    records: Sequence[EpisodeLabels] | None = None,
    labels_path: Path | None = None,
    only: Collection[int] | None = None,
    all_paraphrases: bool = False,
) -> list[RldsEpisode]:
    """One RldsEpisode per episode of `dataset` (of D: those in `only`, when given); for D_A / D_H the
    episodes must be labels.jsonl's finished segments, in order. D_H's instructions: the chosen
    paraphrase, then (`all_paraphrases`) the segment's others."""
    root = dataset.root
    if variant == "D":
        out = []
        for meta in dataset.episodes:
            if only is not None and meta.index not in only:
                continue
            if not meta.tasks or not meta.tasks[0].strip():
                raise RldsError(f"{root}: episode {meta.index}: field 'tasks': no instruction")
            out.append(RldsEpisode(meta.index, meta.index, 0, meta.length, (meta.tasks[0],)))
        if not out:
            raise RldsError(f"{root}: none of episodes {sorted(only or [])[:5]} is in the dataset")
        return out
    if variant not in ("D_A", "D_H"):
        raise RldsError(f"{root}: variant {variant!r}: not one of D, D_A, D_H")
    where = labels_path or "labels.jsonl"
    if records is None:
        raise RldsError(f"{root}: {variant} needs the run's labels.jsonl (its segments and paraphrases)")
    segments = []
    for rec in sorted(records, key=lambda r: r.episode_index):
        if rec.status == "done":
            segments += [(rec.episode_index, s, seg) for s, seg in enumerate(rec.segments or [])]
    if len(segments) != len(dataset.episodes):
        raise RldsError(
            f"{root}: {len(dataset.episodes)} episodes, but {where} has {len(segments)} finished segments "
            f"(is {variant} stale? run `tread export`)"
        )
    out = []
    for meta, (source, s, seg) in zip(dataset.episodes, segments, strict=True):
        task = seg.label if variant == "D_A" else seg.chosen
        place = f"{where}: episode {source} segment {s}"
        if not task or not task.strip():
            raise RldsError(f"{place}: field '{'label' if variant == 'D_A' else 'chosen'}': empty")
        if meta.length != seg.end_frame - seg.start_frame or not meta.tasks or meta.tasks[0] != task:
            raise RldsError(
                f"{root}: episode {meta.index}: fields 'length'/'tasks' ({meta.length} frames, "
                f"{(meta.tasks or ('',))[0]!r}) do not match {place} (frames {seg.start_frame}..{seg.end_frame}, "
                f"{task!r}); is {variant} stale? run `tread export`"
            )
        texts = (task,)
        if variant == "D_H" and all_paraphrases:
            others = [p for p in dict.fromkeys(seg.paraphrases) if p.strip() and p != task]
            texts = (task, *others)
        out.append(RldsEpisode(meta.index, source, seg.start_frame, seg.end_frame, texts, s))
    if variant == "D_H":
        k = max(len(e.instructions) for e in out)
        out = [e if len(e.instructions) == k else _cycled(e, k) for e in out]
    return out


def _cycled(e: RldsEpisode, k: int) -> RldsEpisode:
    texts = [e.instructions[i % len(e.instructions)] for i in range(k)]
    return RldsEpisode(e.episode, e.source_episode, e.start_frame, e.end_frame, tuple(texts), e.segment)


def cameras(dataset: LeRobotV3Dataset, primary: str | None = None, wrist: str | None = None) -> tuple[str, str | None]:
    """(primary, wrist) video keys: the given ones, else the dataset's first and second camera."""
    keys = dataset.video_keys
    if not keys:
        raise RldsError(
            f"{dataset.root / 'meta/info.json'}: field 'features': no video feature (RLDS needs a primary image)"
        )
    primary = primary or keys[0]
    if wrist is None and len(keys) > 1:
        wrist = next(k for k in keys if k != primary)
    for key in (primary, wrist):
        if key is not None and key not in keys:
            raise RldsError(
                f"{dataset.root / 'meta/info.json'}: field 'features': no camera {key!r} (video keys: "
                f"{', '.join(keys)})"
            )
    return primary, wrist


@dataclass(frozen=True)
class RldsJob:
    """One checked dataset to export (`prepare_rlds`); `build_rlds` writes several in one child process."""

    name: str
    spec: dict = field(repr=False)  # what the child reads: root, cameras, keys, episodes
    episodes: tuple[RldsEpisode, ...] = field(repr=False)
    octo_keys: dict = field(repr=False)  # Octo's image_obs_keys, proprio_obs_key and language_key for it


def prepare_rlds(
    dataset_root: str | Path,
    name: str,
    variant: str = "D",
    records: Sequence[EpisodeLabels] | None = None,
    *,
    labels_path: Path | None = None,
    primary: str | None = None,
    wrist: str | None = None,
    image_format: str = "png",
    only: Collection[int] | None = None,
    all_paraphrases: bool = False,
    origin: Path | None = None,
) -> RldsJob:
    """Check everything about one export that needs no TensorFlow; RldsError (one line) if anything is wrong.

    `origin`: the run's D; when it is the LeRobot copy of an RLDS source (sources/rlds.py), the export
    holds the source's own steps under its own feature names (see the module doc)."""
    if not name.isidentifier() or name != name.lower():
        raise RldsError(f"RLDS name {name!r}: must be a lower-case identifier such as tread_d_h")
    if image_format not in IMAGE_FORMATS:
        raise RldsError(f"image format {image_format!r}: not one of {', '.join(IMAGE_FORMATS)}")
    dataset = LeRobotV3Dataset(dataset_root)
    if not dataset.episodes:
        raise RldsError(f"{dataset.root}: no episodes to export")
    numbers = {role: feature_for(role, dataset.numeric_keys) for role in NAMES}
    for role, key in numbers.items():
        if key is None:
            raise RldsError(f"{dataset.root / 'meta/info.json'}: field 'features': no numeric feature {either(role)}")
    primary, wrist = cameras(dataset, primary, wrist)
    episodes = plan_episodes(dataset, variant, records, labels_path, only, all_paraphrases)
    source = rlds_origin(origin) if origin is not None else None  # the RLDS source's plan, if D is its copy
    base = LANGUAGE_KEY if source is None else source.language.rsplit("/", 1)[-1]
    keys = language_keys(len(episodes[0].instructions), base)
    octo = {
        "image_obs_keys": {"primary": "image", "wrist": "wrist_image" if wrist else None},
        "proprio_obs_key": "state",
        "language_key": base + "*",
    }
    numbering = copy_numbering(dataset.root) if variant == "D" else None
    if numbering is not None:  # D is a copy: numbered as its source numbers them (D_A / D_H's are: labels.jsonl's)
        episodes = [replace(e, source_episode=numbering[e.episode]) for e in episodes]
    if source is not None:
        octo["image_obs_keys"] = {
            role: None if key is None else source.rlds_path(key).removeprefix("observation/")
            for role, key in (("primary", primary), ("wrist", wrist))
        }
        octo["proprio_obs_key"] = source.state.removeprefix("observation/")
    spec = {
        "root": str(dataset.root.absolute()),
        "name": name,
        "variant": variant,
        "primary": primary,
        "wrist": wrist,
        "image_format": image_format,
        "keys": keys,
        "numbers": numbers,  # role (state, action) -> the dataset's feature
        "episodes": [asdict(e) for e in episodes],
        "source": None if source is None else asdict(source),
    }
    return RldsJob(name, spec, tuple(episodes), octo)


def build_rlds(jobs: Sequence[RldsJob], data_dir: str | Path, val: Collection[int] = ()) -> list[RldsResult]:
    """Write each job as `data_dir/<name>/VERSION`, all in one child process; each replaces its old folder
    only once every job is built, so a failure leaves `data_dir` as it was. `val`: the source episodes
    whose episodes make every job's ``val`` split (none: ``train`` only)."""
    data_dir = Path(data_dir).absolute()
    if len({j.name for j in jobs}) != len(jobs):
        raise RldsError(f"{data_dir}: two exports with the same name ({', '.join(j.name for j in jobs)})")
    val = sorted(set(val))
    held_out = [sum(e.source_episode in val for e in j.episodes) for j in jobs]
    for job, n in zip(jobs, held_out, strict=True):
        if val and n in (0, len(job.episodes)):
            raise RldsError(
                f"{job.spec['root']}: the val split (source episodes {val[:5]}) would hold "
                f"{'none' if n == 0 else 'all'} of its {len(job.episodes)} episodes"
            )
    data_dir.mkdir(parents=True, exist_ok=True)
    results = []
    with tempfile.TemporaryDirectory(prefix=".rlds.tmp-", dir=data_dir) as stage:
        specs = [{**j.spec, "data_dir": stage, "val": val} for j in jobs]
        what = f"RLDS export of {', '.join(j['root'] for j in specs)}"
        reports = run_tf_child("tread_local.hooks.rlds", specs, RldsError, what)
        old = Path(tempfile.mkdtemp(prefix=".rlds.old-", dir=data_dir))
        try:
            for job in jobs:
                target = data_dir / job.name
                if target.exists():
                    target.rename(old / job.name)
                os.replace(Path(stage) / job.name, target)
        finally:
            shutil.rmtree(old, ignore_errors=True)
    for job, report, n_val in zip(jobs, reports, held_out, strict=True):
        target = data_dir / job.name
        size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
        padded = sum(1 for e in job.episodes if len(set(e.instructions)) < len(e.instructions))
        results.append(
            RldsResult(
                job.name,
                data_dir,
                len(job.episodes),
                report["steps"],
                report["val_steps"],
                n_val,
                tuple(job.spec["keys"]),
                padded,
                size,
                report["seconds"],
            )
        )
    return results


def export_rlds(
    dataset_root: str | Path,
    data_dir: str | Path,
    name: str,
    variant: str = "D",
    records: Sequence[EpisodeLabels] | None = None,
    **options,
) -> RldsResult:
    """Write `dataset_root` (a LeRobot v3.0 D, D_A or D_H) as the RLDS dataset `data_dir/name/VERSION`
    (atomically), a ``train`` split only; `options` as `prepare_rlds`."""
    return build_rlds([prepare_rlds(dataset_root, name, variant, records, **options)], data_dir)[0]


# --------------------------------------------------------------------------------------------
# The child process: everything that imports TensorFlow
# --------------------------------------------------------------------------------------------


def _build(job: dict) -> dict:
    import time

    import numpy as np
    import tensorflow_datasets as tfds

    t0 = time.monotonic()
    episodes = [RldsEpisode(**{**e, "instructions": tuple(e["instructions"])}) for e in job["episodes"]]
    keys, val = job["keys"], set(job["val"])
    f = tfds.features
    layout = (_SourceSteps if job["source"] else _CopySteps)(job, tfds)
    meta = {**layout.metadata, **{k: f.Scalar(dtype=np.int64) for k in TREAD_METADATA}}
    features = f.FeaturesDict({"steps": f.Dataset(layout.step), "episode_metadata": f.FeaturesDict(meta)})
    counted = {"train": 0, "val": 0}

    def examples(split: str, chosen: Sequence[RldsEpisode]):
        for e, (steps, metadata) in zip(chosen, layout.episodes(chosen), strict=True):
            counted[split] += len(steps)
            numbers = (e.episode, e.source_episode, e.start_frame, e.end_frame)
            yield (
                f"{e.episode:07d}",
                {"steps": steps, "episode_metadata": {**metadata, **dict(zip(TREAD_METADATA, numbers, strict=True))}},
            )

    tfds.dataset_builders.store_as_tfds_dataset(
        name=job["name"],
        version=VERSION,
        features=features,
        split_datasets={
            "train": examples("train", [e for e in episodes if e.source_episode not in val]),
            **({"val": examples("val", [e for e in episodes if e.source_episode in val])} if val else {}),
        },
        data_dir=job["data_dir"],
        disable_shuffling=True,
        description=f"tread-local RLDS export of {job['variant']} ({job['root']}); language keys {', '.join(keys)}",
    )
    return {"steps": counted["train"], "val_steps": counted["val"], "seconds": round(time.monotonic() - t0, 3)}


TREAD_METADATA = ("episode", "source_episode", "start_frame", "end_frame")


class _CopySteps:
    """Steps made from the LeRobot dataset: its frames encoded as PNG / JPEG, the keys of the module doc."""

    def __init__(self, job: dict, tfds) -> None:
        import numpy as np

        self.job, self.dataset = job, LeRobotV3Dataset(job["root"])
        f, dataset, primary, wrist = tfds.features, self.dataset, job["primary"], job["wrist"]

        def image(camera: str) -> object:
            h, w, c = _hwc(dataset, camera)
            return f.Image(shape=(h, w, c), dtype=np.uint8, encoding_format=job["image_format"])

        state, action = job["numbers"]["state"], job["numbers"]["action"]
        obs = {"image": image(primary), "state": f.Tensor(shape=_shape(dataset, state), dtype=np.float32)}
        if wrist:
            obs["wrist_image"] = image(wrist)
        self.step = {
            "observation": f.FeaturesDict(obs),
            "action": f.Tensor(shape=_shape(dataset, action), dtype=np.float32),
            **{key: f.Text() for key in job["keys"]},
            "is_first": f.Scalar(dtype=np.bool_),
            "is_last": f.Scalar(dtype=np.bool_),
            "is_terminal": f.Scalar(dtype=np.bool_),
            "reward": f.Scalar(dtype=np.float32),
            "discount": f.Scalar(dtype=np.float32),
        }
        self.metadata: dict = {}

    def episodes(self, chosen: Sequence[RldsEpisode]):
        import numpy as np

        dataset, primary, wrist, keys = self.dataset, self.job["primary"], self.job["wrist"], self.job["keys"]
        state, action = self.job["numbers"]["state"], self.job["numbers"]["action"]
        for e in chosen:
            ep = dataset.episode(e.episode)
            arrays = dataset.read_arrays(e.episode)
            n = ep.length
            fmt = self.job["image_format"]
            frames = {cam: _encoded(dataset, e.episode, cam, n, fmt) for cam in (primary, wrist) if cam}
            texts = step_instructions(e.instructions)
            steps = []
            for t in range(n):
                o = {"image": frames[primary][t], "state": arrays[state][t].astype(np.float32)}
                if wrist:
                    o["wrist_image"] = frames[wrist][t]
                last = t == n - 1
                steps.append(
                    {
                        "observation": o,
                        "action": arrays[action][t].astype(np.float32),
                        **dict(zip(keys, texts, strict=True)),
                        "is_first": t == 0,
                        "is_last": last,
                        "is_terminal": last,
                        "reward": float(last),
                        "discount": 1.0,
                    }
                )
            yield steps, {}


class _SourceSteps:
    """Steps copied from the RLDS source of D (sources/rlds_tf.py reads them, images left encoded): every
    feature as the source holds it, but is_first / is_last at the segment's ends and the language key
    (and its paraphrase keys) holding the episode's instructions."""

    def __init__(self, job: dict, tfds) -> None:
        self.job, self.plan = job, RldsPlan(**job["source"])
        f, language = tfds.features, self.plan.language
        features = tfds.builder_from_directory(self.plan.root).info.features
        meta = features["episode_metadata"] if "episode_metadata" in features else f.FeaturesDict({})
        meta = f.FeaturesDict({k: v for k, v in meta.items() if k not in TREAD_METADATA})
        self.episode_level = language.startswith(EPISODE_PREFIX)
        self.path = language.removeprefix(EPISODE_PREFIX).split("/")
        if self.episode_level:
            meta = _with_text_keys(meta, self.path, job["keys"], f)
        self.step = (
            features["steps"].feature
            if self.episode_level
            else _with_text_keys(features["steps"].feature, self.path, job["keys"], f)
        )
        self.metadata = dict(meta.items())

    def episodes(self, chosen: Sequence[RldsEpisode]):
        from tread_local.sources.rlds_tf import read_episodes

        reader = read_episodes(self.plan, {e.source_episode for e in chosen})
        source = None
        for e in chosen:
            while source is None or source.index != e.source_episode:
                source = next(reader, None)
                if source is None:
                    raise RldsError(f"{self.plan.root}: episode {e.source_episode}: not in split {self.plan.split!r}")
            if source.steps is None:
                raise RldsError(source.error)
            if e.end_frame > source.length:
                raise RldsError(
                    f"{source.file}: episode {source.index}: field 'steps': {source.length} steps, but frames "
                    f"{e.start_frame}..{e.end_frame} are exported; is the copy stale? run `tread export`"
                )
            texts = dict(zip(self.job["keys"], step_instructions(e.instructions), strict=True))
            steps = []
            for t in range(e.start_frame, e.end_frame):
                step = _at(source.steps, t)
                if not self.episode_level:
                    _put_texts(step, self.path, texts)
                if "is_first" in step:
                    step["is_first"] = t == e.start_frame
                if "is_last" in step:
                    step["is_last"] = t == e.end_frame - 1
                steps.append(step)
            metadata = {k: v for k, v in source.metadata.items() if k in self.metadata}
            if self.episode_level:
                _put_texts(metadata, self.path, texts)
            yield steps, metadata


def _with_text_keys(features, path: Sequence[str], keys: Sequence[str], f):
    """A FeaturesDict like `features` with the text feature at `path` replaced by one per key in `keys`."""
    items = dict(features.items())
    if len(path) == 1:
        del items[path[0]]
        items |= {key: f.Text() for key in keys}
    else:
        items[path[0]] = _with_text_keys(items[path[0]], path[1:], keys, f)
    return f.FeaturesDict(items)


def _put_texts(tree: dict, path: Sequence[str], texts: dict[str, str]) -> None:
    for part in path[:-1]:
        tree = tree[part]
    del tree[path[-1]]
    tree.update(texts)


def _at(tree, t: int):
    """Step t of batched steps (nested dicts of arrays), as nested dicts of values."""
    return {k: _at(v, t) if isinstance(v, dict) else v[t] for k, v in tree.items()}


def _encoded(dataset: LeRobotV3Dataset, episode: int, camera: str, n: int, fmt: str) -> list[bytes]:
    """The episode's frames of `camera`, decoded from its mp4 and encoded as PNG / JPEG with OpenCV
    (tfds' own encoder runs one TensorFlow op per image, about 15x slower)."""
    import cv2

    want = _hwc(dataset, camera)
    frames = dataset.decode_frames(episode, camera, range(n))
    if frames.shape[1:] != want:
        raise RldsError(
            f"{dataset.video_file(episode, camera)}: episode {episode}: frames are {frames.shape[1:]}, "
            f"but field 'features/{camera}/shape' in meta/info.json says {want}"
        )
    ext = ".png" if fmt == "png" else ".jpg"
    out = []
    for frame in frames:
        ok, buf = cv2.imencode(ext, frame[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 6] if fmt == "png" else [])  # BGR
        if not ok:
            raise RldsError(f"{dataset.video_file(episode, camera)}: episode {episode}: cannot encode a frame as {fmt}")
        out.append(buf.tobytes())
    return out


def _shape(dataset: LeRobotV3Dataset, key: str) -> tuple[int, ...]:
    return tuple(int(x) for x in dataset.features[key]["shape"])


def _hwc(dataset: LeRobotV3Dataset, camera: str) -> tuple[int, int, int]:
    ft = dataset.features[camera]
    shape = [int(x) for x in ft["shape"]]
    names = ft.get("names") or []
    if len(shape) == 3 and list(names)[:1] == ["channels"]:  # (C, H, W)
        return shape[1], shape[2], shape[0]
    return shape[0], shape[1], shape[2]


if __name__ == "__main__":
    sys.exit(child_main(lambda jobs: [_build(job) for job in jobs]))
