"""The run spine at scale: the streaming runner beside the runner it replaced, on the same machine
in one run (prints numbers; asserts nothing).

    .venv/bin/python scripts/bench_scale.py [--sizes 100,1000,10000] [--baseline-sizes 100,1000]
        [--sim-episodes 1000] [--source-episodes 40] [--baseline REV]

The old runner comes from git (`--baseline`, default the last commit before the streaming runner)
in a temporary worktree; every measured run is a fresh process importing one of the two trees.
Datasets of N episodes are made in seconds from `--source-episodes` generated sample episodes, by
pointing N episodes at their video files and rows (what D_A does), each with its own instruction,
so that no episode's requests repeat another's (the request cache makes nothing free).

Engines, all answering each request with tread_local.schemas.simplest_answer (the dry run's
answer: 3 sub-tasks per episode, 5 requests):
  instant  in the runner's process, at once (the pipeline's own cost)
  server   an OpenAI-compatible server on 127.0.0.1 in another process, answering at once
  sim      a simulated engine of 64 slots, each request holding one for 0.5 s: the share of its
           capacity the runner keeps busy (its own count), beside what the run reports
Measured per run: wall time; the stages' time (the old runner: its stage seconds; the new one: its
streaming time), both without the engine's start; the export's time; peak RSS of the runner's
process and of its whole process tree (its preparation workers included; sampled every 0.2 s);
label bytes written (everything handed to the labels writers: the old runner's rewrites of
labels.jsonl, the new one's journal lines and compactions).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from fresh_process import child_requested, run_child, serve_child

REPO = Path(__file__).resolve().parent.parent
BASELINE = "ce41cca"  # main before the streaming runner (batch by batch, stage by stage)
SIM_SLOTS, SIM_LATENCY_S = 64, 0.5


# ---- the measured run, in a child process -----------------------------------------------------


def _texts(messages) -> list[str]:  # either tree's Message
    return [part for message in messages for part in message.content if isinstance(part, str)]


def _cpu_probe() -> float:
    """Seconds of a fixed pure-Python loop: this machine's speed now (a shared VM's varies)."""
    t0 = time.process_time()
    total = 0
    for i in range(5_000_000):
        total += i
    return time.process_time() - t0


def _tree_rss_mb(root: int) -> float:
    """VmRSS of `root` and all its descendants, MB."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parents[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
    tree, frontier = {root}, [root]
    while frontier:
        frontier = [pid for pid, parent in parents.items() if parent in frontier and pid not in tree]
        tree.update(frontier)
    total = 0
    for pid in tree:
        with contextlib.suppress(OSError, StopIteration):
            total += int(
                next(
                    line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("VmRSS")
                ).split()[1]
            )
    return total / 1024


