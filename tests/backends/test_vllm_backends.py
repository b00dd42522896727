"""The vLLM engines for real: a vLLM OpenAI server and the in-process engine, both running the
tiny model on the CPU; relabel runs go through each, faults are caused for real."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import VLLM_GROUP, VLLM_TEST_ARGS, free_port
from typer.testing import CliRunner

from tread_local.backends.base import BackendError, BackendStopped, answered
from tread_local.backends.hf import TransformersBackend
from tread_local.backends.openai_client import OpenAIClientBackend, chat_messages
from tread_local.backends.options import OpenAIOptions
from tread_local.backends.vllm_server import _failure, _Relay, server_command
from tread_local.cache import CACHE_FILE, RequestCache
from tread_local.cards import card_files, load_card
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels
from tread_local.query import Answer, Image, Message, Request, SamplingSettings
from tread_local.schemas import plan_model
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.stages.base import StageContext
from tread_local.stages.decompose import DecomposeStage

CARD = "tiny-qwen2.5-vl"
# Seeded sampling, as in test_pipeline: plans of several sub-tasks exercise more of the pipeline.
SAMPLED = {"temperature": 1.0, "seed": 0}

pytestmark = pytest.mark.xdist_group(VLLM_GROUP)


@pytest.fixture(scope="module")
def vllm_server(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    """A real vLLM OpenAI server for the tiny card, started once (only this module uses it) and stopped by PID when
    the module ends: idle, its three processes keep a quarter of a core busy for the rest of the suite."""
    from tread_local.backends.vllm_server import start_server
    from tread_local.cards import load_card

    log = tmp_path_factory.mktemp("vllm_server") / "server.log"
    server = start_server(load_card("tiny-qwen2.5-vl"), port=free_port(), extra_args=VLLM_TEST_ARGS, log=log)
    yield server
    server.stop()
    assert server.process.poll() is not None, f"vLLM server PID {server.pid} still running"


@pytest.fixture(scope="module")
def vllm_engine(tiny_model: Path):
    """The in-process vLLM engine for the tiny card (its engine core in this process too), closed when the module
    ends."""
    from tread_local.backends.options import VllmOptions
    from tread_local.backends.vllm_engine import VllmBackend
    from tread_local.cards import load_card

    options = VllmOptions(separate_engine_process=False, enforce_eager=True, distributed_executor_backend="uni")
    engine = VllmBackend(load_card("tiny-qwen2.5-vl"), options)
    yield engine
    engine.close()


def run_config(dataset: Path, out: Path, backend: dict, **extra) -> object:
    return load_config(
        None, {"dataset": str(dataset), "output": str(out), "backend": backend, "sampling": SAMPLED} | extra
    )


def server_backend(server, **options) -> dict:
    return {"name": "openai", "options": {"url": server.url, "concurrency": 4} | options}


@pytest.fixture(scope="module")
def server_run(vllm_server, sample_dataset, tmp_path_factory):
    cfg = run_config(sample_dataset, tmp_path_factory.mktemp("srv") / "out", server_backend(vllm_server), in_flight=2)
    summary = relabel(cfg)
    return summary, read_labels(cfg.output_dir / "labels.jsonl")


@pytest.fixture(scope="module")
def engine_run(vllm_engine, sample_dataset, tmp_path_factory):
    cfg = run_config(sample_dataset, tmp_path_factory.mktemp("eng") / "out", {"name": "vllm"}, in_flight=2)
    summary = relabel(cfg, make_backend=lend(vllm_engine))
    return summary, read_labels(cfg.output_dir / "labels.jsonl")


def test_server_command_follows_the_card():
    card = load_card("qwen2.5-vl-7b-instruct")
    argv = server_command(card, port=8123, extra_args=["--tensor-parallel-size", "2"])
    flags = {
        argv[i]: argv[i + 1]
        for i in range(len(argv) - 1)
        if argv[i].startswith("--") and not argv[i + 1].startswith("--")
    }
    assert argv[:3] == [sys.executable, "-m", "vllm.entrypoints.openai.api_server"]
    assert flags["--model"] == card.weights and flags["--dtype"] == "bfloat16" and flags["--max-model-len"] == "32768"
    assert flags["--host"] == "127.0.0.1" and flags["--port"] == "8123" and flags["--tensor-parallel-size"] == "2"
    assert argv[argv.index("--served-model-name") + 1 : argv.index("--served-model-name") + 3] == [
        card.name,
        card.weights,
    ]
    limits = json.loads(flags["--limit-mm-per-prompt"])
    assert (
        limits["video"]["count"] == card.media_per_prompt.videos
        and limits["video"]["num_frames"] == card.video.max_frames
    )
    assert limits["image"]["count"] == card.media_per_prompt.images
    assert json.loads(flags["--structured-outputs-config"]) == {"backend": "xgrammar", "disable_any_whitespace": True}
    budgets = json.loads(flags["--mm-processor-kwargs"])
    assert budgets["videos_kwargs"]["size"]["longest_edge"] == card.video.pixels.max_pixels
    assert budgets["videos_kwargs"]["do_sample_frames"] is False
    assert "--enable-prompt-tokens-details" in argv


ENGINE_DIED = """INFO 12-18 13:00:00 [api_server.py:1] vLLM API server version 0.32.0
(EngineCore_DP0 pid=7) Traceback (most recent call last):
(EngineCore_DP0 pid=7)   File "cpu_worker.py", line 84, in __init__
(EngineCore_DP0 pid=7) ValueError: Available memory on node 0 (20.56/23.54 GiB) on startup is less than desired \
CPU memory utilization (0.92, 21.66 GiB).
Traceback (most recent call last):
RuntimeError: Engine core initialization failed. See root cause above. Failed core proc(s): {}
"""


def test_a_server_that_dies_at_start_is_reported_by_its_root_cause(tmp_path):
    log = tmp_path / "server.log"
    log.write_text(ENGINE_DIED)
    text = _failure("the vLLM server for card 'x' exited with code 1", log, None)
    assert text.startswith(
        "the vLLM server for card 'x' exited with code 1: ValueError: Available memory on node 0 (20.56/23.54 GiB)"
    )
    assert f"end of its log ({log})" in text
    # Without a log file (tread serve): its output is relayed as it comes, and its last lines kept.
    printer = subprocess.Popen(["cat", str(log)], stdout=subprocess.PIPE)
    relay = _Relay(printer.stdout)
    relay.join(30)
    printer.wait(30)
    assert list(relay.last) == ENGINE_DIED.splitlines()
    assert _failure("exited with code 1", None, relay) == (
        "exited with code 1: ValueError: Available memory on node 0 (20.56/23.54 GiB) on startup "
        "is less than desired CPU memory utilization (0.92, 21.66 GiB)."
    )


def test_vllms_cpu_build_reserves_the_cards_kv_cache_unless_the_run_sizes_it(monkeypatch):
    """vLLM's CPU build (installed here) would reserve 0.92 x the machine's memory and refuse to start
    on a busy machine: the card's cpu_kv_cache_gib is asked for instead, unless the run sizes it."""
    monkeypatch.delenv("VLLM_CPU_KVCACHE_SPACE", raising=False)
    card = load_card(CARD)

    def kv_flag(extra: list[str]) -> str | None:
        argv = server_command(card, extra_args=extra)
        return argv[argv.index("--kv-cache-memory-bytes") + 1] if "--kv-cache-memory-bytes" in argv else None

    assert kv_flag([]) == str(int(card.cpu_kv_cache_gib * 2**30)) == str(2**30)
    assert kv_flag(["--gpu-memory-utilization", "0.5"]) is None
    assert kv_flag(["--kv-cache-memory-bytes=123456789"]) is None  # the run's own, given once
    monkeypatch.setenv("VLLM_CPU_KVCACHE_SPACE", "2")
    assert kv_flag([]) is None


