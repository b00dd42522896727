"""Session-wide fixtures: the tiny model and the sample dataset are built once per test session."""

from __future__ import annotations

import os
from concurrent.futures import Future
from pathlib import Path

import pytest

from tread_local.backends.base import Backend, answered
from tread_local.backends.dryrun import answer_text
from tread_local.query import Answer, Request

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


# vLLM on this CPU: eager mode, the worker in the server process; its KV cache is the card's
# (cpu_kv_cache_gib), as a user's is: no VLLM_* variable is set.
VLLM_TEST_ARGS = ["--enforce-eager", "--distributed-executor-backend", "uni"]
# The pytest-xdist group of every test that starts vLLM (pyproject.toml runs two workers): they run one after
# another on one worker, which starts the session's server and engine once, and no two vLLM engines (each binds
# its threads to the first core) share the CPU.
VLLM_GROUP = "vllm"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Each test without a group is in its file's: a file runs whole on one worker. The vLLM group goes first, so
    the longest chain of tests starts at once and the other worker takes the files meanwhile."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    items.sort(key=lambda item: item.get_closest_marker("xdist_group").args[0] != VLLM_GROUP)  # stable


@pytest.fixture(scope="session")
def vllm_server(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    """A real vLLM OpenAI server for the tiny card, started once per session, stopped by PID."""
    from tread_local.backends.vllm_server import start_server
    from tread_local.cards import load_card

    log = tmp_path_factory.mktemp("vllm_server") / "server.log"
    server = start_server(load_card("tiny-qwen2.5-vl"), port=free_port(), extra_args=VLLM_TEST_ARGS, log=log)
    yield server
    server.stop()
    assert server.process.poll() is not None, f"vLLM server PID {server.pid} still running"


@pytest.fixture(scope="session")
def vllm_engine(tiny_model: Path):
    """The in-process vLLM engine for the tiny card (its engine core in this process too)."""
    from tread_local.backends.options import VllmOptions
    from tread_local.backends.vllm_engine import VllmBackend
    from tread_local.cards import load_card

    options = VllmOptions(separate_engine_process=False, enforce_eager=True, distributed_executor_backend="uni")
    engine = VllmBackend(load_card("tiny-qwen2.5-vl"), options)
    yield engine
    engine.close()


class CountingBackend(Backend):
    """Wraps a real backend and records every request it is asked to answer."""

    def __init__(self, inner: Backend) -> None:
        self.inner, self.requests = inner, []
        self.capacity = inner.capacity

    def submit(self, request: Request) -> Future[Answer]:
        self.requests.append(request)
        return self.inner.submit(request)

    def close(self) -> None:
        self.inner.close()


class SchemaAnswers(Backend):
    """Answers every request at once with the dry run's answer (a simple one its JSON schema allows,
    tread_local/backends/dryrun.py): for tests about data and runs, not about a model."""

    def __init__(self) -> None:
        self.requests: list[Request] = []

    def submit(self, request: Request) -> Future[Answer]:
        self.requests.append(request)
        return answered(Answer(request.id, answer_text(request), 1, 1, 0.0))
