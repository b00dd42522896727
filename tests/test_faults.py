"""Crash safety: a real `tread relabel` is SIGKILLed at several points, each rerun resuming the last one's output
folder; the final labels and datasets must be byte for byte those of an uninterrupted run, with no stored answer
asked for again and no temporary left. The killed runs' engine is the dry run at the tiny model's pace (an answer
in 0.3 s, one at a time): what a kill can break is the runner's, the cache's and the export's, none of it the
model's, and ten tiny-model starts cost minutes. Ctrl-C is sent to a run of the tiny model itself."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.labels import journal_of, read_labels

TREAD = str(Path(sys.executable).parent / "tread")
EPISODES = 4  # in the sample dataset (conftest)
# Not compared: summary.json holds this run's timings; cache.sqlite is compared by its keys below.
VOLATILE = {"summary.json", "cache.sqlite", "cache.sqlite-wal", "cache.sqlite-shm", ".tread.lock"}


def _command(dataset: Path, out: Path, *settings: str) -> list[str]:
    """`tread relabel` on the tiny model (one torch thread), or with `settings` instead."""
    settings = settings or ("backend.options={threads: 1}",)
    return [TREAD, "relabel", "--dataset", str(dataset), "--output", str(out), "--set", "in_flight=2"] + [
        a for setting in settings for a in ("--set", setting)
    ]


def _paced(dataset: Path, out: Path) -> list[str]:
    """The dry run answering as the tiny model does on this CPU: each request 0.3 s, one at a time."""
    return _command(dataset, out, "backend.name=dryrun", "backend.options={latency_s: 0.3, slots: 1}")


def _stored(out: Path) -> int:
    try:
        with sqlite3.connect(f"file:{out / CACHE_FILE}?mode=ro", uri=True, timeout=0.05) as db:
            return db.execute("SELECT COUNT(*) FROM answers").fetchone()[0]
    except sqlite3.Error:  # not created yet, or being created
        return 0


def _finished(out: Path, stage: str) -> int:
    try:
        return sum(rec.finished(stage) for rec in read_labels(out / "labels.jsonl").values())
    except (OSError, ValueError):
        return 0


def _staged(out: Path, name: str) -> bool:
    return any(out.glob(f".{name}.tmp-*"))


def _all_journalled(out: Path) -> bool:
    """Every episode's last stage is in the labels journal, which compaction has not removed yet."""
    return journal_of(out / "labels.jsonl").exists() and _finished(out, "diversify") == EPISODES


# Each kill point: a name and a condition on the output folder, checked every millisecond or so
# from the moment the run starts; the run is killed as soon as it holds. They follow the pipeline
# in order, so the chain of reruns passes through every one.
KILL_POINTS: list[tuple[str, Callable[[Path, int], bool]]] = [
    ("while starting (before any answer)", lambda out, n0: True),
    ("decompose: first answers stored", lambda out, n0: _stored(out) > n0),
    ("decompose: more answers stored", lambda out, n0: _stored(out) > n0),
    ("segment: first episodes labelled", lambda out, n0: _finished(out, "segment") > 0),
    ("diversify: first episodes labelled", lambda out, n0: _finished(out, "diversify") > 0),
    ("labels: all journalled, being compacted", lambda out, n0: _all_journalled(out)),
    ("export: D_A being built", lambda out, n0: _staged(out, "D_A")),
    ("export: D_H being built", lambda out, n0: _staged(out, "D_H")),
]


def _run_until(cmd: list[str], out: Path, condition: Callable[[Path, int], bool] | None) -> int:
    n0 = _stored(out)
    env = os.environ | {"COLUMNS": "200"}
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    if condition is not None:
        if condition is KILL_POINTS[0][1]:
            time.sleep(1.0)  # well inside the imports
        while process.poll() is None and not condition(out, n0):
            time.sleep(0.001)
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
    output, _ = process.communicate(timeout=600)
    if process.returncode not in (0, -signal.SIGKILL):
        pytest.fail(f"tread relabel exited {process.returncode}:\n{output.decode()[-3000:]}")
    return process.returncode


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in VOLATILE
    }


def _keys(out: Path) -> set[str]:
    with sqlite3.connect(out / CACHE_FILE) as db:
        return {k for (k,) in db.execute("SELECT key FROM answers")}


def test_sigkill_at_every_point_then_rerun_gives_the_uninterrupted_outputs(sample_dataset, tmp_path):
    reference = tmp_path / "reference"
    assert _run_until(_paced(sample_dataset, reference), reference, None) == 0

    out = tmp_path / "killed"
    killed_at = []
    for name, condition in KILL_POINTS:
        if _run_until(_paced(sample_dataset, out), out, condition) == -signal.SIGKILL:
            killed_at.append(name)
    assert _run_until(_paced(sample_dataset, out), out, None) == 0

    # The kill points are reached in a real run, so most land; the ones that found the run already
    # past them are named here, and every kill point must have been hit at least this well.
    missed = [name for name, _ in KILL_POINTS if name not in killed_at]
    assert len(killed_at) >= len(KILL_POINTS) - 1, f"kills that found the run already finished: {missed}"

    assert _tree(out) == _tree(reference)  # labels.jsonl, D_A and D_H, byte for byte; no temporaries
    assert all(r.status == "done" for r in read_labels(out / "labels.jsonl").values())

    cache = RequestCache(out / CACHE_FILE)
    stats = cache.stats()
    cache.close()
    assert stats.resent == 0  # no request whose answer was stored reached the model again
    assert _keys(out) == _keys(reference)  # the same requests, answered once each
    replayed = sum(hits for _, hits, _ in stats.runs)
    sent = sum(misses for _, _, misses in stats.runs)
    lost = sent - stats.entries  # sent by a killed run, answer not stored before the kill
    # Each stage result is journalled as its last answer arrives, so few answers need replaying from
    # the cache (how many depends on where the kills land); what was in flight at a kill is lost.
    assert 0 <= lost <= 2 * len(KILL_POINTS)  # at most in_flight (2) requests at the engine per kill
    print(
        f"kills landed {len(killed_at)}/{len(KILL_POINTS)}, answers replayed from cache {replayed}, "
        f"requests sent {sent} for {stats.entries} answers ({lost} lost in flight)"
    )


def test_ctrl_c_stops_the_run_with_one_line_and_the_same_command_resumes(sample_dataset, tiny_model, tmp_path):
    """Ctrl-C in a terminal: SIGINT to the whole process group, the preparation workers included."""
    out = tmp_path / "out"
    env = os.environ | {"COLUMNS": "200"}
    cmd = [*_command(sample_dataset, out), "--set", "episodes=[0, 1]"]
    process = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
        # as from a terminal: a shell that started this suite in the background left SIGINT ignored, which children
        # inherit (Python then never raises KeyboardInterrupt)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    while process.poll() is None and _stored(out) == 0:
        time.sleep(0.01)
    assert process.poll() is None, "the run ended before its first answer was stored"
    os.killpg(process.pid, signal.SIGINT)
    output = process.communicate(timeout=600)[0].decode()
    assert process.returncode == 130, output[-3000:]
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output[-3000:]
    lines = [line for line in output.splitlines() if line.startswith("interrupted:")]
    assert len(lines) == 1 and "run the same command again to resume" in lines[0]
    assert _run_until(cmd, out, None) == 0
    assert all(r.status == "done" for r in read_labels(out / "labels.jsonl").values())
