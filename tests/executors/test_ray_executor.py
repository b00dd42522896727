"""The Ray executor on a local 2-CPU Ray cluster (started once for this module): two workers give
the labels and datasets of a local run byte for byte, a worker SIGKILLed mid-shard is restarted
and its shard resumed by the other worker, a rerun runs no finished shard again, a pool of
OpenAI-compatible servers (fakes in this process) is spread over the workers, `tread relabel`
runs on Ray, and the run table reports the workers' engine starts and cache use."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import SimpleNamespace

import conftest
import pytest
import ray
from conftest import SchemaAnswers, reencode_video
from rich.console import Console
from typer.testing import CliRunner

from tread_local.backends.base import Backend, BackendStopped
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.cli import app
from tread_local.config import RunConfig, load_config
from tread_local.engine import engine_spec
from tread_local.errors import ConfigError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.executors.ray_executor import (
    LostShard,
    ShardPool,
    ShardResult,
    worker_spec,
)
from tread_local.executors.shards import (
    DONE_FILE,
    SHARDS_DIR,
    Shard,
    finished,
    plan_shards,
)
from tread_local.labels import read_labels
from tread_local.query import Answer, Request
from tread_local.runner import StagesReport
from tread_local.schemas import simplest_answer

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


def _local_run(config: RunConfig, backend: Backend | None = None) -> None:
    relabel(config, console=Console(file=io.StringIO()), make_backend=None if backend is None else lend(backend))


class KillOnce(SchemaAnswers):
    """SchemaAnswers that SIGKILLs its own process (a Ray worker) at the `at`-th request sent by any
    worker, once per marker folder: earlier answers are stored, that one is lost. `killed` says
    which process died on which request (its id names the episode, so the shard)."""

    def __init__(self, marker: Path, at: int) -> None:
        super().__init__()
        self.marker, self.at = marker, at

    def submit(self, request: Request) -> Future[Answer]:
        with (self.marker / "calls").open("a") as f:
            f.write(f"{os.getpid()}\n")
        calls = len((self.marker / "calls").read_text().split())
        if calls >= self.at and not (self.marker / "killed").exists():
            (self.marker / "killed").write_text(json.dumps({"pid": os.getpid(), "requests": [request.id]}))
            os.kill(os.getpid(), signal.SIGKILL)
        return super().submit(request)


class Refuse(Backend):
    def submit(self, request: Request) -> Future[Answer]:
        raise AssertionError(f"a finished shard asked {request.id} again")


def test_shards_are_consecutive_slices_and_marked_per_stage(tmp_path):
    shards = plan_shards([5, 1, 7, 2, 9], 2)
    assert [s.episodes for s in shards] == [(5, 1), (7, 2), (9,)]
    assert [s.id for s in shards] == ["00000-e000005-e000001", "00001-e000007-e000002", "00002-e000009-e000009"]
    assert plan_shards([], 3) == []
    shard = Shard("x", (1, 2))
    (tmp_path / SHARDS_DIR / "x").mkdir(parents=True)
    (tmp_path / SHARDS_DIR / "x" / DONE_FILE).write_text(
        '{"episodes": [1, 2], "fingerprints": {"decompose": "a"}, "failed": 1}'
    )
    assert finished(shard, tmp_path, {"decompose": "a"}) and not finished(
        shard, tmp_path, {"decompose": "a", "segment": "b"}
    )
    assert not finished(shard, tmp_path, {"decompose": "c"})  # run with other settings: run again
    assert not finished(shard, tmp_path, {"decompose": "a"}, retry_failed=True)  # a failed episode in it is asked again
    assert not finished(Shard("x", (1, 3)), tmp_path, {"decompose": "a"})  # another plan: not this shard
    # Its episodes changed since (or the marker is older than the record of them): run again.
    assert not finished(shard, tmp_path, {"decompose": "a"}, source="digest")
    (tmp_path / SHARDS_DIR / "x" / DONE_FILE).write_text(
        '{"episodes": [1, 2], "fingerprints": {"decompose": "a"}, "source": "digest", "failed": 0}'
    )
    assert finished(shard, tmp_path, {"decompose": "a"}, source="digest")
    assert not finished(shard, tmp_path, {"decompose": "a"}, source="other")


def test_two_workers_with_the_tiny_model_equal_a_local_run(ray_cluster, sample_dataset, tiny_model, tmp_path):
    sets = {"in_flight": 2, "backend": {"name": "transformers", "options": {"threads": 1}}}
    local = _config(sample_dataset, tmp_path / "local", **sets)
    _local_run(local)
    on_ray = _config(sample_dataset, tmp_path / "ray", **sets, executor={"kind": "ray", "workers": 2, "shard_size": 2})
    summary = relabel(on_ray)
    assert summary.done == summary.episodes == 4 and summary.failed == 0
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)  # labels.jsonl, D_A, D_H byte for byte
    assert _keys(on_ray.output_dir) == _keys(local.output_dir)  # shard caches merged: the same answers
    assert len(summary.workers) == 2 and sum(w.episodes for w in summary.workers) == summary.total.episodes == 4
    assert all(w.tokens > 0 and w.seconds > 0 for w in summary.workers)
    # utilisation: the engine time of each worker's answers over its one slot (transformers) while it had work; the
    # total's over both
    assert all(
        w.slots == 1 and 0 < w.utilisation == min(w.engine_seconds / w.engine_window, 1.0) for w in summary.workers
    )
    total = summary.total
    assert total.slots == 2 and total.engine_seconds == pytest.approx(sum(w.engine_seconds for w in summary.workers))
    assert total.engine_window >= max(w.engine_window for w in summary.workers)
    assert 0 < total.utilisation == min(total.engine_seconds / (2 * total.engine_window), 1.0)
    written = json.loads((on_ray.output_dir / "summary.json").read_text())["throughput"]
    assert [w["utilisation"] for w in written["workers"]] == [w.utilisation for w in summary.workers]


def test_a_killed_workers_shard_is_finished_by_another_and_a_rerun_redoes_no_shard(
    ray_cluster, sample_dataset, tmp_path
):
    local = _config(sample_dataset, tmp_path / "local", in_flight=1)
    _local_run(local, SchemaAnswers())

    marker = tmp_path / "marker"
    marker.mkdir()
    on_ray = _config(
        sample_dataset, tmp_path / "ray", in_flight=1, executor={"kind": "ray", "workers": 2, "shard_size": 2}
    )
    summary = relabel(on_ray, make_backend=lambda spec: KillOnce(marker, at=3))
    killed = json.loads((marker / "killed").read_text())
    assert killed["pid"] in {int(p) for p in (marker / "calls").read_text().split()}  # a worker process died mid-run
    episode = int(killed["requests"][0].split("/")[1])  # "<stage>/<episode>/<i>"
    (lost,) = [s.id for s in plan_shards(range(4), 2) if episode in s.episodes]
    shards_run = json.loads((on_ray.output_dir / "summary.json").read_text())["shards"]
    # The driver saw that shard's call die with the killed process, and another worker finished it.
    (died,) = shards_run["lost"]
    assert died["shard"] == lost and died["pid"] == killed["pid"]
    assert issubclass(
        getattr(ray.exceptions, died["error"]), ray.exceptions.RayActorError
    )  # ActorUnavailableError here
    finisher = {r["shard"]: r for r in shards_run["run"]}[lost]
    assert finisher["worker"] != died["worker"] and finisher["pid"] != killed["pid"]
    assert sorted(r["shard"] for r in shards_run["run"]) == [
        s.id for s in plan_shards(range(4), 2)
    ]  # each finished once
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
    again = relabel(on_ray, make_backend=lambda spec: Refuse())
    assert again.workers == [] and again.done == 4
    assert {p.name: (p / DONE_FILE).stat().st_mtime_ns for p in shards} == marks
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)

    # A shard whose marker is gone runs again, and finds every answer in its cache.
    (shards[0] / DONE_FILE).unlink()
    third = relabel(on_ray, make_backend=lambda spec: Refuse())
    assert [w.episodes for w in third.workers] == [0] and (shards[0] / DONE_FILE).exists()
    assert (shards[1] / DONE_FILE).stat().st_mtime_ns == marks[shards[1].name]
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)


def test_ray_after_a_local_run_asks_nothing_again(ray_cluster, sample_dataset, tmp_path):
    out = tmp_path / "out"
    _local_run(_config(sample_dataset, out, in_flight=1), SchemaAnswers())
    before = _tree(out)
    on_ray = _config(sample_dataset, out, in_flight=1, executor={"kind": "ray", "workers": 2, "shard_size": 3})
    summary = relabel(on_ray, make_backend=lambda spec: Refuse())  # the local labels seed the shards
    # Which workers took the two shards depends on when each actor came up (the first may take both): none had work.
    assert summary.done == 4 and summary.workers and all(w.episodes == 0 for w in summary.workers)
    assert _tree(out) == before

    # A setting of stage 3 changed: the finished shards run again, and only stage 3 asks the model.
    fewer = _config(
        sample_dataset, out, in_flight=1, diversify={"k": 2}, executor={"kind": "ray", "workers": 2, "shard_size": 3}
    )
    summary = relabel(fewer, make_backend=lambda spec: OnlyDiversify())
    assert (
        summary.done == 4
        and summary.total.stages["diversify"].redone == 4
        and summary.total.stages["segment"].redone == 0
    )
    labels = read_labels(out / "labels.jsonl")
    assert all(len(seg.paraphrases) == 2 for rec in labels.values() for seg in rec.segments)
    assert all(rec.provenance["diversify"].settings["diversify.k"] == 2 for rec in labels.values())


def test_a_finished_shard_whose_video_was_reencoded_runs_again(ray_cluster, sample_dataset, tmp_path):
    """A shard's done marker records its episodes as their labels describe them (instruction, length, fps, frames'
    files): the run camera's video of one episode re-encoded, a rerun runs its shard alone and relabels it."""
    from tread_local.formats.lerobot_v3 import LeRobotV3Dataset

    data = Path(shutil.copytree(sample_dataset, tmp_path / "sample"))
    on_ray = _config(data, tmp_path / "out", in_flight=1, executor={"kind": "ray", "workers": 2, "shard_size": 2})
    assert relabel(on_ray, make_backend=lambda spec: SchemaAnswers()).done == 4
    dataset = LeRobotV3Dataset(data)
    reencode_video(dataset.video_file(3, dataset.camera_keys[0]))
    again = relabel(on_ray, make_backend=lambda spec: SchemaAnswers())
    assert again.done == 4 and again.total.changed == 1
    assert [w.episodes for w in again.workers] == [1]  # shard 1 (episodes 2 and 3) ran, episode 2 had nothing to do
    ran = json.loads((on_ray.output_dir / "summary.json").read_text())["shards"]["run"]
    assert [r["shard"] for r in ran] == [plan_shards(range(4), 2)[1].id]
    assert relabel(on_ray, make_backend=lambda spec: Refuse()).workers == []  # and now it is finished


