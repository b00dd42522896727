"""Session-wide fixtures: the tiny model and the sample dataset are built once per test session."""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

import pytest

from tread_local.backends.base import Answer, AnswerCallback, Backend, Request

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests must never reach a hub
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def tread_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private TREAD_HOME, so the tiny card's weights path points into this session's temp folder."""
    home = tmp_path_factory.mktemp("tread_home")
    mp = pytest.MonkeyPatch()
    mp.setenv("TREAD_HOME", str(home))
    yield home
    mp.undo()


@pytest.fixture(scope="session")
def tiny_model(tread_home: Path) -> Path:
    from tread_local.cards import load_card
    from tread_local.tiny import build_tiny

    return build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tread_local.sample_data import generate_sample_dataset

    return generate_sample_dataset(tmp_path_factory.mktemp("sample") / "sample", episodes=4, seed=0)


@pytest.fixture(scope="module")
def one_torch_thread():
    """Training modules on 2 shared cores: one torch thread contends least (restored afterwards)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# vLLM on this CPU: eager mode, the worker in the server process, 1 GiB of KV cache.
VLLM_TEST_ARGS = ["--enforce-eager", "--distributed-executor-backend", "uni"]
os.environ.setdefault("VLLM_CPU_KVCACHE_SPACE", "1")


@pytest.fixture(scope="session")
def vllm_server(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    """A real vLLM OpenAI server for the tiny card, started once per session, stopped by PID."""
    from tread_local.cards import load_card
    from tread_local.serve import start_server

    log = tmp_path_factory.mktemp("vllm_server") / "server.log"
    server = start_server(load_card("tiny-qwen2.5-vl"), port=free_port(), extra_args=VLLM_TEST_ARGS, log=log)
    yield server
    server.stop()
    assert server.process.poll() is not None, f"vLLM server PID {server.pid} still running"


@pytest.fixture(scope="session")
def vllm_engine(tiny_model: Path):
    """The in-process vLLM engine for the tiny card (its engine core in this process too)."""
    from tread_local.backends.vllm_engine import VllmBackend
    from tread_local.cards import load_card

    engine = VllmBackend(load_card("tiny-qwen2.5-vl"), separate_engine_process=False, enforce_eager=True, distributed_executor_backend="uni")
    yield engine
    engine.close()


class CountingBackend(Backend):
    """Wraps a real backend and records every request it is asked to answer."""

    name = "counting"

    def __init__(self, inner: Backend) -> None:
        self.inner, self.requests = inner, []

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        self.requests.extend(requests)
        return self.inner.generate(requests, on_answer=on_answer)

    def close(self) -> None:
        self.inner.close()


class SchemaAnswers(Backend):
    """Answers every request at once with the simplest answer its JSON schema allows (distinct
    strings, the first and last allowed time): for tests about data and runs, not about a model."""

    name = "schema-answers"

    def __init__(self) -> None:
        self.requests: list[Request] = []

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        self.requests.extend(requests)
        answers = [Answer(r.id, json.dumps(_fill(r.schema, r.schema, itertools.count())), 1, 1, 0.0) for r in requests]
        for i, answer in enumerate(answers):
            if on_answer:
                on_answer(i, answer)
        return answers


def _fill(node: dict, root: dict, names: itertools.count) -> object:
    if "$ref" in node:
        return _fill(root["$defs"][node["$ref"].rsplit("/", 1)[1]], root, names)
    if "const" in node:
        return node["const"]
    if "enum" in node:
        return node["enum"][-1] if next(names) % 2 else node["enum"][0]  # a start, then an end
    if node.get("type") == "object":
        return {key: _fill(sub, root, names) for key, sub in node["properties"].items()}
    if node.get("type") == "array":
        return [_fill(node["items"], root, names) for _ in range(max(node.get("minItems", 1), 1))]
    if node.get("type") == "string":
        return f"variant {next(names)} of the answer"
    raise ValueError(f"no simple answer for schema {node}")
