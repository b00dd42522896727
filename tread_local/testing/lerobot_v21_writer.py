"""Write a LeRobot v2.1 dataset with a real v2.1 lerobot release (0.3.3, its default encoder: libsvtav1,
yuv420p, CRF 30, a keyframe every 2 frames) from the episodes in an .npz; run in a subprocess by
source_writers.write_with_lerobot_033.

    PYTHONPATH=<lerobot 0.3.3 + datasets 3.6 dir> python lerobot_v21_writer.py IN.npz ROOT

IN.npz holds ``info`` (JSON: fps, cameras and their dtype, "video" (mp4 files) or "image" (PNG in the
parquet, as openpi's LIBERO copy), the numeric keys, each episode's task) and
per episode e ``e<e>/<key>`` arrays: uint8 (T, H, W, 3) frames per camera, float32 (T, S) numbers.
"""

import json
import sys

import numpy as np


def main(npz: str, root: str) -> None:
    import lerobot
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset

    assert CODEBASE_VERSION == "v2.1", (lerobot.__file__, CODEBASE_VERSION)  # not the venv's 0.4.4
    z = np.load(npz)
    info = json.loads(str(z["info"]))
    features = {
        cam: {"dtype": info["camera_dtype"], "shape": z[f"e0/{cam}"].shape[1:], "names": ["height", "width", "channel"]}
        for cam in info["cameras"]
    }
    for key in info["numeric"]:
        width = z[f"e0/{key}"].shape[1]
        features[key] = {
            "dtype": "float32",
            "shape": (width,),
            "names": [f"{key.rsplit('.', 1)[-1]}_{i}" for i in range(width)],
        }
    dataset = LeRobotDataset.create(
        "local/v21",
        fps=info["fps"],
        root=root,
        features=features,
        use_videos=info["camera_dtype"] == "video",
        image_writer_threads=0,
    )
    for e, task in enumerate(info["tasks"]):
        episode = {key: z[f"e{e}/{key}"] for key in [*info["cameras"], *info["numeric"]]}  # each read once
        for t in range(len(next(iter(episode.values())))):
            dataset.add_frame({key: values[t] for key, values in episode.items()}, task=task)
        dataset.save_episode()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