@pytest.mark.parametrize("which", ["server", "engine"])
def test_relabel_end_to_end(which, server_run, engine_run, sample_dataset):
    summary, labels = server_run if which == "server" else engine_run
    episodes = open_lerobot_v3(sample_dataset)
    assert summary.failed == 0 and summary.done == len(episodes) == len(labels)
    for rec in labels.values():
        assert rec.status == "done" and rec.segments and rec.plan
        assert {p.backend for p in rec.provenance.values()} == {"openai" if which == "server" else "vllm"}
        assert all(rec.usage[s].prompt_tokens > 0 and rec.usage[s].completion_tokens > 0 for s in rec.usage)
    assert {x.name for x in summary.exports} == {"D_A", "D_H", "D_L"}
    # Prefix caching: the system prompt and the few-shot turns come first in every stage-2 prompt,
    # so episodes after the first batch are served partly from vLLM's cache.
    cached = sum(r.usage["segment"].cached_tokens for r in labels.values())
    assert cached > 0, "no stage-2 prompt tokens came from the prefix cache"


def test_server_and_engine_see_the_same_prompts(server_run, engine_run):
    """The server gets PNG images and lossless mp4 videos, the engine arrays: the token counts of
    every prompt must agree (same pixels budgets, same frames, same chat template)."""
    (_, by_server), (_, by_engine) = server_run, engine_run
    for i, rec in by_server.items():
        other = by_engine[i]
        assert rec.usage["decompose"].prompt_tokens == other.usage["decompose"].prompt_tokens
        if rec.plan == other.plan:  # later prompts contain the episode's own stage-1 answer
            assert rec.usage["segment"].prompt_tokens == other.usage["segment"].prompt_tokens


