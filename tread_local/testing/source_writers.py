"""Writers of the non-v3.0 sources tread reads through a copy (RLDS, LeRobot v2.1, LIBERO HDF5): each writes
episodes of coded frames (coded_frames.py: camera c of episode e, frame t shows frame_code(c, e, t)) and known
arrays, with the format's own writer where there is one (tensorflow-datasets, lerobot 0.3.3) in a child process.
Shared by the tests that read such sources and scripts/bench_sources.py, which builds them at scale: a writer
holds one episode's arrays at a time (the child processes read theirs from an npz written array by array).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import h5py
import numpy as np

from tread_local.sources.libero_hdf5 import AGENT_CAMERA, WRIST_CAMERA
from tread_local.testing.coded_frames import coded_frames, frame_code

REPO = Path(__file__).resolve().parents[2]
V21_DIR = Path(os.environ.get("TREAD_LEROBOT_V21_DIR", REPO / ".venv" / "lerobot-v21"))  # scripts/setup.sh
V21_WRITER = Path(__file__).with_name("lerobot_v21_writer.py")
V21_REPO_ID = "local/v21"
RLDS_CAMERAS = ("image", "wrist_image")


def save_npz(path: Path, arrays: Iterable[tuple[str, np.ndarray]]) -> Path:
    """np.savez of (name, array) pairs, written one at a time (np.savez needs them all in memory); np.load reads it."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for name, value in arrays:
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return path


# ---- RLDS: tensorflow-datasets' own writer -------------------------------------------------------------


# Writes an OXE-style RLDS dataset with tensorflow-datasets' adhoc builder (the arrays come from an npz), then
# damages it as asked: one record rewritten without a feature, the last shard cut short.
RLDS_WRITER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import tensorflow as tf
    import tensorflow_datasets as tfds

    job = json.loads(sys.argv[1])
    z = np.load(job["arrays"])
    f = tfds.features
    img = lambda: f.Image(shape=(64, 64, 3), dtype=np.uint8, encoding_format="jpeg")
    step = {
        "observation": f.FeaturesDict({"image": img(), "wrist_image": img(),
                                       "state": f.Tensor(shape=(8,), dtype=np.float32),
                                       "joint_state": f.Tensor(shape=(7,), dtype=np.float32)}),
        "action": f.Tensor(shape=(7,), dtype=np.float32),
        "reward": f.Scalar(dtype=np.float32), "discount": f.Scalar(dtype=np.float32),
        "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_),
        "is_terminal": f.Scalar(dtype=np.bool_),
    }
    in_episode = job.get("episode_language", False)  # else per step
    text = {"language_instruction": f.Text()}
    meta = {"file_path": f.Text(), **(text if in_episode else {})}
    features = f.FeaturesDict({"steps": f.Dataset({**step, **({} if in_episode else text)}),
                               "episode_metadata": f.FeaturesDict(meta)})

    def episodes():
        for e, (task, n) in enumerate(zip(job["tasks"], job["lengths"])):
            steps = [{
                "observation": {k: z[f"{e}/{k}"][t] for k in ("image", "wrist_image", "state", "joint_state")},
                "action": z[f"{e}/action"][t], **({} if in_episode else {"language_instruction": task}),
                "reward": float(t == n - 1), "discount": 1.0,
                "is_first": t == 0, "is_last": t == n - 1, "is_terminal": t == n - 1,
            } for t in range(n)]
            meta = {"file_path": f"demo_{e}.hdf5", **({"language_instruction": task} if in_episode else {})}
            yield f"{e:04d}", {"steps": steps, "episode_metadata": meta}

    b = tfds.dataset_builders.store_as_tfds_dataset(
        name=job["name"], version="1.0.0", features=features, split_datasets={"train": episodes()},
        data_dir=job["data_dir"], disable_shuffling=True,
        download_config=tfds.download.DownloadConfig(num_shards=job["shards"]))
    split = b.info.splits["train"]
    files, lengths = [str(p) for p in split.filepaths], split.shard_lengths
    if job.get("drop"):
        episode, key = job["drop"]
        shard = next(i for i in range(len(lengths)) if episode < sum(lengths[: i + 1]))
        records = [r.numpy() for r in tf.data.TFRecordDataset(files[shard])]
        k = episode - sum(lengths[:shard])
        example = tf.train.Example.FromString(records[k])
        del example.features.feature[key]
        records[k] = example.SerializeToString()
        with tf.io.TFRecordWriter(files[shard]) as w:
            for r in records:
                w.write(r)
    if job.get("truncate"):
        with open(files[-1], "r+b") as fh:
            fh.truncate(fh.seek(0, 2) - job["truncate"])
    print(json.dumps({"builder": str(b.data_dir), "files": files, "lengths": lengths}))
    """
)


def run_script(script: str, job: dict, tmp: Path, python: str = sys.executable) -> dict:
    """Run `script` (Python source) with `job` as its JSON argument, in a clean environment; its last stdout line."""
    path = tmp / f"script_{abs(hash(script)) % 10**8}.py"
    path.write_text(script)
    env = {"TF_CPP_MIN_LOG_LEVEL": "2", "PATH": "/usr/bin:/bin", "HOME": str(tmp), "PYTHONPATH": ""}
    proc = subprocess.run([python, str(path), json.dumps(job)], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def rlds_arrays(e: int, n: int) -> dict[str, np.ndarray]:
    """Episode e's steps (n of them): the coded images of both cameras, state (8), joint_state (7), action (7)."""
    t = np.arange(n, dtype=np.float64)
    numbers = {
        "state": np.stack([np.full(n, e), t, t / 3, np.sin(t), np.cos(t), t / 10, t / 100, -t / 100], 1),
        "joint_state": np.stack([t * k / 9 + e for k in range(7)], 1),
        "action": np.stack([t * k / 7 - e for k in range(7)], 1),
    }
    images = {key: coded_frames(frame_code(c, e, np.arange(n))) for c, key in enumerate(RLDS_CAMERAS)}
    return images | {k: v.astype(np.float32) for k, v in numbers.items()}


