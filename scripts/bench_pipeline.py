"""Benchmark the pipeline on the sample data with the tiny model (prints numbers; asserts nothing).

.venv/bin/python scripts/bench_pipeline.py [--episodes 8] [--in-flight 8]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from tread_local.cards import load_card
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.labels import STAGES, read_labels
from tread_local.sample_data import generate_sample_dataset
from tread_local.tiny import build_tiny


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--in-flight", type=int, default=8)
    args = ap.parse_args()
    console = Console()
    build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))
    with tempfile.TemporaryDirectory() as tmp:
        dataset = generate_sample_dataset(Path(tmp) / "sample", episodes=args.episodes)
        cfg = load_config(
            None, {"dataset": str(dataset), "output": str(Path(tmp) / "out"), "in_flight": args.in_flight}
        )
        t0 = time.perf_counter()
        summary = relabel(cfg, console=Console(stderr=True, quiet=True))
        total = time.perf_counter() - t0
        labels = read_labels(cfg.output_dir / "labels.jsonl")

    n = len(labels)
    table = Table(title=f"bench_pipeline: {n} sample episodes, tiny model, transformers backend, CPU")
    table.add_column("stage")
    table.add_column("engine s", justify="right")
    table.add_column("requests/ep", justify="right")
    table.add_column("prompt tok/ep", justify="right")
    table.add_column("completion tok/ep", justify="right")
    for stage in STAGES:
        used = [r.usage[stage] for r in labels.values() if stage in r.usage]
        table.add_row(
            stage,
            f"{summary.total.stages[stage].engine_seconds:.2f}",
            f"{sum(u.requests for u in used) / n:.1f}",
            f"{sum(u.prompt_tokens for u in used) / n:.0f}",
            f"{sum(u.completion_tokens for u in used) / n:.0f}",
        )
    console.print(table)
    console.print(f"engine start (model, processor, grammar index): {summary.load_seconds:.2f} s")
    stages = summary.total.seconds  # the stages stream: their times overlap, so only their total is wall time
    console.print(
        f"whole run {total:.2f} s (incl. engine start and export): per episode {total / n:.2f} s; the stages "
        f"{stages:.2f} s, engine busy {summary.total.utilisation:.0%}; export {summary.export_seconds:.2f} s"
    )
    for x in summary.exports:
        console.print(f"{x.name}: {x.episodes} episodes, {x.bytes} B vs source {x.source_bytes} B = {x.size_ratio:.1%}")


if __name__ == "__main__":
    main()