def test_three_backends_answer_the_same_requests_validly(vllm_server, vllm_engine, tiny_model, sample_dataset):
    """Greedy decoding, the same stage-1 and stage-2 requests: every answer of every backend is
    schema-valid and every backend counts the same prompt tokens. The texts themselves may differ:
    the random model's logits are nearly flat, so kernel-level float differences flip choices."""
    card = load_card(CARD)
    cfg = load_config(None, {"dataset": str(sample_dataset)})
    ctx = StageContext(cfg, card, open_lerobot_v3(sample_dataset)[0].cameras[0], card.sampling)
    episodes = open_lerobot_v3(sample_dataset)[:2]
    requests = [r for ep in episodes for r in DecomposeStage(ctx).requests(ep, None)]
    hf = TransformersBackend(card)
    try:
        answers = {
            "transformers": hf.generate(requests),
            "vllm": vllm_engine.generate(requests),
            "openai": OpenAIClientBackend(card, OpenAIOptions(url=vllm_server.url)).generate(requests),
        }
    finally:
        hf.close()
    model = plan_model(cfg.decompose.max_subtasks)
    for name, got in answers.items():
        assert [a.request_id for a in got] == [r.id for r in requests], name
        for a in got:
            assert a.error is None, f"{name}: {a.error}"
            model.model_validate_json(a.text)
    counts = {name: [a.prompt_tokens for a in got] for name, got in answers.items()}
    assert counts["vllm"] == counts["openai"] == counts["transformers"], counts


def _long_request() -> Request:
    return Request(
        "long",
        (Message("user", ("pick up the red bowl " * 2000,)),),
        plan_model(2).model_json_schema(),
        SamplingSettings(max_tokens=32),
    )


def _short_request(pixels: np.ndarray) -> Request:
    return Request(
        "short",
        (Message("user", (Image(pixels), "List the sub-tasks.")),),
        plan_model(2).model_json_schema(),
        SamplingSettings(max_tokens=64),
    )


@pytest.mark.parametrize("which", ["server", "engine"])
def test_a_prompt_longer_than_the_context_fails_alone(which, vllm_server, vllm_engine, sample_dataset):
    ep = open_lerobot_v3(sample_dataset)[0]
    backend = (
        OpenAIClientBackend(load_card(CARD), OpenAIOptions(url=vllm_server.url)) if which == "server" else vllm_engine
    )
    long, short = backend.generate([_long_request(), _short_request(ep.frames(ep.cameras[0], [0])[0])])
    assert long.error and ("context length" in long.error or "maximum model length" in long.error), long.error
    assert short.error is None and json.loads(short.text)


def test_the_runner_fails_only_the_episode_whose_prompt_is_too_long(vllm_server, sample_dataset, tmp_path):
    class Overflowing(OpenAIClientBackend):
        def submit(self, request):
            return (
                answered(Answer.refused(request.id, "too long"))
                if request.id == "decompose/1/0"
                else super().submit(request)
            )

    cfg = run_config(sample_dataset, tmp_path / "out", server_backend(vllm_server), episodes=[0, 1])
    summary = relabel(cfg, make_backend=lend(Overflowing(load_card(CARD), OpenAIOptions(url=vllm_server.url))))
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert labels[0].status == "done" and labels[1].status == "failed" and summary.failed == 1
    assert "episode 1" in labels[1].error and "decompose/1/0" in labels[1].error and "too long" in labels[1].error