def write_rlds(tmp: Path, name: str, lengths: Sequence[int], tasks: Sequence[str], shards: int = 2, **damage) -> dict:
    """An OXE-style builder folder under <tmp>/rlds with episode e of lengths[e] steps and task tasks[e], in
    `shards` shards, damaged as asked (RLDS_WRITER); {"builder", "files", "lengths"}."""
    arrays = ((f"{e}/{k}", v) for e, n in enumerate(lengths) for k, v in rlds_arrays(e, n).items())
    save_npz(tmp / f"{name}.npz", arrays)
    job = {
        "name": name,
        "data_dir": str(tmp / "rlds"),
        "arrays": str(tmp / f"{name}.npz"),
        "tasks": list(tasks),
        "lengths": list(lengths),
        "shards": shards,
        **damage,
    }
    return run_script(RLDS_WRITER, job, tmp)


# ---- LIBERO HDF5 (robomimic layout), with h5py ----------------------------------------------------------


INSTRUCTION = "put the black bowl on the plate"
LIBERO_CAMERA_FIELDS = {AGENT_CAMERA: "agentview_rgb", WRIST_CAMERA: "eye_in_hand_rgb"}


def upright(tag: int, length: int) -> dict[str, np.ndarray]:
    """The frames as they should be seen: camera c shows frame_code(c, tag, t)."""
    t = np.arange(length)
    return {key: coded_frames(frame_code(c, tag, t)) for c, key in enumerate(LIBERO_CAMERA_FIELDS)}


def expected_arrays(tag: int, length: int) -> dict[str, np.ndarray]:
    """float64 as LIBERO stores them: ee_pos (3), ee_ori (3), gripper_states (2), actions (7)."""
    t = np.arange(length, dtype=np.float64)
    return {
        "ee_pos": np.stack([np.full(length, tag), t, t / 3], 1),
        "ee_ori": np.stack([np.sin(t), np.cos(t), t / 10], 1),
        "gripper_states": np.stack([t / 100, -t / 100], 1),
        "actions": np.stack([t * k / 7 - tag for k in range(7)], 1),
    }


