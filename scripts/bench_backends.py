"""Benchmark the vLLM backends on the sample data with the tiny model (prints numbers; asserts nothing).

Side by side, in one run: (a) one request at a time against a vLLM server, (b) the runner's
concurrent path against the same server, (c) the in-process engine: episodes/s, requests/s,
prompt tokens per episode and how many of them vLLM's prefix cache served. Then prompt tokens
per episode for stage 2's native video input versus the same frames tiled into timestamped
contact-sheet images (segment.input: sheets, the approach of LeRobot's annotation pipeline), for the
tiny, 3B and 7B cards' pixel budgets (`--sheets-only`: that table alone, no engine started).

With --prefix-cache, only stage 2's prefix cache instead: for the server and for the in-process
engine, vLLM's prefix caching off and on (its default), stage 2 alone (after stage 1, with the
cache reset), one request at a time: prompt tokens per episode, how many the prefix cache served
(the answers' usage), and vLLM's own prefix-cache counters over those requests (the server's
/metrics, the engine's LLM.get_metrics()).

    .venv/bin/python scripts/bench_backends.py [--episodes 8] [--concurrency 8] [--prefix-cache]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from tread_local.backends.options import VllmOptions
from tread_local.backends.vllm_engine import VllmBackend
from tread_local.backends.vllm_server import start_server
from tread_local.cards import ModelCard, load_card
from tread_local.config import SheetSettings, load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import STAGES, EpisodeLabels, Stage, read_labels
from tread_local.sample_data import generate_sample_dataset
from tread_local.sheets import episode_sheets
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.tiny import build_tiny
from tread_local.video import episode_video

CARD = "tiny-qwen2.5-vl"
# vLLM's prefix-cache counters, in tokens (the server's /metrics adds _total to each name).
PREFIX_METRICS = ("vllm:prefix_cache_queries", "vllm:prefix_cache_hits")


def on_cpu() -> bool:
    import torch

    return not torch.cuda.is_available()


def timed_run(
    dataset: Path,
    out: Path,
    backend: dict,
    in_flight: int,
    engine: VllmBackend | None = None,
    stages: Sequence[Stage] = STAGES,
) -> tuple[float, dict[int, EpisodeLabels]]:
    cfg = load_config(None, {"dataset": str(dataset), "output": str(out), "in_flight": in_flight, "backend": backend})
    quiet = Console(stderr=True, quiet=True)
    summary = relabel(cfg, stages, console=quiet, make_backend=None if engine is None else lend(engine), export=False)
    return summary.total.seconds, read_labels(cfg.output_dir / "labels.jsonl")


def row(name: str, seconds: float, labels: dict[int, EpisodeLabels]) -> list[str]:
    n = len(labels)
    usage = [r.usage[s] for r in labels.values() for s in STAGES if s in r.usage]
    requests = sum(u.requests for u in usage)
    prompt, cached = sum(u.prompt_tokens for u in usage), sum(u.cached_tokens for u in usage)
    seg = [r.usage["segment"] for r in labels.values() if "segment" in r.usage]
    seg_prompt, seg_cached = sum(u.prompt_tokens for u in seg), sum(u.cached_tokens for u in seg)
    done = sum(r.status == "done" for r in labels.values())
    return [
        name,
        f"{done}/{n}",
        f"{seconds:.1f}",
        f"{n / seconds:.2f}",
        f"{requests / seconds:.2f}",
        f"{prompt / n:.0f}",
        f"{cached / n:.0f} ({cached / max(prompt, 1):.0%})",
        f"{seg_cached / n:.0f} of {seg_prompt / n:.0f}",
    ]


def video_vs_sheets(dataset: Path, weights: str) -> Table:
    """Stage 2's vision tokens of each sample episode shown as the card's video and as contact sheets
    (tread_local.sheets, segment.sheets' defaults), as Qwen2.5-VL's processor counts them."""
    from transformers import AutoProcessor

    from tread_local.backends.qwen_inputs import pixel_size

    processor = AutoProcessor.from_pretrained(weights, local_files_only=True)
    merge = processor.image_processor.merge_size**2
    table = Table(title="stage 2 vision tokens per episode: native video vs timestamped contact sheets")
    for col in ("card budget", "frames/ep", "video tok/ep", "sheet frames/ep", "sheets/ep", "sheet tok/ep", "ratio"):
        table.add_column(col, justify="right")
    episodes = open_lerobot_v3(dataset)
    settings = SheetSettings()
    for card in (load_card(CARD), load_card("qwen2.5-vl-3b-instruct"), load_card("qwen2.5-vl-7b-instruct")):
        frames_n = video_tok = sheet_frames = sheets_n = sheet_tok = 0
        for ep in episodes:
            video, _ = episode_video(ep, ep.cameras[0], card.video)
            grid = processor.video_processor(
                videos=[video.frames], size=pixel_size(card.video.pixels), do_sample_frames=False, return_tensors="np"
            )
            video_tok += int(np.prod(grid["video_grid_thw"], axis=1).sum()) // merge
            sheets, sampling = episode_sheets(ep, ep.cameras[0], settings)
            grid = processor.image_processor(
                images=[s.pixels for s in sheets], size=pixel_size(card.image), return_tensors="np"
            )
            sheet_tok += int(np.prod(grid["image_grid_thw"], axis=1).sum()) // merge
            frames_n, sheet_frames, sheets_n = (
                frames_n + len(video.frames),
                sheet_frames + sampling.frames,
                sheets_n + len(sheets),
            )
        n = len(episodes)
        table.add_row(
            card.name,
            f"{frames_n / n:.1f}",
            f"{video_tok / n:.0f}",
            f"{sheet_frames / n:.1f}",
            f"{sheets_n / n:.1f}",
            f"{sheet_tok / n:.0f}",
            f"{sheet_tok / video_tok:.2f}",
        )
    return table


def reset_prefix_cache(url: str) -> None:
    request = urllib.request.Request(url.removesuffix("/v1") + "/reset_prefix_cache", method="POST")
    with urllib.request.urlopen(request, timeout=30):
        pass


def server_metrics(url: str) -> dict[str, float]:
    """PREFIX_METRICS summed over the server's /metrics lines (name{labels} value)."""
    with urllib.request.urlopen(url.removesuffix("/v1") + "/metrics", timeout=30) as response:
        text = response.read().decode()
    totals = dict.fromkeys(PREFIX_METRICS, 0.0)
    for line in text.splitlines():
        name = line.split("{")[0].split(" ")[0].removesuffix("_total")
        if name in totals:
            totals[name] += float(line.rsplit(" ", 1)[1])
    return totals


def engine_metrics(engine: VllmBackend) -> dict[str, float]:
    """PREFIX_METRICS from LLM.get_metrics() (the engine needs disable_log_stats=False)."""
    totals = dict.fromkeys(PREFIX_METRICS, 0.0)
    for metric in engine._llm.get_metrics():
        if metric.name in totals:
            totals[metric.name] += metric.value
    return totals


def stage2_alone(
    dataset: Path,
    out: Path,
    backend: dict,
    engine: VllmBackend | None,
    reset: Callable[[], None],
    metrics: Callable[[], dict[str, float]],
) -> tuple[dict[int, EpisodeLabels], dict[str, float]]:
    """Stage 1, then the prefix cache reset, then stage 2 one request at a time: its labels and the
    PREFIX_METRICS it added."""
    timed_run(dataset, out, backend, in_flight=1, engine=engine, stages=("decompose",))
    reset()
    before = metrics()
    _, labels = timed_run(dataset, out, backend, in_flight=1, engine=engine, stages=("segment",))
    time.sleep(1)  # the server records its stats after it answers
    after = metrics()
    return labels, {name: after[name] - before[name] for name in PREFIX_METRICS}


def prefix_cache(dataset: Path, tmp: Path, card: ModelCard, port: int, console: Console) -> None:
    """Stage 2's prefix cache off ("before") and on ("after", vLLM's default), per path: per episode
    prompt tokens, cached (served by the prefix cache) and computed, then the totals with vLLM's counters."""
    cpu_args = ["--enforce-eager", "--distributed-executor-backend", "uni"] if on_cpu() else []
    cpu_options = {"enforce_eager": True, "distributed_executor_backend": "uni"} if on_cpu() else {}
    os.environ["VLLM_SERVER_DEV_MODE"] = "1"  # for /reset_prefix_cache
    runs: dict[tuple[str, str], tuple[dict[int, EpisodeLabels], dict[str, float]]] = {}
    for condition, on in (("off", False), ("on", True)):
        flags = [] if on else ["--no-enable-prefix-caching"]
        server = start_server(card, port=port, extra_args=cpu_args + flags, log=tmp / f"server-{condition}.log")
        try:
            backend = {"name": "openai", "options": {"url": server.url, "concurrency": 1}}
            runs["server", condition] = stage2_alone(
                dataset,
                tmp / f"server-{condition}",
                backend,
                None,
                lambda url=server.url: reset_prefix_cache(url),
                lambda url=server.url: server_metrics(url),
            )
        finally:
            server.stop()
        engine = VllmBackend(
            card,
            VllmOptions(enable_prefix_caching=on, engine_args={"disable_log_stats": False}, **cpu_options),
        )
        try:
            runs["engine", condition] = stage2_alone(
                dataset,
                tmp / f"engine-{condition}",
                {"name": "vllm"},
                engine,
                engine._llm.reset_prefix_cache,
                lambda engine=engine: engine_metrics(engine),
            )
        finally:
            engine.close()
    for path in ("server", "engine"):
        table = Table(title=f"stage 2 per episode, {path}: prompt tokens, cached by vLLM's prefix cache, computed")
        for col in ("episode", "requests", "prompt tok", "off: cached", "off: computed", "on: cached", "on: computed"):
            table.add_column(col, justify="right")
        off, on = runs[path, "off"][0], runs[path, "on"][0]
        for index in sorted(on):
            a, b = off[index].usage.get("segment"), on[index].usage.get("segment")
            if a is None or b is None:
                table.add_row(str(index), "-", "-", "-", "-", "-", "-")
                continue
            prompt = "" if a.prompt_tokens == b.prompt_tokens else f" / {a.prompt_tokens}"
            table.add_row(
                str(index),
                f"{b.requests}",
                f"{b.prompt_tokens}{prompt}",
                f"{a.cached_tokens}",
                f"{a.prompt_tokens - a.cached_tokens}",
                f"{b.cached_tokens}",
                f"{b.prompt_tokens - b.cached_tokens}",
            )
        console.print(table)
    table = Table(title="stage 2 totals: the answers' usage and vLLM's prefix-cache counters over stage 2's requests")
    for col in (
        "path",
        "prefix caching",
        "prompt tok",
        "cached tok",
        "computed tok",
        PREFIX_METRICS[0],
        PREFIX_METRICS[1],
        "hit rate",
    ):
        table.add_column(col, justify="right" if col not in ("path", "prefix caching") else "left")
    for (path, condition), (labels, counters) in runs.items():
        seg = [r.usage["segment"] for r in labels.values() if "segment" in r.usage]
        prompt, cached = sum(u.prompt_tokens for u in seg), sum(u.cached_tokens for u in seg)
        queries, hits = counters[PREFIX_METRICS[0]], counters[PREFIX_METRICS[1]]
        table.add_row(
            path,
            condition,
            f"{prompt}",
            f"{cached}",
            f"{prompt - cached}",
            f"{queries:.0f}",
            f"{hits:.0f}",
            f"{hits / queries:.1%}" if queries else "-",
        )
    console.print(table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--concurrency", type=int, default=8, help="requests in flight and per runner batch in (b)")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--sheets-only", action="store_true", help="only the video vs contact sheets token table")
    ap.add_argument("--prefix-cache", action="store_true", help="only stage 2's prefix cache: off vs on")
    args = ap.parse_args()
    console = Console(width=200)
    card = load_card(CARD)
    build_tiny(Path(card.weights_path()))
    if args.sheets_only or args.prefix_cache:
        with tempfile.TemporaryDirectory() as tmp:
            dataset = generate_sample_dataset(Path(tmp) / "sample", episodes=args.episodes)
            if args.sheets_only:
                console.print(video_vs_sheets(dataset, card.weights_path()))
            else:
                prefix_cache(dataset, Path(tmp), card, args.port, console)
        return
    cpu_args = ["--enforce-eager", "--distributed-executor-backend", "uni"] if on_cpu() else []
    table = Table(title=f"bench_backends: {args.episodes} sample episodes, tiny model, {'CPU' if on_cpu() else 'GPU'}")
    for col in (
        "path",
        "done",
        "stages s",
        "episodes/s",
        "requests/s",
        "prompt tok/ep",
        "cached tok/ep",
        "stage-2 cached/ep",
    ):
        table.add_column(col, justify="right" if col != "path" else "left")
    with tempfile.TemporaryDirectory() as tmp:
        dataset = generate_sample_dataset(Path(tmp) / "sample", episodes=args.episodes)
        log = Path(tmp) / "server.log"
        os.environ["VLLM_SERVER_DEV_MODE"] = "1"  # for /reset_prefix_cache: each path starts cold
        t0 = time.perf_counter()
        server = start_server(card, port=args.port, extra_args=cpu_args, log=log)
        console.print(f"server ready in {time.perf_counter() - t0:.1f} s")
        try:
            one = {"name": "openai", "options": {"url": server.url, "concurrency": 1}}
            seconds, labels = timed_run(dataset, Path(tmp) / "a", one, in_flight=1)
            table.add_row(*row("(a) server, 1 request at a time", seconds, labels))
            reset_prefix_cache(server.url)
            many = {"name": "openai", "options": {"url": server.url, "concurrency": args.concurrency}}
            seconds, labels = timed_run(dataset, Path(tmp) / "b", many, in_flight=args.concurrency)
            table.add_row(*row(f"(b) server, {args.concurrency} in flight", seconds, labels))
        finally:
            server.stop()
        t0 = time.perf_counter()
        engine = VllmBackend(
            card, VllmOptions(enforce_eager=True, distributed_executor_backend="uni") if on_cpu() else VllmOptions()
        )
        console.print(f"in-process engine ready in {time.perf_counter() - t0:.1f} s")
        try:
            seconds, labels = timed_run(
                dataset, Path(tmp) / "c", {"name": "vllm"}, in_flight=args.concurrency, engine=engine
            )
            table.add_row(*row(f"(c) in-process engine, {args.concurrency} in flight", seconds, labels))
        finally:
            engine.close()
        console.print(table)
        console.print(video_vs_sheets(dataset, card.weights_path()))


if __name__ == "__main__":
    main()