def test_a_video_over_the_card_frame_limit_is_subsampled_and_recorded(vllm_server, sample_dataset, tmp_path):
    data = yaml.safe_load(card_files()[CARD].read_text())
    data["video"]["max_frames"] = 6
    card_path = tmp_path / "short-memory.yaml"
    card_path.write_text(yaml.safe_dump(data))
    cfg = run_config(
        sample_dataset, tmp_path / "out", server_backend(vllm_server), episodes=[0], model={"card": str(card_path)}
    )
    summary = relabel(cfg)
    rec = read_labels(cfg.output_dir / "labels.jsonl")[0]
    assert summary.done == 1 and rec.video.frames == 6 and rec.video.subsampled
    assert rec.video.fps < rec.video.requested_fps


@pytest.mark.parametrize("which", ["server", "engine"])
def test_contact_sheets_through_vllm(which, vllm_server, vllm_engine, sample_dataset, tmp_path):
    """segment.input: sheets, few-shot examples and query as timestamped images (8 per prompt at most, the card's)."""
    backend = server_backend(vllm_server) if which == "server" else {"name": "vllm"}
    cfg = run_config(sample_dataset, tmp_path / "out", backend, episodes=[0], segment={"input": "sheets"})
    summary = relabel(cfg, **({"make_backend": lend(vllm_engine)} if which == "engine" else {}))
    rec = read_labels(cfg.output_dir / "labels.jsonl")[0]
    assert summary.done == 1, summary.failures
    assert rec.video.fps == 2.0 and rec.provenance["segment"].settings["segment.input"] == "sheets"
    assert rec.usage["segment"].prompt_tokens > 0


def test_unreachable_server_is_named(tiny_model):
    url = f"http://127.0.0.1:{free_port()}/v1"
    with pytest.raises(BackendError, match=rf"no OpenAI-compatible server answers at {url}.*tread serve --card {CARD}"):
        OpenAIClientBackend(load_card(CARD), OpenAIOptions(url=url, retries=0))


def test_a_server_serving_another_model_is_refused(vllm_server):
    other = load_card("qwen2.5-vl-7b-instruct")
    with pytest.raises(BackendError, match=r"serves \['tiny-qwen2.5-vl'.*not 'qwen2.5-vl-7b-instruct'"):
        OpenAIClientBackend(other, OpenAIOptions(url=vllm_server.url))
    assert (
        OpenAIClientBackend(other, OpenAIOptions(url=vllm_server.url, model=CARD)).model == CARD
    )  # named explicitly: allowed


class FlakyServer(BaseHTTPRequestHandler):
    """An OpenAI-compatible endpoint that fails the first `failures` completions with 503."""

    failures = 2
    posts = 0
    delay_s = 0.0

    def log_message(self, *args):
        pass

    def _answer(self) -> None:
        """A chat completion, as vLLM's server sends it, of a one-sub-task plan."""
        message = {"role": "assistant", "content": '{"subtasks":["grasp the cup"]}'}
        usage = {"prompt_tokens": 12, "completion_tokens": 9, "total_tokens": 21}
        self._send(
            200,
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": CARD,
                "usage": usage,
                "choices": [{"index": 0, "message": message, "finish_reason": "stop"}],
            },
        )

    def _send(self, status: int, body: dict) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):
        self._send(200, {"object": "list", "data": [{"id": CARD, "object": "model", "created": 0, "owned_by": "test"}]})

    def do_POST(self):
        self.rfile.read(int(self.headers["Content-Length"]))
        type(self).posts += 1
        time.sleep(self.delay_s)
        if type(self).posts <= type(self).failures:
            self._send(503, {"error": {"message": "warming up", "type": "unavailable"}})
            return
        self._answer()


