"""The input copies at scale: how long the first copy of a non-v3.0 source into D takes, what the check that
keeps it costs, what D adds on disk and how much memory the copy needs, per input kind and number of episodes
(prints numbers; asserts nothing).

    .venv/bin/python scripts/bench_sources.py [--episodes 100 1000] [--kinds rlds lerobot_v21 libero_hdf5]
        [--work DIR] [--keep]

Sources of N episodes (20-30 frames each, 64 x 64 coded frames) are built with the tests' writers
(tread_local/testing/source_writers.py): RLDS with tensorflow-datasets' own writer (one shard per 100
episodes), LeRobot v2.1 with lerobot 0.3.3 (AV1 mp4s), LIBERO HDF5 as h5py writes LIBERO's layout (one file
per 50 demos, as LIBERO holds a task's demos). Building them is not measured; a built source is kept under
--work and reused.

Measured, each N in a fresh process (`--child`), through the source's Source.d_copy (what a run and `tread
export` call): the first copy into <output>/D (seconds; ms per episode, wall and CPU: the process's and its
children's user + system time, which another job on a shared machine disturbs less); the check on the
unchanged source that keeps it (seconds, the fastest of 3); the bytes D adds per episode (files hard-linked to
the source's count 0); peak RSS of the measuring process before and after the copy (RUSAGE_SELF) and of its
child processes (RUSAGE_CHILDREN: the largest of them, not their sum; RLDS converts in a TensorFlow child, the
other kinds in the process itself).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from fresh_process import child_requested, run_child, serve_child

REPO = Path(__file__).resolve().parent.parent
KINDS = ("rlds", "lerobot_v21", "libero_hdf5")
TASKS = ("put the bowl on the plate", "open the top drawer", "turn on the stove", "pick up the ketchup")
V21_CAMERAS = ("observation.images.image", "observation.images.wrist_image")
RLDS_EPISODES_PER_SHARD = 100
LIBERO_DEMOS_PER_FILE = 50
REUSE_TRIES = 3  # the reuse check is timed this many times; the fastest is shown


def lengths_of(n: int) -> list[int]:
    return [20 + (e * 7) % 11 for e in range(n)]  # 20..30 frames


# ---- the sources (not measured) ----------------------------------------------------------------------------


def build_source(kind: str, n: int, root: Path) -> tuple[Path, float]:
    """The source of `kind` with `n` episodes under `root` (built once: kept with its build time in built.json)."""
    marker = root / "built.json"
    if marker.is_file():
        built = json.loads(marker.read_text())
        return Path(built["path"]), built["seconds"]
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    from tread_local.testing import source_writers

    lengths = lengths_of(n)
    tasks = [TASKS[e % len(TASKS)] for e in range(n)]
    t0 = time.perf_counter()
    if kind == "rlds":
        shards = max(1, -(-n // RLDS_EPISODES_PER_SHARD))
        path = Path(source_writers.write_rlds(root, f"bench{n}", lengths, tasks, shards=shards)["builder"])
        (root / f"bench{n}.npz").unlink()
    elif kind == "lerobot_v21":
        numeric = ("observation.state", "action")
        path = source_writers.write_with_lerobot_033(root, V21_CAMERAS, "video", numeric, lengths, 20, tasks, None)
        (root / "episodes.npz").unlink()
        shutil.rmtree(root / "hf_datasets", ignore_errors=True)
    else:
        path = root / "libero"
        path.mkdir()
        for first in range(0, n, LIBERO_DEMOS_PER_FILE):
            demos = {d: lengths[first + d] for d in range(min(LIBERO_DEMOS_PER_FILE, n - first))}
            name = path / f"task_{first // LIBERO_DEMOS_PER_FILE:04d}_demo.hdf5"
            source_writers.write_libero(name, demos, instruction=tasks[first], tag0=first)
    seconds = time.perf_counter() - t0
    marker.write_text(json.dumps({"path": str(path), "seconds": seconds}))
    return path, seconds


# ---- the measured copy, in a child process -----------------------------------------------------------------


def _max_rss_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024  # kB on Linux


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children so far (a shared machine's wall time varies)."""
    me, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + children.ru_utime + children.ru_stime