def test_relative_paths_of_the_config_reach_the_workers(ray_cluster, sample_dataset, tmp_path, monkeypatch):
    """The workers run in another working folder: the dataset given relative to this one is found."""
    monkeypatch.chdir(sample_dataset.parent)
    on_ray = _config(
        Path(sample_dataset.name), tmp_path / "out", episodes=[0, 1], executor={"kind": "ray", "workers": 1}
    )
    summary = relabel(on_ray, make_backend=lambda spec: SchemaAnswers())
    assert summary.done == 2 and summary.failed == 0


class OnlyDiversify(SchemaAnswers):
    def submit(self, request: Request) -> Future[Answer]:
        if not request.id.startswith("diversify/"):
            raise AssertionError(f"{request.id} was asked again")
        return super().submit(request)


class SimulatedRay:
    """Ray's wait and get for ShardPool on a simulated clock: a call is ready `seconds` after it was
    made, and then returns or raises what `outcome()` does."""

    def __init__(self) -> None:
        self.now, self.calls = 0.0, {}

    def call(self, seconds: float, outcome: Callable[[], object]) -> object:
        ref = object()
        self.calls[ref] = (self.now + seconds, outcome)
        return ref

    def wait(self, refs: list[object], num_returns: int) -> tuple[list[object], list[object]]:
        ref = min(refs, key=lambda r: self.calls[r][0])
        self.now = self.calls[ref][0]
        return [ref], [r for r in refs if r is not ref]

    def get(self, ref: object) -> object:
        return self.calls.pop(ref)[1]()