def test_5xx_answers_and_timeouts_are_retried_with_backoff():
    http = ThreadingHTTPServer(("127.0.0.1", 0), FlakyServer)
    threading.Thread(target=http.serve_forever, daemon=True).start()
    try:
        backend = OpenAIClientBackend(
            load_card(CARD), OpenAIOptions(url=f"http://127.0.0.1:{http.server_port}/v1", retries=3)
        )
        (answer,) = backend.generate([_long_request()])
        assert answer.error is None and json.loads(answer.text) == {"subtasks": ["grasp the cup"]}
        assert FlakyServer.posts == 3  # two retries, then the answer
        FlakyServer.posts, FlakyServer.failures = 0, 10
        with pytest.raises(BackendError, match="HTTP 503"):  # server_wait_s=0: no waiting after the client's retries
            OpenAIClientBackend(
                load_card(CARD),
                OpenAIOptions(url=f"http://127.0.0.1:{http.server_port}/v1", retries=1, server_wait_s=0),
            ).generate([_long_request()])
        assert FlakyServer.posts == 2
        FlakyServer.posts, FlakyServer.failures, FlakyServer.delay_s = 0, 0, 3.0
        slow = OpenAIClientBackend(
            load_card(CARD),
            OpenAIOptions(url=f"http://127.0.0.1:{http.server_port}/v1", retries=1, timeout_s=0.5, server_wait_s=0),
        )
        with pytest.raises(BackendError, match="timed out"):
            slow.generate([_long_request()])
        assert FlakyServer.posts == 2
    finally:
        http.shutdown()
        FlakyServer.posts, FlakyServer.failures, FlakyServer.delay_s = 0, 2, 0.0


class FakeServer:
    """An OpenAI-compatible server on one port that answers every completion with a one-step plan
    and records what it answered (a digest of each request's messages). After `answers` answers it
    dies as a killed server does: the requests in flight get no answer, later ones are refused; after
    `down_s` it is back on the same port (never, if None). `fail`: (text, status, after): the request
    whose last message contains `text` gets that HTTP status once `after` others were answered."""

    def __init__(
        self,
        answers: int | None = None,
        down_s: float | None = None,
        fail: tuple[str, int, int] | None = None,
        port: int = 0,
    ):
        self.answers, self.down_s, self.fail = answers, down_s, fail
        self.answered: list[str] = []
        self.posts = self.deaths = 0
        self.changed = threading.Condition()  # guards the counts; notified at each answer
        self.dead = False
        self.port = port
        self._serve()
        self.url = f"http://127.0.0.1:{self.port}/v1"

    def _serve(self) -> None:
        self.http = ThreadingHTTPServer(("127.0.0.1", self.port), FakeHandler)
        self.http.fake, self.port, self.dead = self, self.http.server_port, False
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def die(self) -> None:  # from a thread of its own: server_close() joins the handlers' threads
        self.http.shutdown()
        self.http.server_close()
        if self.down_s is not None:
            time.sleep(self.down_s)
            self.first_life, self.answers = len(self.answered), None  # it dies once
            self._serve()

    def stop(self) -> None:
        if not self.dead:
            self.dead = True
            self.http.shutdown()
            self.http.server_close()


class FakeHandler(FlakyServer):
    def do_POST(self):
        fake: FakeServer = self.server.fake
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        last = body["messages"][-1]["content"]
        text = last if isinstance(last, str) else "".join(part.get("text", "") for part in last)
        with fake.changed:
            fake.posts += 1
            if fake.fail and fake.fail[0] in text:
                fake.changed.wait_for(lambda: len(fake.answered) >= fake.fail[2], timeout=30)
                self._send(fake.fail[1], {"error": {"message": f"failed on purpose: {text}", "type": "test"}})
                return
            if fake.dead or (fake.answers is not None and len(fake.answered) >= fake.answers):
                if not fake.dead:  # killed now: this request and every one in flight get no answer
                    fake.dead, fake.deaths = True, fake.deaths + 1
                    threading.Thread(target=fake.die, daemon=True).start()
                self.close_connection = True
                return
            fake.answered.append(_digest(body["messages"]))
            fake.changed.notify_all()
        self._answer()


def _digest(messages: list) -> str:
    return hashlib.sha256(json.dumps(messages, sort_keys=True).encode()).hexdigest()


def _sent(request: Request) -> str:
    """The digest FakeServer records for a request it answered."""
    return _digest(chat_messages(request.chat))


def _plan_request(i: int) -> Request:
    return Request(
        f"decompose/{i}/0",
        (Message("user", (f"task {i}: list the sub-tasks.",)),),
        plan_model(2).model_json_schema(),
        SamplingSettings(max_tokens=32),
    )


