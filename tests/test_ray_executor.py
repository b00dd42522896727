"""The Ray executor on a local 2-CPU Ray cluster (started once for this module): two workers give
the labels and datasets of a local run byte for byte, a worker SIGKILLed mid-shard is restarted
and its shard resumed, and a rerun runs no finished shard again."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import conftest
import pytest
import ray
from conftest import SchemaAnswers

from tread_local.backends.base import Answer, AnswerCallback, Backend, Request
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.config import RunConfig, load_config
from tread_local.executors.ray_executor import run_on_ray
from tread_local.executors.shards import DONE_FILE, SHARDS_DIR, Shard, finished, plan_shards
from tread_local.labels import read_labels
from tread_local.runner import Runner

# summary.json holds timings; the caches are compared by their keys; shards/ exists only on Ray.
VOLATILE = {"summary.json", "cache.sqlite", "cache.sqlite-wal", "cache.sqlite-shm", ".tread.lock"}


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in VOLATILE and p.relative_to(root).parts[0] != SHARDS_DIR
    }


def _keys(out: Path) -> set[str]:
    cache = RequestCache(out / CACHE_FILE)
    try:
        return {k for (k,) in cache._db.execute("SELECT key FROM answers")}
    finally:
        cache.close()


@pytest.fixture(scope="module")
def ray_cluster(tread_home):
    """One local Ray cluster for the module: 2 CPUs, no dashboard; this module and conftest are
    pickled to the workers by value (they are not importable there)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.cloudpickle.register_pickle_by_value(conftest)
    yield ray
    ray.shutdown()


def _config(dataset: Path, out: Path, **sets) -> RunConfig:
    return load_config(None, {"dataset": str(dataset), "output": str(out), **sets})


def schema_answers(config: RunConfig) -> Backend:
    return SchemaAnswers()


class KillOnce(SchemaAnswers):
    """SchemaAnswers that SIGKILLs its own process (a Ray worker) at the `at`-th call made by any
    worker, once per marker folder: earlier answers are stored, the call's are lost."""

    def __init__(self, marker: Path, at: int) -> None:
        super().__init__()
        self.marker, self.at = marker, at

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        with (self.marker / "calls").open("a") as f:
            f.write(f"{os.getpid()}\n")
        calls = len((self.marker / "calls").read_text().split())
        if calls >= self.at and not (self.marker / "killed").exists():
            (self.marker / "killed").write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return super().generate(requests, on_answer=on_answer)


class Refuse(Backend):
    name = "refuse"

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        raise AssertionError(f"a finished shard asked {len(requests)} requests again")


def test_shards_are_consecutive_slices_and_marked_per_stage(tmp_path):
    shards = plan_shards([5, 1, 7, 2, 9], 2)
    assert [s.episodes for s in shards] == [(5, 1), (7, 2), (9,)]
    assert [s.id for s in shards] == ["00000-e000005-e000001", "00001-e000007-e000002", "00002-e000009-e000009"]
    assert plan_shards([], 3) == []
    shard = Shard("x", (1, 2))
    (tmp_path / SHARDS_DIR / "x").mkdir(parents=True)
    (tmp_path / SHARDS_DIR / "x" / DONE_FILE).write_text('{"episodes": [1, 2], "stages": ["decompose"], "failed": 1}')
    assert finished(shard, tmp_path, ["decompose"]) and not finished(shard, tmp_path, ["decompose", "segment"])
    assert not finished(shard, tmp_path, ["decompose"], retry_failed=True)  # a failed episode in it is asked again
    assert not finished(Shard("x", (1, 3)), tmp_path, ["decompose"])  # another plan: not this shard


