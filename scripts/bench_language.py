"""D_L (D with lerobot 0.6's language columns) at scale, beside D_A of the same episodes (prints numbers; asserts
nothing).

    .venv/bin/python scripts/bench_language.py [--episodes 100 1000] [--source-episodes 8]

D of N episodes is made in seconds from `--source-episodes` generated sample episodes, each of N pointing at their
videos and rows (as scripts/bench_scale.py does). Each episode gets what a labelled episode gets: 3 sub-tasks at
thirds of its frames with their plans, and the instruction with 4 rephrasings as task_aug rows. Then, each in a
fresh process: write_language_dataset (D_L, videos hard-linked) and write_subepisodes of the same 3 sub-episodes
per episode (D_A), each timed, with the process's peak RSS and the bytes the dataset adds (linked videos count 0).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import tempfile
import time
from pathlib import Path

from bench_scale import _big_dataset
from fresh_process import child_requested, run_child, serve_child

REPO = Path(__file__).resolve().parent.parent


def _plan(length: int) -> list[tuple[int, int, str]]:
    cuts = [0, length // 3, 2 * length // 3, length]
    labels = ("pick up the bowl", "carry it to the plate", "put it down")
    return [(cuts[i], cuts[i + 1], labels[i]) for i in range(3)]


def _measure(spec: dict) -> dict:
    from tread_local.formats.lerobot_v3 import LeRobotV3Dataset, SubEpisode, write_subepisodes
    from tread_local.formats.lerobot_v3.language import FrameRow, write_language_dataset

    d = LeRobotV3Dataset(spec["d"])
    out = Path(spec["out"])
    t0 = time.perf_counter()
    if spec["what"] == "D_L":
        rows = {}
        for meta in d.episodes:
            plan = _plan(meta.length)
            tasks = [meta.tasks[0], *(f"{meta.tasks[0]}, version {j}" for j in range(4))]
            rows[meta.index] = [FrameRow(0, "task_aug", "user", t) for t in tasks] + [
                row
                for i, (start, _, label) in enumerate(plan)
                for row in (
                    FrameRow(start, "subtask", "assistant", label),
                    FrameRow(start, "plan", "assistant", "\n".join(f"{n}. {x[2]}" for n, x in enumerate(plan[i:], 1))),
                )
            ]
        report = write_language_dataset(d.root, out, rows)
    else:
        items = [SubEpisode(m.index, s, e, label) for m in d.episodes for s, e, label in _plan(m.length)]
        report = write_subepisodes(d.root, out, items)
    seconds = time.perf_counter() - t0
    return {
        "seconds": seconds,
        "bytes": report.output_bytes,
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    if child_requested():
        serve_child(_measure)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--source-episodes", type=int, default=8)
    args = parser.parse_args()

    from tread_local.sample_data import generate_sample_dataset

    with tempfile.TemporaryDirectory(prefix="bench_language_") as tmp:
        tmp = Path(tmp)
        source = generate_sample_dataset(tmp / "sample", episodes=args.source_episodes, seed=0)
        print(f"{'N':>7} {'dataset':>7} {'s':>8} {'ms/episode':>11} {'peak RSS MB':>12} {'KB/episode':>11}")
        for n in args.episodes:
            d = _big_dataset(source, tmp / f"D_{n}", n)
            for what in ("D_L", "D_A"):
                out = tmp / f"{what}_{n}"
                spec = tmp / f"{what}_{n}.json"
                spec.write_text(json.dumps({"d": str(d), "out": str(out), "what": what}))
                r = run_child(__file__, spec, pythonpath=REPO, cwd=REPO, what=f"{what} of {n} episodes")
                shutil.rmtree(out, ignore_errors=True)
                print(
                    f"{n:>7,} {what:>7} {r['seconds']:>8.2f} {r['seconds'] / n * 1000:>11.2f} {r['rss_mb']:>12.0f} "
                    f"{r['bytes'] / n / 1024:>11.2f}",
                    flush=True,
                )
            shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