def _raise(error: Exception) -> Callable[[], object]:
    def outcome() -> object:
        raise error

    return outcome


class SimulatedActor:
    """A ShardWorker actor for ShardPool: a shard takes `seconds`, except those in `dies` (shard id ->
    seconds until its process dies; once each); Ray restarts it `restarts` times (its pid: n*100 + restarts so far)."""

    def __init__(
        self, ray: SimulatedRay, n: int, dies: dict[str, float] | None = None, restarts: int = 1, seconds: float = 10.0
    ) -> None:
        self.ray, self.n, self.dies, self.restarts, self.seconds, self.deaths = (
            ray,
            n,
            dict(dies or {}),
            restarts,
            seconds,
            0,
        )
        self.pid = SimpleNamespace(remote=self._pid)

    def _pid(self) -> object:
        if self.deaths > self.restarts:
            return self.ray.call(1.0, _raise(ray.exceptions.ActorDiedError()))
        return self.ray.call(1.0, lambda pid=self.n * 100 + self.deaths: pid)

    def run(self, shard: Shard) -> object:
        if shard.id in self.dies:
            self.deaths += 1
            return self.ray.call(self.dies.pop(shard.id), _raise(ray.exceptions.ActorUnavailableError("killed", None)))
        result = ShardResult(shard.id, f"worker-{self.n}", self.n * 100 + self.deaths, StagesReport(f"worker-{self.n}"))
        return self.ray.call(self.seconds, lambda: result)


