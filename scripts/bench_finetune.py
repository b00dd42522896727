"""Does fine-tuning make the tiny model segment? Stage 2 before vs after training (prints numbers; asserts nothing).

Generates procedural sample episodes (tread sample-data) for training and a held-out set with
other seeds, writes the training set's ground truth as a reviewed labels.jsonl (plan, exact
segments, paraphrases: `ground_truth_labels`, the project's EpisodeLabels/Segment records), trains
the tiny random Qwen2.5-VL on its stage-2 examples with `tread_local.finetune.train` (the examples
are built exactly as for reviewed labels), then relabels the held-out episodes' stage 2 with the
transformers backend and greedy decoding, given the TRUE plan (stage 1 is written from the ground
truth, so only segmentation is measured), once with the base model and once with the trained one,
and scores both with `tread_local.eval.evaluate` (boundary error, F1@0.5 s) against ground truth.
A third column relabels the same held-out episodes with every frame blanked (one grey value): what
the trained model scores without seeing the robot (the plan, the duration and the prompt only).

    .venv/bin/python scripts/bench_finetune.py [--train 200] [--eval 20] [--steps 600] [--method full|lora]

About 10 minutes on 2 shared CPU cores with the defaults. --work keeps the datasets, runs and labels
in a folder (a rerun there reuses the datasets and the base model's answers from its request cache).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from tread_local import __version__
from tread_local.cards import load_card
from tread_local.config import load_config
from tread_local.eval.evaluate import evaluate
from tread_local.eval.ground_truth import GROUND_TRUTH_FILE, load_ground_truth, load_truth
from tread_local.executors import relabel
from tread_local.finetune.data import ground_truth_labels
from tread_local.finetune.train import (
    METRICS_FILE,
    _read_metrics,
    load_finetune_config,
    train,
)
from tread_local.labels import EpisodeLabels, Provenance, read_labels, write_labels
from tread_local.sample_data import (
    AGENT_CAMERA,
    sample_episodes,
    write_sample_dataset,
)
from tread_local.sources import open_source
from tread_local.tiny import build_tiny

CARD = "tiny-qwen2.5-vl"
SMOKE = Path(__file__).resolve().parent.parent / "finetune" / "tiny-smoke.yaml"
TRAIN_SEED, EVAL_SEED = 101, 202  # the few-shot set is other episodes again (prompts/fewshot/default)


def make_dataset(
    root: Path, episodes: int, seed: int, max_seconds: float | None, blank: bool = False
) -> tuple[Path, float]:
    """A sample dataset (the agent camera only: the one the VLM is shown) of `episodes` episodes,
    each at most `max_seconds` long (longer ones are skipped, more generated); `blank`: every
    frame one grey value (same episodes, actions and ground truth)."""
    t0 = time.perf_counter()
    if (root / GROUND_TRUTH_FILE).is_file() and len(
        load_ground_truth(root)
    ) == episodes:  # --work: made by an earlier run
        return root, 0.0
    kept: list[Any] = []
    n = episodes
    while len(kept) < episodes:
        made = sample_episodes(episodes=n, seed=seed, fps=10, cameras=(AGENT_CAMERA,))
        kept = [e for e in made if max_seconds is None or e.duration <= max_seconds][:episodes]
        n *= 2
    if blank:
        kept = [dataclasses.replace(e, frames={k: np.full_like(v, 128) for k, v in e.frames.items()}) for e in kept]
    write_sample_dataset(root, kept)
    return root, time.perf_counter() - t0


def run_yaml(work: Path, few_shot: bool) -> Path:
    """The run config both training and relabelling render stage 2 with; without few-shot
    examples the prompt holds one video instead of four (a random tiny model cannot use them)."""
    path = work / "run.yaml"
    if few_shot:
        path.write_text("dataset: .\n")
    else:
        (work / "no-fewshot.yaml").write_text("dataset: .\nexamples: []\n")
        path.write_text(f"dataset: .\nsegment:\n  few_shot: {work / 'no-fewshot.yaml'}\n")
    return path


def truth_plan_labels(dataset: Path, card_name: str) -> dict[int, EpisodeLabels]:
    """Pending records with stage 1 done from the ground truth (its plan), so the segment stage
    runs on the true plan and nothing else."""
    card = load_card(card_name)
    provenance = Provenance(
        card="ground-truth",
        weights="ground_truth.jsonl",
        backend="ground-truth",
        prompt_sha256="",
        sampling=card.sampling,
        tread_version=__version__,
    )
    records = {}
    for index, gt in load_ground_truth(dataset).items():
        fps = gt.segments[-1].end_frame / gt.segments[-1].end_s
        records[index] = EpisodeLabels(
            episode_index=index,
            instruction=gt.instruction,
            fps=round(fps, 6),
            length=gt.length,
            plan=gt.plan,
            provenance={"decompose": provenance},
        )
    return records


def relabel_segment(
    run: Path, dataset: Path, out: Path, threads: int, batch_size: int, **model: str
) -> tuple[dict, float, int, int]:
    """Stage 2 of `dataset` given the true plan, greedy, transformers backend; the eval record
    (boundary metrics vs ground truth), the stage's seconds, how many episodes failed it and how
    many had their first answer rejected (asked again, sampled)."""
    out.mkdir(parents=True, exist_ok=True)
    write_labels(out / "labels.jsonl", truth_plan_labels(dataset, model.get("card", CARD)))
    overrides = {
        "dataset": str(dataset),
        "output": str(out),
        "in_flight": 8,
        "sampling.temperature": 0.0,
        "backend.name": "transformers",
        "backend.options": {"threads": threads, "batch_size": batch_size},
    }
    cfg = load_config(run, {**overrides, **{f"model.{k}": v for k, v in model.items()}})
    t0 = time.perf_counter()
    relabel(cfg, ["segment"], console=Console(stderr=True, quiet=True), export=False)
    seconds = time.perf_counter() - t0
    records = read_labels(out / "labels.jsonl")
    failed = sum(r.status == "failed" for r in records.values())
    retried = sum("segment" in r.retried for r in records.values())
    for rec in records.values():  # stage 3 is not run: count the segmented episodes as done for the evaluation
        if rec.status == "pending" and rec.segments:
            rec.status = "done"
    episodes = {ep.index: ep for ep in open_source(dataset).episodes(None, out)}
    record = evaluate(
        records,
        load_truth(dataset),
        lambda i: episodes[i].arrays(),
        min_segment_s=cfg.segment.min_segment_s,
        window_s=cfg.refine.window_s,
        encode=None,
    )
    return record, seconds, failed, retried


def fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def loss_summary(metrics: list[dict]) -> list[tuple[str, str]]:
    steps = [m for m in metrics if "loss" in m]
    evals = [m for m in metrics if "eval_loss" in m]
    n = len(steps)
    w = max(1, n // 10)
    rows = []
    for at in sorted({0, n // 4, n // 2, 3 * n // 4, n - w}):
        window = steps[at : at + w]
        rows.append(
            (
                f"train loss, steps {window[0]['step']}-{window[-1]['step']} (mean)",
                f"{statistics.fmean(m['loss'] for m in window):.4f}",
            )
        )
    rows += [(f"eval loss (held-out train split), step {m['step']}", f"{m['eval_loss']:.4f}") for m in evals]
    rows.append(("seconds per optimiser step (median)", f"{statistics.median(m['seconds'] for m in steps):.2f}"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", type=int, default=200, help="training episodes")
    ap.add_argument("--eval", type=int, default=20, help="held-out episodes (other seed, never trained on)")
    ap.add_argument(
        "--max-seconds",
        type=float,
        default=9.0,
        help="skip generated episodes longer than this (9: drops the two-object task's 13-14 s episodes)",
    )
    ap.add_argument(
        "--method",
        choices=["lora", "full"],
        default="full",
        help="full (default): every language-model weight, vision tower frozen; lora: adapters on the language "
        "model, which on the random tiny base cannot get its loss below ~10.9 (the frozen random tied "
        "embedding and final norm cap every logit near 1.3)",
    )
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--grad-accum", type=int, default=1)
    ap.add_argument("--lr", type=float, default=None, help="default: 1e-2 for lora, 2e-3 for full")
    ap.add_argument("--rank", type=int, default=16, help="LoRA rank (alpha = 2 x rank)")
    ap.add_argument("--few-shot", action="store_true", help="keep the default few-shot examples in the stage-2 prompt")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (2 at most on a shared 2-core box)")
    ap.add_argument("--work", type=Path, default=None, help="keep everything here (default: a temporary folder)")
    args = ap.parse_args()
    torch.set_num_threads(min(args.threads, 2))
    console = Console(width=120)
    card = load_card(CARD)
    build_tiny(Path(card.weights_path()))
    lr = args.lr or (1e-2 if args.method == "lora" else 2e-3)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        train_root, train_s = make_dataset(work / "train", args.train, TRAIN_SEED, args.max_seconds)
        eval_root, eval_s = make_dataset(work / "heldout", args.eval, EVAL_SEED, args.max_seconds)
        blank_root, _ = make_dataset(work / "heldout-blank", args.eval, EVAL_SEED, args.max_seconds, blank=True)
        console.print(
            f"sample data: {args.train} train episodes in {train_s:.0f} s, {args.eval} held-out in {eval_s:.0f} s"
        )
        run = run_yaml(work, args.few_shot)
        labels = train_root.with_name("train.tread") / "labels.jsonl"
        write_labels(labels, ground_truth_labels(train_root))

        overrides: dict[str, Any] = {
            "data.dataset": str(train_root),
            "data.run_config": str(run),
            "data.stages": ["segment"],
            "data.eval_fraction": 0.05,
            "lora.r": args.rank,
            "lora.alpha": 2.0 * args.rank,
            "train.steps": args.steps,
            "train.batch_size": args.batch_size,
            "train.grad_accum": args.grad_accum,
            "train.lr": lr,
            "train.warmup_steps": max(1, args.steps // 20),
            "train.schedule": "cosine",
            "train.threads": min(args.threads, 2),
            "train.eval_every": max(1, args.steps // 4),
            "train.save_every": None,
        }
        if args.method == "full":
            overrides["train.method"] = "full"
        cfg = load_finetune_config(SMOKE, overrides)
        t0 = time.perf_counter()
        every = max(1, args.steps // 10)

        def log(line: str) -> None:  # every tenth step's loss, every evaluation, everything else
            step = line.split()[1].rstrip(":").split("/")[0] if line.startswith("step ") else None
            if step is None or "eval" in line or int(step) % every == 0 or step == "1":
                console.print(line, highlight=False)

        out = work / f"finetune-{args.method}-{args.steps}-{lr:g}"
        result = train(cfg, labels, out, log=log)
        train_seconds = time.perf_counter() - t0
        trained = {"weights": str(result.adapter)} if args.method == "full" else {"adapter": str(result.adapter)}
        del result  # frees the trained model: the backend loads the saved one

        # With --work, a rerun's base answers come from the request cache in eval-base/.
        base, base_s, base_failed, base_retried = relabel_segment(run, eval_root, work / "eval-base", args.threads, 4)
        tuned, tuned_s, tuned_failed, tuned_retried = relabel_segment(
            run, eval_root, work / f"eval-{out.name}", args.threads, 4, **trained
        )
        blind, blind_s, blind_failed, blind_retried = relabel_segment(
            run, blank_root, work / f"eval-blank-{out.name}", args.threads, 4, **trained
        )
        metrics = _read_metrics(out / METRICS_FILE)
        examples = sum(1 for m in metrics if "loss" in m) * args.batch_size * args.grad_accum

    total = time.perf_counter() - started
    b, t, z = base["methods"], tuned["methods"], blind["methods"]
    table = Table(
        title=f"bench_finetune: stage 2 on {args.eval} held-out sample episodes, true plan, greedy, tiny model "
        f"({args.method})"
    )
    table.add_column("metric")
    for name in ("base (random)", f"trained ({args.method})", "trained, blank video", "uniform@true (oracle count)"):
        table.add_column(name, justify="right")
    columns = (b["vlm"], t["vlm"], z["vlm"], t["uniform@true"])

    def metric(name: str, get: Any, spec: str) -> tuple[str, ...]:
        return (name, *(fmt(get(c), spec) for c in columns))

    rows = [
        (
            "episodes segmented (failed)",
            *(
                f"{c['episodes']} ({f})"
                for c, f in zip(columns[:3], (base_failed, tuned_failed, blind_failed), strict=True)
            ),
            "-",
        ),
        ("first answers rejected (asked again)", str(base_retried), str(tuned_retried), str(blind_retried), "-"),
        metric("boundary error, frames", lambda c: c["boundary_error_frames"], ".2f"),
        metric("boundary error, s", lambda c: c["boundary_error_s"], ".3f"),
        metric("F1@0.5 s", lambda c: c["f1"]["0.5"], ".3f"),
        metric("F1@1 s", lambda c: c["f1"]["1"], ".3f"),
        metric("mean IoU", lambda c: c["iou"], ".3f"),
        (
            f"stage-2 seconds ({args.eval} eps; 0: from the request cache of an earlier --work run)",
            f"{base_s:.0f}",
            f"{tuned_s:.0f}",
            f"{blind_s:.0f}",
            "-",
        ),
    ]
    for row in rows:
        table.add_row(*row)
    console.print(table)
    settings = Table(title="training")
    settings.add_column("setting")
    settings.add_column("value", justify="right")
    for row in [
        (
            "method",
            args.method
            + ("" if args.method == "full" else f" (r={args.rank}, alpha={2 * args.rank}, all LM linear layers)"),
        ),
        ("model", "tiny-qwen2.5-vl (text hidden 64, 2 layers; vision frozen)"),
        ("steps x batch x accum", f"{args.steps} x {args.batch_size} x {args.grad_accum} = {examples} examples"),
        ("lr (cosine, 5% warm-up)", f"{lr:g}"),
        *loss_summary(metrics),
        ("training seconds (incl. example building)", f"{train_seconds:.0f}"),
        ("whole benchmark seconds", f"{total:.0f}"),
    ]:
        settings.add_row(*row)
    console.print(settings)


if __name__ == "__main__":
    main()
