"""Benchmark the pipeline on the sample data with the tiny model (prints numbers; asserts nothing).

    .venv/bin/python scripts/bench_pipeline.py [--episodes 8] [--batch-size 8]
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
from tread_local.labels import STAGES, read_labels
from tread_local.runner import Runner
from tread_local.sample_data import generate_sample_dataset
from tread_local.tiny import build_tiny


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=8)
    args = ap.parse_args()
    console = Console()
    build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))
    with tempfile.TemporaryDirectory() as tmp:
        dataset = generate_sample_dataset(Path(tmp) / "sample", episodes=args.episodes)
        cfg = load_config(None, {"dataset": str(dataset), "output": str(Path(tmp) / "out"), "batch_size": args.batch_size})
        runner = Runner(cfg, Console(stderr=True, quiet=True))
        t0 = time.perf_counter()
        summary = runner.run()
        total = time.perf_counter() - t0
        runner.close()
        labels = read_labels(cfg.output_dir / "labels.jsonl")

    n = len(labels)
    table = Table(title=f"bench_pipeline: {n} sample episodes, tiny model, transformers backend, CPU")
    table.add_column("stage")
    table.add_column("wall s", justify="right")
    table.add_column("VLM s", justify="right")
    table.add_column("other s", justify="right")
    table.add_column("requests/ep", justify="right")
    table.add_column("prompt tok/ep", justify="right")
    table.add_column("completion tok/ep", justify="right")
    for stage in STAGES:
        used = [r.usage[stage] for r in labels.values() if stage in r.usage]
        wall, vlm = summary.stage_seconds[stage], summary.vlm_seconds[stage]
        table.add_row(
            stage,
            f"{wall:.2f}",
            f"{vlm:.2f}",
            f"{wall - vlm:.2f}",
            f"{sum(u.requests for u in used) / n:.1f}",
            f"{sum(u.prompt_tokens for u in used) / n:.0f}",
            f"{sum(u.completion_tokens for u in used) / n:.0f}",
        )
    console.print(table)
    console.print(f"backend start (model, processor, grammar index): {summary.backend_load_seconds:.2f} s")
    vlm_total = sum(summary.vlm_seconds.values())
    console.print(f"whole run {total:.2f} s (incl. model load and export): per episode {total / n:.2f} s, "
                  f"of which VLM {vlm_total / n:.2f} s and everything else {(total - vlm_total) / n:.2f} s")
    for x in summary.exports:
        console.print(f"{x.name}: {x.episodes} episodes, {x.bytes} B vs source {x.source_bytes} B = {x.size_ratio:.1%}")


if __name__ == "__main__":
    main()