class _RssSampler(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak, self.stopped = 0.0, threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(0.2):
            self.peak = max(self.peak, _tree_rss_mb(os.getpid()))


def _child(spec: dict) -> dict:
    """One run: the tree's tread_local (sys.path[0]) over the dataset with the engine; its numbers."""
    import resource

    from rich.console import Console

    import tread_local

    assert Path(tread_local.__file__).is_relative_to(spec["tree"]), (
        f"imported {tread_local.__file__}, not {spec['tree']}"
    )
    from tread_local.config import load_config

    new = (Path(spec["tree"]) / "tread_local" / "engine.py").exists()
    written = {"bytes": 0}
    engine = spec["engine"]
    overrides = {"dataset": spec["dataset"], "output": spec["out"]}
    if engine == "server":
        overrides["backend"] = {"name": "openai", "options": {"url": spec["url"], "concurrency": spec["concurrency"]}}
    busy = {"seconds": 0.0, "first": None, "last": None}
    if new:
        from tread_local import labels
        from tread_local.backends.dryrun import DryRunBackend
        from tread_local.backends.options import DryRunOptions
        from tread_local.cards import load_card
        from tread_local.executors import relabel
        from tread_local.executors.plan import lend

        append, compact = labels.LabelStore.append, labels.LabelStore.compact

        def counted_append(self, record):
            written["bytes"] += len(record.model_dump_json()) + 1
            append(self, record)

        def counted_compact(self):
            journalled = self.journal.exists()
            compact(self)
            if journalled and self.path.exists():
                written["bytes"] += self.path.stat().st_size

        labels.LabelStore.append, labels.LabelStore.compact = counted_append, counted_compact
        overrides["in_flight"] = spec["in_flight"]
        backend = None
        if engine in ("instant", "sim"):
            sim = DryRunOptions(latency_s=SIM_LATENCY_S, slots=SIM_SLOTS) if engine == "sim" else DryRunOptions()
            backend = DryRunBackend(load_card("tiny-qwen2.5-vl"), sim)
        config = load_config(None, overrides)
        sampler = _RssSampler()
        sampler.start()
        t0 = time.perf_counter()
        quiet = Console(stderr=True, quiet=True)
        summary = relabel(config, console=quiet, make_backend=None if backend is None else lend(backend))
        wall = time.perf_counter() - t0
        stages, reported = summary.total.seconds, summary.total.utilisation
        if engine == "sim":
            busy = {"seconds": backend.busy_seconds, "first": backend.first_start, "last": backend.last_end}
            backend.close()
        export = summary.export_seconds
    else:
        from tread_local import runner as old_runner
        from tread_local.backends.base import Backend
        from tread_local.query import Answer

        schemas = _load_new_schemas()
        write_labels = old_runner.write_labels

        def counted_write(path, records):
            write_labels(path, records)
            written["bytes"] += Path(path).stat().st_size

        old_runner.write_labels = counted_write

        class OldFake(Backend):
            """The old interface's batch call, answered as the dry run answers; `sim`: in waves of
            SIM_SLOTS requests of SIM_LATENCY_S each."""

            name = "fake"

            def generate(self, requests, *, on_answer=None):
                t = time.perf_counter()
                if engine == "sim":
                    busy["first"] = busy["first"] if busy["first"] is not None else time.monotonic()
                    time.sleep(SIM_LATENCY_S * math.ceil(len(requests) / SIM_SLOTS))
                    busy["seconds"] += SIM_LATENCY_S * len(requests)
                    busy["last"] = time.monotonic()
                seconds = (time.perf_counter() - t) / max(len(requests), 1)
                answers = [
                    Answer(r.id, schemas.simplest_answer(r.schema, _texts(r.messages)), 1, 1, seconds) for r in requests
                ]
                for i, answer in enumerate(answers):
                    if on_answer:
                        on_answer(i, answer)
                return answers

        overrides["batch_size"] = spec["batch_size"]
        config = load_config(None, overrides)
        runner = old_runner.Runner(
            config, Console(stderr=True, quiet=True), backend=None if engine == "server" else OldFake()
        )
        sampler = _RssSampler()
        sampler.start()
        t0 = time.perf_counter()
        summary = runner.run()
        wall = time.perf_counter() - t0
        runner.close()
        stages, reported = sum(summary.stage_seconds.values()), summary.total.utilisation
        export = wall - stages - summary.backend_load_seconds
    sampler.stopped.set()
    sampler.join()
    true = None
    if engine == "sim" and busy["first"] is not None:
        true = busy["seconds"] / (SIM_SLOTS * (busy["last"] - busy["first"]))
    return {
        "episodes": summary.episodes,
        "done": summary.done,
        "segments": summary.segments,
        "wall": wall,
        "stages": stages,
        "export": export,
        "rss_main_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_tree_mb": max(sampler.peak, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "label_bytes": written["bytes"],
        "reported_utilisation": reported,
        "true_utilisation": true,
    }


def _load_new_schemas():
    """This tree's tread_local/schemas.py (pydantic only), for the old tree's fake engine: both runners get the
    same answers."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("new_schemas", REPO / "tread_local" / "schemas.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- the fake server, in a process of its own ---------------------------------------------------


class _Answering(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def setup(self) -> None:
        super().setup()
        # Headers and body go out in two writes: without this, Nagle's algorithm and the client's
        # delayed ACK hold every answer back ~40 ms (real servers, uvicorn's included, set it too).
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, *args: object) -> None:
        pass

    def _send(self, body: dict) -> None:
        data = json.dumps(body).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:  # /v1/models
        self._send(
            {
                "object": "list",
                "data": [{"id": "tiny-qwen2.5-vl", "object": "model", "created": 0, "owned_by": "bench"}],
            }
        )

    def do_POST(self) -> None:  # /v1/chat/completions: the request's own schema, answered at once
        from tread_local.schemas import simplest_answer

        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.received += int(self.headers["Content-Length"])
        texts = [
            m["content"]
            if isinstance(m["content"], str)
            else "".join(p.get("text", "") for p in m["content"] if p["type"] == "text")
            for m in body["messages"]
        ]
        content = simplest_answer(body["response_format"]["json_schema"]["schema"], [t for t in texts if t])
        self._send(
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": body["model"],
                "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
                ],
            }
        )


def _serve(port_file: str) -> None:
    http = ThreadingHTTPServer(("127.0.0.1", 0), _Answering)
    http.received = 0
    Path(port_file).write_text(str(http.server_port))
    http.serve_forever()


# ---- the driver ------------------------------------------------------------------------------


def _big_dataset(source: Path, root: Path, n: int) -> Path:
    """N episodes pointing at the source's videos and rows, episode i at source episode i mod len."""
    from tread_local.formats.lerobot_v3 import (
        LeRobotV3Dataset,
        SubEpisode,
        write_subepisodes,
    )

    if (root / "meta" / "info.json").exists():
        return root
    metas = LeRobotV3Dataset(source).episodes
    items = [
        SubEpisode(m.index, 0, m.length, f"{m.tasks[0]} (take {i})")
        for i, m in ((i, metas[i % len(metas)]) for i in range(n))
    ]
    write_subepisodes(source, root, items, video_mode="symlink")
    return root


def _measure(tree: Path, spec: dict) -> dict:
    """One run in a fresh process importing `tree`'s tread_local (this script, `--child`)."""
    shutil.rmtree(spec["out"], ignore_errors=True)
    spec_file = Path(spec["out"] + ".json")
    spec_file.write_text(json.dumps(spec | {"tree": str(tree)}))
    result = run_child(__file__, spec_file, pythonpath=tree, cwd=tree, what=f"run {spec}")
    shutil.rmtree(spec["out"], ignore_errors=True)
    spec_file.unlink()
    return result


def main() -> None:
    if child_requested():
        serve_child(_child)
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,1000,10000", help="episode counts for the new runner")
    ap.add_argument(
        "--baseline-sizes", default="100,1000", help="episode counts for the old runner (10,000 takes hours)"
    )
    ap.add_argument("--sim-episodes", type=int, default=1000)
    ap.add_argument("--source-episodes", type=int, default=40)
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--in-flight", type=int, default=SIM_SLOTS, help="the new runner's in_flight")
    ap.add_argument("--batch-size", type=int, default=8, help="the old runner's batch_size (its default)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the datasets (default: a temporary one)")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from rich.console import Console
    from rich.table import Table

    from tread_local.sample_data import generate_sample_dataset

    probe = _cpu_probe()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    work.mkdir(parents=True, exist_ok=True)
    base_tree = work / f"baseline-{args.baseline}"
    if not base_tree.exists():
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(base_tree), args.baseline],
            check=True,
            capture_output=True,
        )
    source = work / "source"
    if not (source / "meta" / "info.json").exists():
        generate_sample_dataset(source, episodes=args.source_episodes)
    port_file = work / "port"
    port_file.unlink(missing_ok=True)
    server = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import sys; sys.path[:0] = [{str(REPO)!r}, {str(REPO / 'scripts')!r}]; "
            f"import bench_scale; bench_scale._serve({str(port_file)!r})",
        ]
    )
    try:
        while not port_file.exists():
            time.sleep(0.1)
        url = f"http://127.0.0.1:{port_file.read_text()}/v1"
        trees = {"old": base_tree, "new": REPO}
        knobs = {"old": {"batch_size": args.batch_size}, "new": {"in_flight": args.in_flight}}
        sizes = sorted(
            {*map(int, args.sizes.split(",")), *map(int, args.baseline_sizes.split(",")), args.sim_episodes, 100}
        )
        datasets = {n: _big_dataset(source, work / f"big{n}", n) for n in sizes}
        results: dict[tuple[str, str, int], dict] = {}

        def run(which: str, engine: str, n: int) -> dict:
            spec = {
                "dataset": str(datasets[n]),
                "out": str(work / f"out-{which}-{engine}-{n}"),
                "engine": engine,
                "url": url,
                "concurrency": args.in_flight,
            } | knobs[which]
            results[(which, engine, n)] = _measure(trees[which], spec)
            r = results[(which, engine, n)]
            print(
                f"{which} {engine} N={n}: {r['stages'] / n * 1000:.1f} ms/episode stages, wall {r['wall']:.1f} s",
                flush=True,
            )
            return r

        for which in ("old", "new"):
            for engine in ("instant", "server"):
                run(which, engine, 100)
            run(which, "sim", args.sim_episodes)
        for n in map(int, args.sizes.split(",")):
            if ("new", "instant", n) not in results:
                run("new", "instant", n)
        for n in map(int, args.baseline_sizes.split(",")):
            if ("old", "instant", n) not in results:
                run("old", "instant", n)
    finally:
        server.terminate()

    console = Console(width=200)
    console.print(
        f"machine speed probe (a pure-Python loop; lower is faster): {probe:.2f} s before, {_cpu_probe():.2f} s after"
    )
    cores = len(os.sched_getaffinity(0))
    t = Table(
        title=f"pipeline cost with an instant engine, {cores} cores (ms per episode; old: batch_size "
        f"{args.batch_size}, new: in_flight {args.in_flight}; at N=100 the workers' start is a large share)"
    )
    for col in ("engine", "N", "old: stages", "new: stages", "old: whole run", "new: whole run", "speed-up (stages)"):
        t.add_column(col, justify="right")
    for which, engine, size in sorted(results, key=lambda k: (k[1] != "instant", k[2])):
        if which != "new" or engine == "sim" or ("old", engine, size) not in results:
            continue
        o, n = results[("old", engine, size)], results[("new", engine, size)]
        per = 1000 / size
        t.add_row(
            engine,
            f"{size:,}",
            f"{o['stages'] * per:.1f}",
            f"{n['stages'] * per:.1f}",
            f"{o['wall'] * per:.1f}",
            f"{n['wall'] * per:.1f}",
            f"{o['stages'] / n['stages']:.1f}x",
        )
    console.print(t)
    t = Table(
        title=f"a simulated engine of {SIM_SLOTS} slots x {SIM_LATENCY_S} s per request, {args.sim_episodes} episodes"
    )
    for col in ("runner", "episodes/s (stages)", "engine busy (its own count)", "engine busy (the run reports)"):
        t.add_column(col, justify="right")
    for which in ("old", "new"):
        r = results[(which, "sim", args.sim_episodes)]
        t.add_row(
            which,
            f"{r['episodes'] / r['stages']:.2f}",
            f"{r['true_utilisation']:.1%}",
            f"{r['reported_utilisation']:.1%}",
        )
    console.print(t)
    t = Table(title="growth with N, instant in-process engine")
    for col in (
        "runner",
        "N",
        "episodes/s (whole run)",
        "ms/episode (stages)",
        "ms/episode (export)",
        "peak RSS main MB",
        "peak RSS tree MB",
        "label bytes/episode",
        "export s",
    ):
        t.add_column(col, justify="right")
    for (which, engine, n), r in sorted(results.items(), key=lambda kv: (kv[0][0] != "old", kv[0][2])):
        if engine != "instant":
            continue
        t.add_row(
            which,
            f"{n:,}",
            f"{n / r['wall']:.1f}",
            f"{r['stages'] / n * 1000:.1f}",
            f"{r['export'] / n * 1000:.2f}",
            f"{r['rss_main_mb']:.0f}",
            f"{r['rss_tree_mb']:.0f}",
            f"{r['label_bytes'] / n:,.0f}",
            f"{r['export']:.1f}",
        )
    console.print(t)
    skipped = sorted(set(map(int, args.sizes.split(","))) - set(map(int, args.baseline_sizes.split(","))))
    if skipped:
        console.print(
            f"old runner not run at N = {', '.join(f'{n:,}' for n in skipped)} (its labels rewrite and export grow as "
            "N^2)."
        )
    console.print(json.dumps({f"{w}/{e}/{n}": r for (w, e, n), r in results.items()}))
    if args.work is None:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base_tree)], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