def test_answers_are_stored_as_they_arrive(sample_dataset, tmp_path):
    """`tread decompose` of four episodes with every request in flight at once; the server fails
    episode 3's (HTTP 500, nothing waited for) once the other three were answered: the run stops
    (exit 3) with their answers stored, as a killed run would leave them; a rerun sends only it."""
    instruction = open_lerobot_v3(sample_dataset)[3].instruction
    assert all(ep.instruction != instruction for ep in open_lerobot_v3(sample_dataset)[:3])
    fake = FakeServer(fail=(instruction, 500, 3))
    out = tmp_path / "out"
    command = [
        "decompose",
        "--dataset",
        str(sample_dataset),
        "--output",
        str(out),
        "--set",
        "in_flight=4",
        "--set",
        "backend.name=openai",
        "--set",
        f"backend.options.url={fake.url}",
        "--set",
        "backend.options.concurrency=4",
        "--set",
        "backend.options.retries=0",
        "--set",
        "backend.options.server_wait_s=0",
    ]
    try:
        result = CliRunner().invoke(app, command)
        assert result.exit_code == 3 and "HTTP 500" in result.output, result.output
        stored = RequestCache(out / CACHE_FILE)  # another connection, as a new process would open it
        assert stored.stats().entries == 3 and fake.posts == 4
        stored.close()
        labels = read_labels(out / "labels.jsonl")
        assert sorted(i for i, rec in labels.items() if rec.finished("decompose")) == [0, 1, 2]

        fake.fail = None
        result = CliRunner().invoke(app, command)
        assert result.exit_code == 0, result.output
        assert fake.posts == 5 and len(fake.answered) == 4  # one more request: episode 3's
        stats = RequestCache(out / CACHE_FILE).stats()
        assert (
            stats.entries == 4 and stats.resent == 0 and [(h, m) for _, h, m in stats.runs] == [(0, 4), (0, 1)]
        )  # the finished: not asked
        assert all(rec.finished("decompose") for rec in read_labels(out / "labels.jsonl").values())
    finally:
        fake.stop()


def test_a_server_restarted_mid_call_is_waited_for(caplog):
    """The server dies after two answers and is back on the same port 3 s later: generate waits and
    returns every answer; each request was answered exactly once, two of them by the first server."""
    fake = FakeServer(answers=2, down_s=3.0)
    requests = [_plan_request(i) for i in range(8)]
    try:
        backend = OpenAIClientBackend(
            load_card(CARD), OpenAIOptions(url=fake.url, concurrency=2, retries=1, server_wait_s=60)
        )
        with caplog.at_level(logging.WARNING, logger="tread_local.backends.openai_client"):
            answers = backend.generate(requests)
        assert [a.request_id for a in answers] == [r.id for r in requests] and all(a.error is None for a in answers)
        # Each request answered once, two of them by the first server (which two depends on thread scheduling).
        assert fake.deaths == 1 and sorted(fake.answered) == sorted(_sent(r) for r in requests) and fake.first_life == 2
        messages = [r.getMessage() for r in caplog.records]
        assert sum(f"the server at {fake.url} does not answer" in m for m in messages) == 1, messages
        assert sum(f"the server at {fake.url} answers again" in m for m in messages) == 1, messages
    finally:
        fake.stop()


def test_a_server_that_stays_down_stops_the_call_naming_it(caplog):
    fake = FakeServer(answers=1)
    try:
        backend = OpenAIClientBackend(
            load_card(CARD), OpenAIOptions(url=fake.url, concurrency=1, retries=0, server_wait_s=2)
        )
        with pytest.raises(
            BackendStopped, match=rf"the server at {fake.url} has been unreachable for [0-9]+ s .*server_wait_s = 2"
        ):
            backend.generate([_plan_request(i) for i in range(3)])
        assert len(fake.answered) == 1 and fake.posts == 2  # the third was never sent
        assert any(f"the server at {fake.url} does not answer" in r.getMessage() for r in caplog.records)
    finally:
        fake.stop()