def _child(spec: dict) -> dict:
    from tread_local.config import load_config
    from tread_local.export.datasets import _own_bytes
    from tread_local.sources import config_source

    config = load_config(None, {"dataset": spec["dataset"], "output": spec["out"]})
    source = config_source(config)
    out = config.output_dir / "D"
    files = source.files()
    before = _max_rss_mb(resource.RUSAGE_SELF), _max_rss_mb(resource.RUSAGE_CHILDREN)
    t0, cpu0 = time.perf_counter(), _cpu_s()
    copy = source.d_copy(config.output_dir, config.export.video_mode)
    first, first_cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    main_peak, child_peak = _max_rss_mb(resource.RUSAGE_SELF), _max_rss_mb(resource.RUSAGE_CHILDREN)
    reuses = []
    for _ in range(REUSE_TRIES):
        t0 = time.perf_counter()
        again = source.d_copy(config.output_dir, config.export.video_mode)
        reuses.append(time.perf_counter() - t0)
    return {
        "episodes": len(copy.source_episodes),
        "skipped": len(copy.skipped),
        "frames": copy.frames,
        "first_s": first,
        "first_cpu_s": first_cpu,
        "reuse_s": min(reuses),
        "reused": again.reused and not copy.reused,
        "d_bytes": _own_bytes(out, files),
        "source_bytes": sum(f.stat().st_size for f in files),
        "rss_before_mb": before[0],
        "rss_main_mb": main_peak,
        "rss_children_before_mb": before[1],
        "rss_children_mb": child_peak,
    }


def measure(kind: str, n: int, source: Path, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    spec = out / "spec.json"
    spec.write_text(json.dumps({"dataset": str(source), "out": str(out / "run")}))
    return run_child(__file__, spec, pythonpath=REPO, cwd=REPO, what=f"{kind} N={n}")


def main() -> None:
    if child_requested():
        serve_child(_child)
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[100, 1000], help="source sizes")
    ap.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    ap.add_argument("--work", type=Path, default=None, help="folder for the sources (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the copies (the sources are always kept in --work)")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from rich.console import Console
    from rich.table import Table

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_sources_"))
    work.mkdir(parents=True, exist_ok=True)
    results: dict[tuple[str, int], dict] = {}
    load = os.getloadavg()[0]
    for kind in args.kinds:
        for n in args.episodes:
            source, built = build_source(kind, n, work / f"{kind}-{n}")
            print(f"{kind} N={n}: source built in {built:.1f} s", flush=True)
            r = measure(kind, n, source, work / f"{kind}-{n}-out")
            if not args.keep:
                shutil.rmtree(work / f"{kind}-{n}-out", ignore_errors=True)
            results[(kind, n)] = r | {"built_s": built}
            print(
                f"{kind} N={n}: first copy {r['first_s']:.1f} s ({r['first_s'] / n * 1000:.1f} ms/episode), "
                f"CPU {r['first_cpu_s']:.1f} s, reuse check {r['reuse_s']:.3f} s",
                flush=True,
            )

    cores = len(os.sched_getaffinity(0))
    t = Table(
        title=f"the copy into D per input kind, {cores} cores, load average {load:.1f} -> {os.getloadavg()[0]:.1f} "
        "(20-30 frames of 64 x 64 per episode, 2 cameras; children: the largest child process's peak)"
    )
    columns = (
        "kind",
        "N",
        "source MB",
        "first copy s",
        "ms/episode",
        "CPU ms/episode",
        "reuse check s",
        "D KB/episode",
        "main RSS MB (before -> peak)",
        "children peak MB (before -> after)",
        "kept / skipped",
    )
    for col in columns:
        t.add_column(col, justify="right")
    for (kind, n), r in results.items():
        t.add_row(
            kind,
            f"{n:,}",
            f"{r['source_bytes'] / 1e6:.1f}",
            f"{r['first_s']:.1f}",
            f"{r['first_s'] / n * 1000:.1f}",
            f"{r['first_cpu_s'] / n * 1000:.1f}",
            f"{r['reuse_s']:.3f}",
            f"{r['d_bytes'] / n / 1e3:.1f}",
            f"{r['rss_before_mb']:.0f} -> {r['rss_main_mb']:.0f}",
            f"{r['rss_children_before_mb']:.0f} -> {r['rss_children_mb']:.0f}",
            f"{r['episodes']:,} / {r['skipped']}" + ("" if r["reused"] else " (not kept!)"),
        )
    Console(width=200).print(t)


if __name__ == "__main__":
    main()