def _pool(sim: SimulatedRay, actors: list[SimulatedActor], max_retries: int = 3) -> ShardPool:
    return ShardPool(sim, actors, lambda actor, shard: actor.run(shard), max_retries)


A, B, C = plan_shards(range(3), 1)


def test_a_lost_shard_goes_to_another_worker_and_the_restarted_one_takes_another_shard():
    sim = SimulatedRay()
    # worker-0 dies 2 s into A and is back before worker-1 is free: it takes C, and worker-1 then takes A
    results, lost = _pool(sim, [SimulatedActor(sim, 0, dies={A.id: 2.0}), SimulatedActor(sim, 1)]).drain([A, B, C])
    assert [(r.shard, r.worker, r.pid) for r in results] == [
        (B.id, "worker-1", 100),
        (C.id, "worker-0", 1),
        (A.id, "worker-1", 100),
    ]
    assert lost == [LostShard(A.id, "worker-0", 0, "ActorUnavailableError")]


def test_a_worker_takes_back_its_lost_shard_only_when_every_live_worker_lost_it():
    sim = SimulatedRay()
    one = [SimulatedActor(sim, 0, dies={A.id: 2.0})]  # alone: it retries its own shard once restarted
    assert [(r.shard, r.pid) for r in _pool(sim, one).drain([A])[0]] == [(A.id, 1)]
    sim = SimulatedRay()
    both = [SimulatedActor(sim, 0, dies={A.id: 2.0}), SimulatedActor(sim, 1, dies={A.id: 1.0})]
    results, lost = _pool(sim, both).drain([A, B])
    assert [x.worker for x in lost] == ["worker-0", "worker-1"] and {r.shard for r in results} == {A.id, B.id}


def test_a_shard_lost_more_than_max_retries_times_stops_the_run_naming_it():
    sim = SimulatedRay()
    actors = [SimulatedActor(sim, 0, dies={A.id: 2.0}), SimulatedActor(sim, 1, dies={A.id: 1.0})]
    with pytest.raises(
        BackendStopped,
        match=rf"shard {A.id} lost its worker 2 times, more than executor.max_retries = 1 "
        r"\(last: worker-1, pid 100: ActorUnavailableError\); the finished shards are kept",
    ):
        _pool(sim, actors, max_retries=1).drain([A, B])