def test_4xx_stops_at_once_and_400_fails_its_request_alone():
    fake = FakeServer(fail=("task 1", 404, 0))
    try:
        backend = OpenAIClientBackend(
            load_card(CARD), OpenAIOptions(url=fake.url, concurrency=1, retries=2, server_wait_s=60)
        )
        with pytest.raises(BackendError, match=r"decompose/1/0.*HTTP 404") as stopped:
            backend.generate([_plan_request(1)])
        assert stopped.type is BackendError  # not BackendStopped: a rerun would not help
        assert fake.posts == 1  # neither the client nor the wait sends it again
        fake.fail = ("task 1", 400, 0)
        refused, fine = backend.generate([_plan_request(1), _plan_request(2)])
        assert "the server refused the request" in refused.error and fine.error is None and fake.posts == 3
    finally:
        fake.stop()


def test_a_server_that_stays_down_stops_the_run_resumably(sample_dataset, tmp_path):
    """`tread decompose` through a server that dies after one answer and stays down past server_wait_s:
    exit code 3, the error and how to resume; the finished episode's labels and answer are kept, and
    the same command through a server back on that port asks only for the others."""
    fake = FakeServer(answers=1)
    out = tmp_path / "out"
    command = [
        "decompose",
        "--dataset",
        str(sample_dataset),
        "--output",
        str(out),
        "--set",
        "in_flight=1",
        "--set",
        "episodes=[0, 1, 2]",
        "--set",
        "backend.name=openai",
        "--set",
        f"backend.options.url={fake.url}",
        "--set",
        "backend.options.retries=0",
        "--set",
        "backend.options.server_wait_s=2",
    ]
    try:
        result = CliRunner().invoke(app, command)
    finally:
        fake.stop()
    assert result.exit_code == 3, result.output
    output = " ".join(result.output.split())
    assert f"error: request decompose/1/0: the server at {fake.url} has been unreachable for" in output, output
    assert (
        f"everything finished so far is kept in {out / 'labels.jsonl'} and the request cache {out / CACHE_FILE}"
        in output
    )
    assert "run the same command again to resume" in output
    labels = read_labels(out / "labels.jsonl")
    assert labels[0].finished("decompose") and not any(i in labels and labels[i].finished("decompose") for i in (1, 2))
    cache = RequestCache(out / CACHE_FILE)
    assert cache.stats().entries == 1
    cache.close()
    first = fake.answered

    back = FakeServer(port=fake.port)
    try:
        result = CliRunner().invoke(app, command)
    finally:
        back.stop()
    assert result.exit_code == 0, result.output
    labels = read_labels(out / "labels.jsonl")
    assert all(labels[i].finished("decompose") for i in (0, 1, 2))
    assert len(back.answered) == 2 and not set(back.answered) & set(first)  # episode 0 was not asked again


def test_tread_serve_then_a_server_killed_mid_run_and_restarted(tiny_model, sample_dataset, tmp_path, caplog):
    """`tread serve` starts a server; `tread serve` is SIGKILLed as the run's third batch starts (its
    vLLM server ends with it), and a new `tread serve` is started on the same port. The same run
    waits for it (no rerun) and finishes every episode; no request answered before the kill is sent
    again. The second `tread serve` stops on SIGTERM, its server with it. (A server that stays
    down: test_a_server_that_stays_down_stops_the_run_resumably.)"""
    port = free_port()
    url = f"http://127.0.0.1:{port}/v1"
    logs = tmp_path / "serve.log", tmp_path / "serve2.log"
    serve = _tread_serve(port, logs[0])
    backend = None
    try:
        _wait_healthy(port, serve, logs[0])
        assert f"serving card '{CARD}' at {url}" in logs[0].read_text()
        cfg = run_config(sample_dataset, tmp_path / "out", {"name": "openai", "options": {"url": url}}, in_flight=1)
        backend = RestartsServer(
            load_card(CARD),
            OpenAIOptions(url=url, retries=1),
            victim=(serve, logs[0]),
            restart=lambda: _tread_serve(port, logs[1]),
        )
        with caplog.at_level(logging.WARNING, logger="tread_local.backends.openai_client"):
            summary = relabel(cfg, make_backend=lend(backend))
        assert serve.returncode == -signal.SIGKILL and backend.replacement.poll() is None
        backend.replacement.send_signal(signal.SIGTERM)
        assert backend.replacement.wait(120) == 0 and _ends(_server_pid(logs[1])), logs[1].read_text()[-3000:]
    finally:
        for process in (serve, backend and backend.replacement):
            if process is not None:
                _kill_group(process)
        for log in logs:  # their servers, where a failure left one running
            if log.exists() and "(PID" in log.read_text():
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(_server_pid(log), signal.SIGKILL)
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert summary.failed == 0 and summary.done == summary.episodes == len(labels) == len(
        open_lerobot_v3(sample_dataset)
    )
    assert all(rec.status == "done" for rec in labels.values())
    assert {"decompose/0/0", "decompose/1/0"} <= set(backend.before_kill) and "decompose/2/0" not in backend.before_kill
    sent = Counter(r.id for r in backend.requests)
    assert sent and max(sent.values()) == 1, sent  # nothing answered before the kill was asked again
    cache = RequestCache(cfg.output_dir / CACHE_FILE)
    stats = cache.stats()
    cache.close()
    assert stats.entries == len(sent) and stats.resent == 0  # every answer stored once
    assert {x.name for x in summary.exports} == {"D_A", "D_H", "D_L"}
    assert all((cfg.output_dir / name / "meta" / "info.json").exists() for name in ("D_A", "D_H"))
    messages = [r.getMessage() for r in caplog.records]
    assert sum(f"the server at {url} does not answer" in m for m in messages) == 1, messages
    assert sum(f"the server at {url} answers again" in m for m in messages) == 1, messages


