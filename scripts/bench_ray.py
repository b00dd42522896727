"""Episodes/s of the Ray executor with 1 and 2 workers, side by side in one run (prints numbers;
asserts nothing). Each row relabels the same sample data into a fresh output folder with the tiny
model (transformers backend, 1 thread per worker) on one local Ray cluster; a local-executor row
is the baseline. Engine start (per worker) is excluded from the per-worker rates, not from "wall";
the Ray cluster's own start (once, about 5 s) is in no row.

    .venv/bin/python scripts/bench_ray.py [--episodes 8] [--shard-size 2] [--cpus 2]
        [--engine tiny|dryrun] [--fan-out N] [--dataset PATH]

`--engine dryrun` answers at once in each worker (the executor's own cost: actors, shards, merge);
`--fan-out N` relabels N episodes pointing at the generated ones' videos and rows (made in seconds,
as scripts/bench_scale.py makes its datasets); `--dataset` relabels a dataset already made (the
same one for two trees: PYTHONPATH=<other tree> runs this script on another checkout's code).

On a 2-core machine two workers share the cores that one worker already uses, so the 2-worker
ratio measures the executor's overhead (actor start, per-shard preparation pool, merge), not a speed-up.
On a GPU cluster give each worker its own GPU (executor.gpus_per_worker) to see the scaling.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import ray
from rich.console import Console
from rich.table import Table

from tread_local.cards import load_card
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.finish import RunSummary
from tread_local.sample_data import generate_sample_dataset
from tread_local.tiny import build_tiny


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--shard-size", type=int, default=2)
    ap.add_argument("--in-flight", type=int, default=2)
    ap.add_argument("--cpus", type=int, default=os.cpu_count() or 2, help="CPUs of the local Ray cluster")
    ap.add_argument("--engine", choices=("tiny", "dryrun"), default="tiny")
    ap.add_argument("--fan-out", type=int, default=None, help="relabel this many episodes made from the generated ones")
    ap.add_argument("--dataset", type=Path, default=None, help="relabel this dataset instead of generating one")
    args = ap.parse_args()
    if args.engine == "tiny":
        build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))
    quiet = Console(stderr=True, quiet=True)
    rows: list[tuple[str, float, RunSummary]] = []
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or generate_sample_dataset(Path(tmp) / "sample", episodes=args.episodes)
        if args.fan_out and not args.dataset:
            from bench_scale import _big_dataset

            dataset = _big_dataset(dataset, Path(tmp) / "fanned", args.fan_out)
        engine = {"name": "transformers", "options": {"threads": 1}} if args.engine == "tiny" else {"name": "dryrun"}
        base = {"dataset": str(dataset), "in_flight": args.in_flight, "backend": engine}
        t0 = time.perf_counter()
        here = relabel(load_config(None, {**base, "output": str(Path(tmp) / "local")}), console=quiet)
        rows.append(("local (1 process)", time.perf_counter() - t0, here))
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            for workers in (1, 2):
                executor = {"kind": "ray", "workers": workers, "shard_size": args.shard_size}
                cfg = load_config(None, {**base, "output": str(Path(tmp) / f"ray{workers}"), "executor": executor})
                t0 = time.perf_counter()
                summary = relabel(cfg, console=quiet)
                rows.append((f"ray, {workers} worker{'s' * (workers > 1)}", time.perf_counter() - t0, summary))
        finally:
            ray.shutdown()
        same = [(Path(tmp) / d / "labels.jsonl").read_bytes() for d in ("local", "ray1", "ray2")]

    table = Table(
        title=f"bench_ray: {rows[0][2].episodes} episodes ({dataset}), {args.engine} engine, shards of "
        f"{args.shard_size}, {args.cpus} CPUs"
    )
    for col in (
        "executor",
        "wall s",
        "episodes/s (wall)",
        "engine start s (all workers)",
        "episodes/s per worker (start excluded)",
        "tokens/s (wall of the stages)",
    ):
        table.add_column(col, justify="left" if col == "executor" else "right")
    for name, wall, s in rows:
        workers = ", ".join(f"{w.to_dict()['episodes_per_s']:.2f}" for w in s.workers)
        table.add_row(
            name,
            f"{wall:.1f}",
            f"{s.episodes / wall:.2f}",
            f"{s.load_seconds:.1f}",
            workers,
            f"{s.total.to_dict()['tokens_per_s']:.0f}",
        )
    console = Console(width=160)
    console.print(table)
    console.print(f"labels.jsonl identical across the three runs: {same[0] == same[1] == same[2]}")
    if args.cpus <= 2:
        console.print(
            f"note: {args.cpus} CPU cores: two workers share them, so the 2-worker ratio shows Ray's overhead, not a "
            "speed-up."
        )


if __name__ == "__main__":
    main()
