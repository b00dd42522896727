"""The vLLM engines for real: a vLLM OpenAI server and the in-process engine, both running the
tiny model on the CPU; relabel runs go through each, faults are caused for real."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import VLLM_TEST_ARGS, free_port

from tread_local.backends.base import Answer, BackendError, Image, Message, Request, SamplingSettings
from tread_local.backends.hf import TransformersBackend
from tread_local.backends.openai_server import OpenAIServerBackend
from tread_local.cards import card_files, load_card
from tread_local.config import load_config
from tread_local.labels import read_labels
from tread_local.runner import Runner
from tread_local.schemas import plan_model
from tread_local.serve import server_command
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.stages.base import StageContext
from tread_local.stages.decompose import DecomposeStage
from tread_local.stages.segment import SegmentStage

CARD = "tiny-qwen2.5-vl"
# Seeded sampling, as in test_pipeline: plans of several sub-tasks exercise more of the pipeline.
SAMPLED = {"temperature": 1.0, "seed": 0}


def run_config(dataset: Path, out: Path, backend: dict, **extra) -> object:
    return load_config(None, {"dataset": str(dataset), "output": str(out), "backend": backend, "sampling": SAMPLED} | extra)


def server_backend(server, **options) -> dict:
    return {"name": "openai", "options": {"url": server.url, "concurrency": 4} | options}


@pytest.fixture(scope="module")
def server_run(vllm_server, sample_dataset, tmp_path_factory):
    cfg = run_config(sample_dataset, tmp_path_factory.mktemp("srv") / "out", server_backend(vllm_server), batch_size=2)
    runner = Runner(cfg)
    try:
        summary = runner.run()
    finally:
        runner.close()
    return summary, read_labels(cfg.output_dir / "labels.jsonl")


@pytest.fixture(scope="module")
def engine_run(vllm_engine, sample_dataset, tmp_path_factory):
    cfg = run_config(sample_dataset, tmp_path_factory.mktemp("eng") / "out", {"name": "vllm"}, batch_size=2)
    summary = Runner(cfg, backend=vllm_engine).run()
    return summary, read_labels(cfg.output_dir / "labels.jsonl")


def test_server_command_follows_the_card():
    card = load_card("qwen2.5-vl-7b-instruct")
    argv = server_command(card, port=8123, extra_args=["--tensor-parallel-size", "2"])
    flags = {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--") and not argv[i + 1].startswith("--")}
    assert argv[:3] == [sys.executable, "-m", "vllm.entrypoints.openai.api_server"]
    assert flags["--model"] == card.weights and flags["--dtype"] == "bfloat16" and flags["--max-model-len"] == "32768"
    assert flags["--host"] == "127.0.0.1" and flags["--port"] == "8123" and flags["--tensor-parallel-size"] == "2"
    assert argv[argv.index("--served-model-name") + 1 : argv.index("--served-model-name") + 3] == [card.name, card.weights]
    limits = json.loads(flags["--limit-mm-per-prompt"])
    assert limits["video"]["count"] == card.media_per_prompt.videos and limits["video"]["num_frames"] == card.video.max_frames
    assert limits["image"]["count"] == card.media_per_prompt.images
    assert json.loads(flags["--structured-outputs-config"]) == {"backend": "xgrammar", "disable_any_whitespace": True}
    budgets = json.loads(flags["--mm-processor-kwargs"])
    assert budgets["videos_kwargs"]["size"]["longest_edge"] == card.video.pixels.max_pixels
    assert budgets["videos_kwargs"]["do_sample_frames"] is False
    assert "--enable-prompt-tokens-details" in argv


@pytest.mark.parametrize("which", ["server", "engine"])
def test_relabel_end_to_end(which, server_run, engine_run, sample_dataset):
    summary, labels = server_run if which == "server" else engine_run
    episodes = open_lerobot_v3(sample_dataset)
    assert summary.failed == 0 and summary.done == len(episodes) == len(labels)
    for rec in labels.values():
        assert rec.status == "done" and rec.segments and rec.plan
        assert {p.backend for p in rec.provenance.values()} == {"openai" if which == "server" else "vllm"}
        assert all(rec.usage[s].prompt_tokens > 0 and rec.usage[s].completion_tokens > 0 for s in rec.usage)
    assert {x.name for x in summary.exports} == {"D_A", "D_H"}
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
            "openai": OpenAIServerBackend(card, url=vllm_server.url).generate(requests),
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
    return Request("long", (Message("user", ("pick up the red bowl " * 2000,)),), plan_model(2).model_json_schema(), SamplingSettings(max_tokens=32))


def _short_request(pixels: np.ndarray) -> Request:
    return Request("short", (Message("user", (Image(pixels), "List the sub-tasks.")),), plan_model(2).model_json_schema(), SamplingSettings(max_tokens=64))


@pytest.mark.parametrize("which", ["server", "engine"])
def test_a_prompt_longer_than_the_context_fails_alone(which, vllm_server, vllm_engine, sample_dataset):
    ep = open_lerobot_v3(sample_dataset)[0]
    backend = OpenAIServerBackend(load_card(CARD), url=vllm_server.url) if which == "server" else vllm_engine
    long, short = backend.generate([_long_request(), _short_request(ep.frames(ep.cameras[0], [0])[0])])
    assert long.error and ("context length" in long.error or "maximum model length" in long.error), long.error
    assert short.error is None and json.loads(short.text)


def test_the_runner_fails_only_the_episode_whose_prompt_is_too_long(vllm_server, sample_dataset, tmp_path):
    class Overflowing(OpenAIServerBackend):
        def generate(self, requests):
            return [Answer.refused(r.id, "too long") if r.id == "decompose/1/0" else a for r, a in zip(requests, super().generate(requests), strict=True)]

    cfg = run_config(sample_dataset, tmp_path / "out", server_backend(vllm_server), episodes=[0, 1])
    summary = Runner(cfg, backend=Overflowing(load_card(CARD), url=vllm_server.url)).run()
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    assert labels[0].status == "done" and labels[1].status == "failed" and summary.failed == 1
    assert "episode 1" in labels[1].error and "decompose/1/0" in labels[1].error and "too long" in labels[1].error


def test_a_video_over_the_card_frame_limit_is_subsampled_and_recorded(vllm_server, sample_dataset, tmp_path):
    data = yaml.safe_load(card_files()[CARD].read_text())
    data["video"]["max_frames"] = 6
    card_path = tmp_path / "short-memory.yaml"
    card_path.write_text(yaml.safe_dump(data))
    cfg = run_config(sample_dataset, tmp_path / "out", server_backend(vllm_server), episodes=[0], model={"card": str(card_path)})
    summary = Runner(cfg).run()
    rec = read_labels(cfg.output_dir / "labels.jsonl")[0]
    assert summary.done == 1 and rec.video.frames == 6 and rec.video.subsampled
    assert rec.video.fps < rec.video.requested_fps


def test_unreachable_server_is_named(tiny_model):
    url = f"http://127.0.0.1:{free_port()}/v1"
    with pytest.raises(BackendError, match=rf"no OpenAI-compatible server answers at {url}.*tread serve --card {CARD}"):
        OpenAIServerBackend(load_card(CARD), url=url, retries=0)


def test_a_server_serving_another_model_is_refused(vllm_server):
    other = load_card("qwen2.5-vl-7b-instruct")
    with pytest.raises(BackendError, match=r"serves \['tiny-qwen2.5-vl'.*not 'qwen2.5-vl-7b-instruct'"):
        OpenAIServerBackend(other, url=vllm_server.url)
    assert OpenAIServerBackend(other, url=vllm_server.url, model=CARD).model == CARD  # named explicitly: allowed


class FlakyServer(BaseHTTPRequestHandler):
    """An OpenAI-compatible endpoint that fails the first `failures` completions with 503."""

    failures = 2
    posts = 0
    delay_s = 0.0

    def log_message(self, *args):
        pass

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
        message = {"role": "assistant", "content": '{"subtasks":["grasp the cup"]}'}
        usage = {"prompt_tokens": 12, "completion_tokens": 9, "total_tokens": 21}
        self._send(200, {"id": "x", "object": "chat.completion", "created": 0, "model": CARD, "usage": usage,
                         "choices": [{"index": 0, "message": message, "finish_reason": "stop"}]})


def test_5xx_answers_and_timeouts_are_retried_with_backoff():
    http = ThreadingHTTPServer(("127.0.0.1", 0), FlakyServer)
    threading.Thread(target=http.serve_forever, daemon=True).start()
    try:
        backend = OpenAIServerBackend(load_card(CARD), url=f"http://127.0.0.1:{http.server_port}/v1", retries=3)
        (answer,) = backend.generate([_long_request()])
        assert answer.error is None and json.loads(answer.text) == {"subtasks": ["grasp the cup"]}
        assert FlakyServer.posts == 3  # two retries, then the answer
        FlakyServer.posts, FlakyServer.failures = 0, 10
        with pytest.raises(BackendError, match="HTTP 503"):
            OpenAIServerBackend(load_card(CARD), url=f"http://127.0.0.1:{http.server_port}/v1", retries=1).generate([_long_request()])
        assert FlakyServer.posts == 2
        FlakyServer.posts, FlakyServer.failures, FlakyServer.delay_s = 0, 0, 3.0
        slow = OpenAIServerBackend(load_card(CARD), url=f"http://127.0.0.1:{http.server_port}/v1", retries=1, timeout_s=0.5)
        with pytest.raises(BackendError, match="timed out"):
            slow.generate([_long_request()])
        assert FlakyServer.posts == 2
    finally:
        http.shutdown()


def test_tread_serve_then_a_server_killed_mid_run(vllm_server, tiny_model, sample_dataset, tmp_path):
    """`tread serve` starts a server; it is SIGKILLed (with its engine) as the run's third batch starts.
    The run stops with a clear error, the finished episodes stay finished, and a rerun (through
    another server) resumes without asking for them again."""
    port = free_port()
    log = (tmp_path / "serve.log").open("wb")
    serve = subprocess.Popen([str(Path(sys.executable).parent / "tread"), "serve", "--card", CARD, "--port", str(port), "--", *VLLM_TEST_ARGS],
                             stdout=log, stderr=subprocess.STDOUT, env=os.environ | {"COLUMNS": "400"}, start_new_session=True)
    try:
        _wait_healthy(port, serve, tmp_path / "serve.log")
        assert f"serving card '{CARD}' at http://127.0.0.1:{port}/v1" in (tmp_path / "serve.log").read_text()
        cfg = run_config(sample_dataset, tmp_path / "out", server_backend(vllm_server), batch_size=1)
        killer = KillsOnCall(load_card(CARD), url=f"http://127.0.0.1:{port}/v1", retries=1, victim=serve)
        with pytest.raises(BackendError, match=f"127.0.0.1:{port}"):
            Runner(cfg, backend=killer).run()
        assert serve.returncode == -signal.SIGKILL
    finally:
        _kill_group(serve)
    labels = read_labels(cfg.output_dir / "labels.jsonl")
    finished = {i for i, r in labels.items() if r.finished("decompose")}
    assert finished == {0, 1}, finished
    stamps = {i: labels[i].provenance["decompose"].finished_at for i in finished}
    rerun = CountingServer(load_card(CARD), url=vllm_server.url)
    summary = Runner(cfg, backend=rerun).run()
    assert summary.done == len(labels) and not any(r.id in ("decompose/0/0", "decompose/1/0") for r in rerun.requests)
    after = read_labels(cfg.output_dir / "labels.jsonl")
    assert {i: after[i].provenance["decompose"].finished_at for i in finished} == stamps


class KillsOnCall(OpenAIServerBackend):
    def __init__(self, *args, victim: subprocess.Popen, **kwargs):
        super().__init__(*args, **kwargs)
        self.victim, self.calls = victim, 0

    def generate(self, requests):
        self.calls += 1
        if self.calls == 3:  # SIGKILL the whole server, its engine process too
            _kill_group(self.victim)
        return super().generate(requests)


class CountingServer(OpenAIServerBackend):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.requests: list[Request] = []

    def generate(self, requests):
        self.requests.extend(requests)
        return super().generate(requests)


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


def _kill_group(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait(30)