def _tread_serve(port: int, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            str(Path(sys.executable).parent / "tread"),
            "serve",
            "--card",
            CARD,
            "--port",
            str(port),
            "--",
            *VLLM_TEST_ARGS,
        ],
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        env=os.environ | {"COLUMNS": "400"},
        start_new_session=True,
    )


def test_tread_serve_stopped_while_its_server_starts_leaves_nothing(tiny_model, tmp_path):
    """SIGTERM as soon as `tread serve` has started vLLM (long before it is ready): exit code 0, and
    the server process is gone with it."""
    serve = _tread_serve(free_port(), tmp_path / "serve.log")
    try:
        deadline, children = time.monotonic() + 120, []
        while not children and time.monotonic() < deadline and serve.poll() is None:
            children = [int(p) for p in Path(f"/proc/{serve.pid}/task/{serve.pid}/children").read_text().split()]
            time.sleep(0.1)
        assert children, (tmp_path / "serve.log").read_text()[-3000:]
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(120) == 0, (tmp_path / "serve.log").read_text()[-3000:]
        assert all(_ends(pid) for pid in children)
    finally:
        _kill_group(serve)


class RestartsServer(OpenAIClientBackend):
    """Records every request sent; as the request of episode 2's decomposition is about to be sent,
    SIGKILLs the whole server (its engine process too) and starts another on the same port."""

    backoff_max_s = 4.0  # poll the restarting server often: the test waits less after it is up

    def __init__(self, *args, victim: tuple[subprocess.Popen, Path], restart, **kwargs):
        super().__init__(*args, **kwargs)
        self.victim, self.restart = victim, restart
        self.replacement: subprocess.Popen | None = None
        self.requests: list[Request] = []
        self.before_kill: list[str] = []

    def submit(self, request):
        if self.replacement is None and request.id == "decompose/2/0":
            self.before_kill = [r.id for r in self.requests]
            serve, log = self.victim
            server = _server_pid(log)
            serve.kill()  # `tread serve` alone: its server, in a session of its own, must end with it
            serve.wait(30)
            assert _ends(server), f"the vLLM server (PID {server}) outlived its SIGKILLed tread serve"
            self.replacement = self.restart()
        self.requests.append(request)
        return super().submit(request)


def _wait_healthy(port: int, process: subprocess.Popen, log: Path, timeout_s: float = 600) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert process.poll() is None, f"tread serve exited: {log.read_text()[-3000:]}"
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as r:
                if r.status == 200 and "serving card" in log.read_text():
                    return
        except OSError:
            pass
        time.sleep(1)
    raise AssertionError(f"tread serve not ready in {timeout_s} s: {log.read_text()[-3000:]}")


def _server_pid(log: Path) -> int:
    """The vLLM server's PID, as `tread serve` reports it."""
    return int(re.search(r"\(PID (\d+)\)", log.read_text()).group(1))


def _ends(pid: int, timeout_s: float = 120) -> bool:
    """Whether process `pid` exits (a zombie counts) within timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.5)
    return False


def _kill_group(process: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(30)