def test_a_worker_whose_restarts_are_used_up_is_dropped():
    sim = SimulatedRay()
    actors = [SimulatedActor(sim, 0, dies={A.id: 2.0}, restarts=0), SimulatedActor(sim, 1)]
    results, _ = _pool(sim, actors).drain([A, B, C])
    assert [(r.shard, r.worker) for r in results] == [(B.id, "worker-1"), (A.id, "worker-1"), (C.id, "worker-1")]
    sim = SimulatedRay()
    with pytest.raises(
        BackendStopped, match=rf"no worker is left \(worker-0: ActorDiedError; .*\); 2 shards not run \(first: {A.id}\)"
    ):
        _pool(sim, [SimulatedActor(sim, 0, dies={A.id: 2.0}, restarts=0)]).drain([A, B])


class FakeOpenAI:
    """An OpenAI-compatible server in a thread of this process that serves the tiny card and answers
    each completion as SchemaAnswers does (from the request's json_schema); counts the completions.
    With `after` set to another server, it answers nothing before that one was asked something."""

    def __init__(self) -> None:
        self.completions = 0
        self.asked = threading.Event()
        self.after: FakeOpenAI | None = None
        self.http = ThreadingHTTPServer(("127.0.0.1", 0), _FakeOpenAIHandler)
        self.http.fake = self
        self.url = f"http://127.0.0.1:{self.http.server_port}/v1"
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def stop(self) -> None:
        self.http.shutdown()
        self.http.server_close()


class _FakeOpenAIHandler(BaseHTTPRequestHandler):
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
            {"object": "list", "data": [{"id": "tiny-qwen2.5-vl", "object": "model", "created": 0, "owned_by": "test"}]}
        )

    def do_POST(self) -> None:  # /v1/chat/completions
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        schema = body["response_format"]["json_schema"]["schema"]
        fake: FakeOpenAI = self.server.fake
        fake.asked.set()
        if fake.after is not None:
            fake.after.asked.wait(timeout=60)
        fake.completions += 1
        message = {"role": "assistant", "content": simplest_answer(schema)}
        self._send(
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": body["model"],
                "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                "choices": [{"index": 0, "message": message, "finish_reason": "stop"}],
            }
        )


@pytest.fixture
def fake_servers():
    servers = [FakeOpenAI() for _ in range(3)]
    yield servers
    for server in servers:
        server.stop()


def _openai(url: str | list[str]) -> dict:
    return {"name": "openai", "options": {"url": url, "concurrency": 2}}


def test_worker_n_gets_the_nth_server_of_a_pool_and_a_local_run_refuses_a_pool(tmp_path):
    pool = engine_spec(
        _config(tmp_path, tmp_path / "out", backend=_openai(["http://a/v1", "http://b/v1"]), executor={"kind": "ray"})
    )
    assert [worker_spec(pool, n).options.url for n in range(3)] == ["http://a/v1", "http://b/v1", "http://a/v1"]
    assert worker_spec(pool, 1).options.concurrency == 2 and pool.options.url == ["http://a/v1", "http://b/v1"]
    one = engine_spec(_config(tmp_path, tmp_path / "out", backend=_openai("http://a/v1")))
    assert [worker_spec(one, n).options.url for n in range(2)] == ["http://a/v1"] * 2
    with pytest.raises(ConfigError, match=r"field 'backend.options.url': an empty list of servers"):
        engine_spec(_config(tmp_path, tmp_path / "out", backend=_openai([]), executor={"kind": "ray"}))
    with pytest.raises(ConfigError, match=r"field 'backend.options.url': a list of servers .* is for the ray executor"):
        engine_spec(_config(tmp_path, tmp_path / "out", backend=_openai(["http://a/v1", "http://b/v1"])))


