"""RLDS input, the part that imports TensorFlow: only ever run in a child process (tread_local/tf_child.py).

`read_episodes` reads a split's episodes shard by shard and record by record (so a truncated shard
loses only its own episodes from the damaged record on), with every Image feature left encoded; the
conversion (``python -m tread_local.sources.rlds_tf``, called by sources/rlds.py) decodes the chosen
images and writes the LeRobot v3.0 copy; hooks/rlds.py writes segments of the same steps back.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from tread_local.episodes import EpisodeError
from tread_local.formats.lerobot_v3 import DatasetError, NewEpisode, write_dataset
from tread_local.sources.rlds import EPISODE_PREFIX, RldsPlan
from tread_local.tf_child import child_main


@dataclass
class SourceEpisode:
    index: int  # in the split, as labels.jsonl numbers it
    file: str  # its shard
    steps: dict[str, Any] | None  # the steps, batched (nested like the features; images as encoded bytes)
    metadata: dict[str, Any]  # episode_metadata (may be {})
    error: str = ""  # why it cannot be read (steps None)

    @property
    def length(self) -> int:
        tree = self.steps
        while isinstance(tree, dict):
            tree = next(iter(tree.values()))
        return len(tree)


def read_episodes(plan: RldsPlan, wanted: Collection[int] | None = None) -> Iterator[SourceEpisode]:
    """The split's episodes (those in `wanted`, when given) in order, each with its steps or its error."""
    builder = tfds.builder_from_directory(plan.root)
    features = builder.info.features
    decoders = {"steps": _skip_images(features["steps"].feature)}
    required = [
        ("" if path.startswith(EPISODE_PREFIX) else "steps/") + path
        for path in (*plan.images, plan.language, plan.state, plan.action)
    ]
    start = 0
    for file, n in zip(plan.files, plan.shard_lengths, strict=True):
        indices = range(start, start + n)
        start += n
        if wanted is not None and not set(indices) & set(wanted):
            continue
        done = 0
        try:
            for record in tf.data.TFRecordDataset(file):
                if done == n:
                    raise DatasetError(f"{file}: more records than the {n} of {plan.root}/dataset_info.json")
                i = indices[done]
                done += 1
                if wanted is None or i in wanted:
                    yield _episode(features, decoders, required, record, file, i)
        except tf.errors.OpError as e:  # DataLossError: truncated or corrupt from here on
            found = re.search(r"(truncated|corrupted) record at \d+", str(e.message))
            why = f"{type(e).__name__}: {found[0] if found else ' '.join(str(e.message).split())[:120]}"
            for i in indices[done:]:
                if wanted is None or i in wanted:
                    error = f"{file}: episode {i}: record {i - indices[0]} of the shard: truncated or corrupt ({why})"
                    yield SourceEpisode(i, file, None, {}, error)


def _episode(features, decoders: dict, required: list[str], record: tf.Tensor, file: str, i: int) -> SourceEpisode:
    present = tf.train.Example.FromString(record.numpy()).features.feature
    missing = [key for key in required if key not in present]
    if missing:
        return SourceEpisode(i, file, None, {}, f"{file}: episode {i}: field '{missing[0]}': missing")
    try:
        example = features.deserialize_example(record, decoders=decoders)
        steps = next(iter(tfds.as_numpy(example["steps"].batch(1 << 30))), None)
        metadata = tfds.as_numpy(example.get("episode_metadata", {}))
    except (tf.errors.OpError, ValueError) as e:
        why = " ".join(str(getattr(e, "message", e)).split())[:200]
        return SourceEpisode(i, file, None, {}, f"{file}: episode {i}: field 'steps': cannot be decoded ({why})")
    if steps is None:
        return SourceEpisode(i, file, None, metadata, f"{file}: episode {i}: field 'steps': no steps")
    return SourceEpisode(i, file, steps, metadata)


def _skip_images(feature: tfds.features.FeaturesDict) -> dict[str, Any]:
    """Decoders that leave every Image of a FeaturesDict encoded (nested dicts for nested ones)."""
    out = {}
    for name, child in feature.items():
        if isinstance(child, tfds.features.FeaturesDict):
            out[name] = _skip_images(child)
        elif isinstance(child, tfds.features.Image):
            out[name] = tfds.decode.SkipDecoding()
    return out


def value_at(tree: dict[str, Any], path: str) -> Any:
    """The value at a "/"-separated path of a nested dict."""
    for part in path.split("/"):
        tree = tree[part]
    return tree


def instruction(plan: RldsPlan, episode: SourceEpisode) -> str:
    """The episode's task: its first step's language (or the episode-level key's), decoded."""
    if plan.language.startswith(EPISODE_PREFIX):
        value = value_at(episode.metadata, plan.language.removeprefix(EPISODE_PREFIX))
    else:
        value = value_at(episode.steps, plan.language)[0]
    return value.decode() if isinstance(value, bytes) else str(value)


def _new_episode(plan: RldsPlan, episode: SourceEpisode) -> NewEpisode:
    where = f"{episode.file}: episode {episode.index}"
    task = instruction(plan, episode)
    if not task.strip():
        field = plan.language if plan.language.startswith(EPISODE_PREFIX) else f"steps/{plan.language}"
        raise EpisodeError(f"{where}: field '{field}': empty (no language instruction)")
    frames = {}
    for path, key in plan.images.items():
        decoded = []
        for t, data in enumerate(value_at(episode.steps, path)):
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise EpisodeError(f"{where}: field 'steps/{path}': step {t}: not a decodable image")
            decoded.append(image[..., ::-1])  # BGR -> RGB
        frames[key] = np.stack(decoded)
    arrays = {plan.names[path]: np.asarray(value_at(episode.steps, path)) for path in (plan.state, plan.action)}
    return NewEpisode(task=task, frames=frames, arrays=arrays)


def _convert(job: dict[str, Any]) -> dict[str, Any]:
    plan = RldsPlan(**job["plan"])
    written: list[tuple[int, str]] = []
    skipped: list[tuple[int, str, str]] = []
    frames = 0

    def episodes() -> Iterator[NewEpisode]:
        nonlocal frames
        for episode in read_episodes(plan):
            try:
                if episode.steps is None:
                    raise EpisodeError(episode.error)
                new = _new_episode(plan, episode)
            except EpisodeError as e:
                skipped.append((episode.index, episode.file, str(e)))
                continue
            written.append((episode.index, episode.file))
            frames += episode.length
            yield new

    try:
        write_dataset(job["out"], fps=plan.fps, episodes=episodes())
    except DatasetError:
        if skipped and not written:
            raise DatasetError(
                f"{plan.root}: no episode could be converted ({len(skipped)} skipped; first: {skipped[0][2]})"
            ) from None
        raise
    return {"written": written, "skipped": skipped, "frames": frames}


if __name__ == "__main__":
    sys.exit(child_main(_convert))
