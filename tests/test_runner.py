"""The streaming runner: preparation (decoding, encoding, hashing) and the engine work at the same
time, shown by event order, not by clocks; a request two episodes ask is paid for once; the dry run."""

from __future__ import annotations

import threading
from concurrent.futures import Future

import pytest
from conftest import SchemaAnswers
from typer.testing import CliRunner

from tread_local.backends.dryrun import DryRunBackend
from tread_local.backends.options import DryRunOptions
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.cards import load_card
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.formats.lerobot_v3 import (
    LeRobotV3Dataset,
    SubEpisode,
    write_subepisodes,
)
from tread_local.labels import read_labels
from tread_local.prepare import Preparer
from tread_local.query import Answer, Message, Request, SamplingSettings
from tread_local.schemas import plan_model

WAIT_S = 60  # only a runner that does not overlap the two waits this long (then the test fails)


class Interlock:
    """Shared by the engine and the decoder below: a sequence of events and a condition."""

    def __init__(self) -> None:
        self.changed = threading.Condition()
        self.seq = 0
        self.held_since: int | None = None  # when the engine took the held request
        self.started_after_held = 0  # preparation tasks that started while it was held, and have finished
        self.timed_out: list[str] = []

    def tick(self) -> int:
        self.seq += 1
        return self.seq


class HoldsFirstRequest(SchemaAnswers):
    """A slow engine: it answers episode 0's decomposition only once a preparation task that started
    after the request arrived has finished. A runner that prepares nothing while the engine works
    never gets that answer (the wait times out, and the test says so)."""

    def __init__(self, lock: Interlock) -> None:
        super().__init__()
        self.lock = lock

    def submit(self, request: Request) -> Future[Answer]:
        if request.id != "decompose/0/0":
            return super().submit(request)
        future: Future[Answer] = Future()
        answer = super().submit(request).result()

        def hold() -> None:
            with self.lock.changed:
                self.lock.held_since = self.lock.tick()
                self.lock.changed.notify_all()
                if not self.lock.changed.wait_for(lambda: self.lock.started_after_held > 0, timeout=WAIT_S):
                    self.lock.timed_out.append("the engine waited for preparation to go on")
            future.set_result(answer)

        threading.Thread(target=hold, daemon=True).start()
        return future


def test_preparation_and_the_engine_work_at_the_same_time(sample_dataset, tmp_path, monkeypatch):
    """A slow engine and a slow decoder: the engine holds episode 0's first request until the decoder
    has finished a task it started afterwards, and the decoder holds episode 1's first task until the
    engine is holding that request. Both happen only if the two work at the same time; run one after
    the other (as a batch-by-batch runner does), each waits for the other until WAIT_S runs out."""
    lock = Interlock()
    prepare = Preparer.__call__

    def slow_decoder(self, task):
        with lock.changed:
            started = lock.tick()
            if (task.episode, task.stage) == (1, "decompose") and not lock.changed.wait_for(
                lambda: lock.held_since is not None, timeout=WAIT_S
            ):
                lock.timed_out.append("the decoder waited for the engine to be busy")
        prepared = prepare(self, task)
        with lock.changed:
            if lock.held_since is not None and started > lock.held_since:
                lock.started_after_held += 1
                lock.changed.notify_all()
        return prepared

    monkeypatch.setattr(Preparer, "__call__", slow_decoder)
    cfg = load_config(
        None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "in_flight": 2, "prepare_workers": 0}
    )
    summary = relabel(cfg, make_backend=lend(HoldsFirstRequest(lock)), export=False)
    assert lock.timed_out == []
    assert lock.started_after_held > 0 and summary.done == 4

    monkeypatch.undo()  # the same labels as a run without the interlocks
    again = load_config(
        None, {"dataset": str(sample_dataset), "output": str(tmp_path / "plain"), "in_flight": 2, "prepare_workers": 0}
    )
    relabel(again, make_backend=lend(SchemaAnswers()), export=False)
    assert (tmp_path / "out" / "labels.jsonl").read_bytes() == (tmp_path / "plain" / "labels.jsonl").read_bytes()


def test_episodes_with_the_same_requests_pay_for_each_answer_once(sample_dataset, tmp_path):
    """Two episodes with the same frames and instruction ask the same requests, whenever they meet
    (at the engine at once, or one prepared before the other's answer was stored): each distinct
    request is sent once, the other episode takes its answer, and the cache holds every answer once."""
    source = LeRobotV3Dataset(sample_dataset).episode(0)
    twins = write_subepisodes(
        sample_dataset, tmp_path / "twins", [SubEpisode(0, 0, source.length, source.tasks[0])] * 2
    ).root
    engine = SchemaAnswers()
    cfg = load_config(None, {"dataset": str(twins), "output": str(tmp_path / "out"), "in_flight": 4})
    summary = relabel(cfg, make_backend=lend(engine), export=False)
    ids = [r.id.split("/", 2)[2] + r.id.split("/")[0] for r in engine.requests]  # stage and position, not the episode
    assert summary.done == 2 and len(ids) == len(set(ids)) == summary.cache_misses, ids
    assert summary.cache_hits == summary.cache_misses  # the twin's, every one
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    same = [
        (r.plan, r.answered_times, [(s.label, s.start_frame, s.end_frame, s.paraphrases) for s in r.segments])
        for r in labels.values()
    ]
    assert same[0] == same[1]  # (the chosen paraphrase is drawn per episode)
    stats = RequestCache(cfg.output_dir / CACHE_FILE).stats()
    assert stats.entries == summary.cache_misses and stats.resent == 0


def test_the_dry_run_relabels_without_a_model(sample_dataset, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app, ["relabel", "--dataset", str(sample_dataset), "--output", str(out), "--set", "backend.name=dryrun"]
    )
    assert result.exit_code == 0, result.output
    labels = read_labels(out / "labels.jsonl")
    assert len(labels) == 4 and all(r.status == "done" and len(r.segments) == 3 for r in labels.values())
    assert {p.backend for r in labels.values() for p in r.provenance.values()} == {"dryrun"}
    assert len({tuple(r.plan) for r in labels.values()}) == 4  # salted with each episode's own prompt
    assert (out / "D_A" / "meta" / "info.json").is_file()


def test_the_simulated_engine_holds_each_request_in_one_of_its_slots(tiny_model):
    engine = DryRunBackend(load_card("tiny-qwen2.5-vl"), DryRunOptions(latency_s=0.05, slots=2))
    try:
        requests = [
            Request(
                f"r/{i}/0", (Message("user", (f"task {i}",)),), plan_model(2).model_json_schema(), SamplingSettings()
            )
            for i in range(5)
        ]
        answers = engine.generate(requests)
    finally:
        engine.close()
    assert [a.request_id for a in answers] == [r.id for r in requests] and engine.capacity == 2
    assert all(plan_model(2).model_validate_json(a.text) for a in answers)
    assert engine.busy_seconds == pytest.approx(sum(a.seconds for a in answers)) and all(
        a.seconds >= 0.05 for a in answers
    )