def test_a_pool_of_servers_is_spread_over_the_workers_and_equals_a_local_run(
    ray_cluster, sample_dataset, fake_servers, tmp_path
):
    alone, first, second = fake_servers
    first.after, second.after = second, first  # no worker finishes a shard before the other asks: both run one
    local = _config(sample_dataset, tmp_path / "local", in_flight=1, backend=_openai(alone.url))
    _local_run(local)  # the registry's openai backend, as on the workers below
    on_ray = _config(
        sample_dataset,
        tmp_path / "ray",
        in_flight=1,
        backend=_openai([first.url, second.url]),
        executor={"kind": "ray", "workers": 2, "shard_size": 2},
    )
    summary = relabel(
        on_ray, console=Console(file=io.StringIO())
    )  # no make_backend: each worker builds its client from the config
    assert summary.done == 4 and summary.failed == 0
    assert _tree(on_ray.output_dir) == _tree(local.output_dir)
    assert _keys(on_ray.output_dir) == _keys(local.output_dir)
    # worker n asked server n (each ran a shard), and every request went to one of the two
    ran = {r["worker"] for r in json.loads((on_ray.output_dir / "summary.json").read_text())["shards"]["run"]}
    assert ran == {"worker-0", "worker-1"} and first.completions > 0 and second.completions > 0
    assert first.completions + second.completions == alone.completions == summary.cache_misses


def test_tread_relabel_on_ray(ray_cluster, sample_dataset, fake_servers, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app,
        [
            "relabel",
            "--dataset",
            str(sample_dataset),
            "--output",
            str(out),
            "--set",
            "in_flight=2",
            "--set",
            "backend.name=openai",
            "--set",
            f"backend.options.url={fake_servers[0].url}",
            "--set",
            "executor.kind=ray",
            "--set",
            "executor.workers=2",
            "--set",
            "executor.shard_size=3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "ray executor: 2 of 2 shards run (0 finished before)" in result.output
    labels = read_labels(out / "labels.jsonl")
    assert sorted(labels) == [0, 1, 2, 3] and all(r.status == "done" for r in labels.values())
    written = json.loads((out / "summary.json").read_text())
    assert written["done"] == 4 and written["shards"]["planned"] == 2 and written["shards"]["lost"] == []
    assert sorted(r["shard"] for r in written["shards"]["run"]) == ["00000-e000000-e000002", "00001-e000003-e000003"]
    assert (
        written["cache"]["misses"] == fake_servers[0].completions > 0
    )  # the workers' requests, not the merge pass's (none)


class SlowStart(SchemaAnswers):
    """SchemaAnswers whose start takes `load_s` (an engine loading its weights)."""

    def __init__(self, load_s: float) -> None:
        super().__init__()
        time.sleep(load_s)


def _table_row(table: str, name: str) -> str:
    (row,) = re.findall(rf"│ {name} +│ (.+?) +│", table)
    return row


def test_the_run_table_shows_the_workers_engine_start_and_cache_use(ray_cluster, sample_dataset, tmp_path):
    config = _config(
        sample_dataset, tmp_path / "out", in_flight=1, executor={"kind": "ray", "workers": 2, "shard_size": 2}
    )
    printed = io.StringIO()
    first = relabel(config, console=Console(file=printed, width=200), make_backend=lambda spec: SlowStart(0.5))
    assert first.load_seconds >= 0.5 and first.cache_hits == 0 and first.cache_misses > 0
    # The engines start side by side: the row shows the slowest start, not their sum.
    assert _table_row(printed.getvalue(), "engine start").startswith(
        f"{max(w.load_seconds for w in first.workers):.1f} s"
    )
    assert _table_row(printed.getvalue(), "request cache") == f"0 answered from cache, {first.cache_misses} sent"
    assert "merge pass" not in printed.getvalue()

    # Shard 0's labels lost (and the merged ones), its cache kept: its worker answers every request from the cache.
    shard = config.output_dir / SHARDS_DIR / plan_shards(range(4), 2)[0].id
    (shard / "labels.jsonl").unlink()
    (config.output_dir / "labels.jsonl").unlink()
    (shard / DONE_FILE).unlink()
    printed = io.StringIO()
    again = relabel(config, console=Console(file=printed, width=200), make_backend=lambda spec: Refuse())
    assert again.cache_hits > 0 and again.cache_misses == 0 and again.load_seconds == 0.0
    assert _table_row(printed.getvalue(), "request cache") == f"{again.cache_hits} answered from cache, 0 sent"