def write_libero(
    path: Path,
    demos: dict[int, int],
    *,
    instruction: str | None = INSTRUCTION,
    control_freq: int | None = 20,
    tag0: int = 0,
) -> Path:
    """A LIBERO-layout file with data/demo_<n> of the given lengths; demo n's frames carry tag tag0 + n."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if instruction is not None:
            data.attrs["problem_info"] = json.dumps(
                {"problem_name": "libero_tabletop_manipulation", "language_instruction": instruction}
            )
        env_kwargs = {"robots": ["Panda"]} | ({"control_freq": control_freq} if control_freq else {})
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": env_kwargs}
        )
        data.attrs["num_demos"] = len(demos)
        for n, length in demos.items():
            demo = data.create_group(f"demo_{n}")
            demo.attrs["num_samples"] = length
            for key, frames in upright(tag0 + n, length).items():  # stored as OpenGL left them: upside down
                demo.create_dataset(f"obs/{LIBERO_CAMERA_FIELDS[key]}", data=frames[:, ::-1, ::-1])
            arrays = expected_arrays(tag0 + n, length)
            for name in ("ee_pos", "ee_ori", "gripper_states"):
                demo.create_dataset(f"obs/{name}", data=arrays[name])
            demo.create_dataset("obs/joint_states", data=np.zeros((length, 7)))
            demo.create_dataset("actions", data=arrays["actions"])
            demo.create_dataset("rewards", data=(np.arange(length) == length - 1).astype(np.uint8))
            demo.create_dataset("dones", data=(np.arange(length) == length - 1).astype(np.uint8))
            demo.create_dataset("states", data=np.zeros((length, 9)))
    return path


# ---- LeRobot v2.1: lerobot 0.3.3's own writer (lerobot_v21_writer.py) ------------------------------------


def v21_arrays(e: int, n: int) -> dict[str, np.ndarray]:
    """Episode e's numbers (n frames): observation.state (8) and action (7)."""
    t = np.arange(n, dtype=np.float32)
    return {
        "observation.state": np.stack([np.full(n, e), t, t / 3, -t, t / 7, np.sin(t), np.cos(t), t * e], 1),
        "action": np.stack([t * k / 7 - e for k in range(7)], 1),
    }


def write_with_lerobot_033(
    tmp: Path,
    cameras: tuple[str, ...],
    camera_dtype: str,
    numeric: tuple[str, str],
    lengths: Sequence[int],
    fps: int,
    tasks: Sequence[str],
    timeout: float | None = 300,
) -> Path:
    """Episodes of coded frames (camera c of episode e shows frame_code(c, e, t)) and v21_arrays, episode e with
    task tasks[e], written by lerobot 0.3.3 at <tmp>/home/local/v21 (the $HF_LEROBOT_HOME layout in which lerobot
    0.3.3 reads it back)."""
    if not (V21_DIR / "lerobot-0.3.3.dist-info").is_dir():
        raise FileNotFoundError(f"{V21_DIR}: no lerobot 0.3.3 (run scripts/setup.sh)")
    info = {"fps": fps, "cameras": cameras, "camera_dtype": camera_dtype, "numeric": numeric, "tasks": list(tasks)}

    def arrays() -> Iterable[tuple[str, np.ndarray]]:
        yield "info", np.array(json.dumps(info))
        for e, n in enumerate(lengths):
            for c, cam in enumerate(cameras):
                yield f"e{e}/{cam}", coded_frames(frame_code(c, e, np.arange(n)))
            for key, values in zip(numeric, v21_arrays(e, n).values(), strict=True):
                yield f"e{e}/{key}", values.astype(np.float32)

    save_npz(tmp / "episodes.npz", arrays())
    root = tmp / "home" / V21_REPO_ID
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(V21_DIR), *filter(None, [os.environ.get("PYTHONPATH")])])}
    env |= {"HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp / "hf_datasets")}
    proc = subprocess.run(
        [sys.executable, str(V21_WRITER), str(tmp / "episodes.npz"), str(root)],
        check=False,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((root / "meta/info.json").read_text())["codebase_version"] == "v2.1"
    return root