def test_two_workers_with_the_tiny_model_equal_a_local_run(ray_cluster, sample_dataset, tiny_model, tmp_path):
    sets = {"batch_size": 2, "backend": {"name": "transformers", "options": {"threads": 1}}}
    local = _config(sample_dataset, tmp_path / "local", **sets)
    runner = Runner(local)
    try:
        runner.run()
    finally:
        runner.close()
    on_ray = _config(sample_dataset, tmp_path / "ray", **sets, executor={"kind": "ray", "workers": 2, "shard_size": 2})
    summary = run_on_ray(on_ray)
    assert summary.done == summary.episodes == 4 and summary.failed == 0
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)  # labels.jsonl, D_A, D_H byte for byte
    assert _keys(on_ray.output_dir) == _keys(local.output_dir)  # shard caches merged: the same answers
    assert len(summary.workers) == 2 and sum(w.episodes for w in summary.workers) == summary.total.episodes == 4
    assert all(w.tokens > 0 and w.seconds > 0 for w in summary.workers)
    # utilisation: the share of each worker's time spent on the engine's answers; the total's is over both workers
    assert all(0 < w.busy_seconds <= w.seconds and w.utilisation == w.busy_seconds / w.seconds for w in summary.workers)
    total = summary.total
    assert total.slots == 2 and total.busy_seconds == sum(w.busy_seconds for w in summary.workers)
    assert 0 < total.utilisation == min(total.busy_seconds / (2 * total.seconds), 1.0)
    written = json.loads((on_ray.output_dir / "summary.json").read_text())["throughput"]
    assert [w["utilisation"] for w in written["workers"]] == [w.utilisation for w in summary.workers]


def test_a_worker_killed_mid_shard_is_restarted_and_a_rerun_redoes_no_shard(ray_cluster, sample_dataset, tmp_path):
    local = _config(sample_dataset, tmp_path / "local", batch_size=1)
    runner = Runner(local, backend=SchemaAnswers())
    try:
        runner.run()
    finally:
        runner.close()

    marker = tmp_path / "marker"
    marker.mkdir()
    on_ray = _config(sample_dataset, tmp_path / "ray", batch_size=1, executor={"kind": "ray", "workers": 2, "shard_size": 2})
    summary = run_on_ray(on_ray, make_backend=lambda config: KillOnce(marker, at=3))
    killed = int((marker / "killed").read_text())
    assert killed in {int(p) for p in (marker / "calls").read_text().split()}  # a worker process died mid-run
    assert summary.done == 4 and summary.failed == 0
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)
    assert _keys(on_ray.output_dir) == _keys(local.output_dir)
    assert all(r.status == "done" for r in read_labels(on_ray.output_dir / "labels.jsonl").values())
    cache = RequestCache(on_ray.output_dir / CACHE_FILE)
    assert cache.stats().resent == 0  # the restarted worker asked nothing that was stored
    cache.close()

    # Rerun: every shard has its done marker, so no worker is even started.
    shards = sorted((on_ray.output_dir / SHARDS_DIR).iterdir())
    marks = {p.name: (p / DONE_FILE).stat().st_mtime_ns for p in shards}
    again = run_on_ray(on_ray, make_backend=lambda config: Refuse())
    assert again.workers == [] and again.done == 4
    assert {p.name: (p / DONE_FILE).stat().st_mtime_ns for p in shards} == marks
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)

    # A shard whose marker is gone runs again, and finds every answer in its cache.
    (shards[0] / DONE_FILE).unlink()
    third = run_on_ray(on_ray, make_backend=lambda config: Refuse())
    assert [w.episodes for w in third.workers] == [0] and (shards[0] / DONE_FILE).exists()
    assert (shards[1] / DONE_FILE).stat().st_mtime_ns == marks[shards[1].name]
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)


def test_ray_after_a_local_run_asks_nothing_again(ray_cluster, sample_dataset, tmp_path):
    out = tmp_path / "out"
    runner = Runner(_config(sample_dataset, out, batch_size=1), backend=SchemaAnswers())
    try:
        runner.run()
    finally:
        runner.close()
    before = _tree(out)
    on_ray = _config(sample_dataset, out, batch_size=1, executor={"kind": "ray", "workers": 2, "shard_size": 3})
    summary = run_on_ray(on_ray, make_backend=lambda config: Refuse())  # the local labels seed the shards
    assert summary.done == 4 and [w.episodes for w in summary.workers] == [0, 0]
    assert _tree(out) == before
