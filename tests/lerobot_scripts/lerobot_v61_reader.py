"""Read a LeRobot v3.0 dataset with lerobot 0.6.1 itself and dump what its language code makes of it as JSON; run
in a subprocess by tests/formats/test_lerobot_v61.py, with lerobot 0.6.1 first on the path:

    PYTHONPATH=.venv/lerobot-v61 python lerobot_v61_reader.py ROOT OUT.json [ROOT OUT.json ...]

For every frame (``ds.hf_dataset[i]``, the rows ``LeRobotDataset.__getitem__`` reads): its episode, frame index and
timestamp, the sub-task and plan lerobot's ``active_at`` finds active there, and the task its task resolver
(``language_render._resolve_task``, which ``render_sample`` uses for ``${task}``) gives that sample. The first and
last item of every episode also go through ``ds[i]`` whole (video decoded): they must carry the same
``language_persistent`` and the episode's task.
"""

import json
import sys


def main(root: str, out: str) -> None:
    import lerobot
    from lerobot.datasets.language_render import _resolve_task, active_at
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/check", root=root, video_backend="torchcodec")
    frames = []
    for i in range(len(ds.hf_dataset)):
        row = ds.hf_dataset[i]
        persistent = row.get("language_persistent") or []  # a dataset without the columns: none
        t = float(row["timestamp"])
        subtask = active_at(t, persistent=persistent, style="subtask")
        plan = active_at(t, persistent=persistent, style="plan")
        memory = active_at(t, persistent=persistent, style="memory")
        task = ds.meta.tasks.iloc[int(row["task_index"])].name
        frames.append(
            {
                "episode": int(row["episode_index"]),
                "frame": int(row["frame_index"]),
                "subtask": subtask and subtask["content"],
                "plan": plan and plan["content"],
                "memory": memory and memory["content"],
                "task": _resolve_task(None, {"task": task}, persistent=persistent, sample_idx=i),
                "events": len(row.get("language_events") or []),
            }
        )
    items = []
    for e in range(ds.meta.total_episodes):
        start, end = ds.meta.episodes[e]["dataset_from_index"], ds.meta.episodes[e]["dataset_to_index"]
        for i in sorted({start, end - 1}):
            item = ds[i]
            items.append(
                {
                    "index": i,
                    "episode": e,
                    "task": item["task"],
                    "same_rows": item.get("language_persistent") == ds.hf_dataset[i].get("language_persistent"),
                    "frame_shape": list(item[ds.meta.video_keys[0]].shape),
                }
            )
    result = {
        "version": lerobot.__version__,
        "has_language_columns": ds.meta.has_language_columns,
        "frames": frames,
        "items": items,
    }
    with open(out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    for n in range(1, len(sys.argv), 2):
        main(sys.argv[n], sys.argv[n + 1])
