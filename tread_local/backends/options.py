"""The backends: one pydantic model per backend of the settings its engine takes (`backend.options`
in a run config), checked where a run resolves its engine: a misspelt or wrong option is a one-line
config error naming the field, not a traceback at engine start. Each model also names its backend
once, with what the rest of the package needs to know of it (its engine class, its request
encoder, what it does), as class attributes. They live here, not in the engine modules, so that
checking a config or planning a run imports no engine (torch, vLLM, the openai client)."""

from __future__ import annotations

import typing
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: ClassVar[str]  # in configs (backend.name) and model cards (backend)
    engine: ClassVar[str]  # "module:class" of the engine, imported only when it is chosen
    # "module:function" turning a request into what is sent, where requests are prepared (the
    # runner's worker processes), so that the engine's process only sends it; None: sent as it is.
    encoder: ClassVar[str | None] = None
    runs_model: ClassVar[bool] = True  # False: a client or the dry run (a Ray worker takes no GPU for it)
    answers_from_model: ClassVar[bool] = True  # False: the dry run, whose answers are kept apart from a model's


class TransformersOptions(_Options):
    name = "transformers"
    engine = "tread_local.backends.hf:TransformersBackend"

    device: str = "cpu"  # a torch device: cpu, cuda, cuda:1...
    batch_size: int = Field(1, ge=1)  # requests (of the same sampling settings) generated together
    # CPU threads for torch in this whole process (None: torch's default, one per core). On a
    # shared or busy CPU, 1 can be several times faster than contending for every core.
    threads: int | None = Field(None, ge=1)


class VllmOptions(_Options):
    """vllm.LLM arguments the model card does not set. The common ones are named here; anything
    else vllm.LLM takes goes in `engine_args`, passed as it is (vLLM checks it when it starts)."""

    name = "vllm"
    engine = "tread_local.backends.vllm_engine:VllmBackend"

    separate_engine_process: bool = True  # vLLM's engine core in a child process (its default)
    tensor_parallel_size: int | None = Field(None, ge=1)
    gpu_memory_utilization: float | None = Field(None, gt=0.0, le=1.0)
    max_num_seqs: int | None = Field(None, ge=1)  # requests vLLM schedules together
    max_num_batched_tokens: int | None = Field(None, ge=1)
    enable_prefix_caching: bool | None = None
    enforce_eager: bool | None = None
    distributed_executor_backend: Literal["mp", "ray", "uni", "external_launcher"] | None = None
    kv_cache_memory_bytes: int | None = Field(None, ge=1)
    engine_args: dict[str, Any] = Field(default_factory=dict)

    def llm_args(self) -> dict[str, Any]:
        """The vllm.LLM keyword arguments these options set."""
        named = self.model_dump(exclude={"separate_engine_process", "engine_args"}, exclude_none=True)
        return named | self.engine_args


class OpenAIOptions(_Options):
    name = "openai"
    engine = "tread_local.backends.openai_client:OpenAIClientBackend"
    encoder = "tread_local.backends.openai_client:encode"  # media as data URLs
    runs_model = False  # a client of a server (pool)

    # The server's OpenAI API root (ending in /v1). A list is the ray executor's pool of servers:
    # worker n talks to url[n % len(url)].
    url: str | list[str] = "http://127.0.0.1:8000/v1"
    model: str | None = None  # the served model name; default: whichever of the card's name and weights it serves
    api_key: str = "EMPTY"
    concurrency: int = Field(8, ge=1)  # requests in flight at the server at once
    timeout_s: float = Field(600.0, gt=0.0)  # per request
    retries: int = Field(3, ge=0)  # the openai client's own retries, after the first try
    server_wait_s: float = Field(
        600.0, ge=0.0
    )  # then how long a request waits for a server that is down (0: not at all)


class DryRunOptions(_Options):
    """The dry run answers every request with the simplest answer its schema allows, without a
    model: to time the pipeline on your own data, or to check a config end to end. With
    `latency_s` it simulates an engine of `slots` request slots (benchmarks)."""

    name = "dryrun"
    engine = "tread_local.backends.dryrun:DryRunBackend"
    runs_model = False
    answers_from_model = False

    latency_s: float = Field(0.0, ge=0.0)  # seconds each request occupies a slot
    slots: int = Field(64, ge=1)  # requests answered at once when latency_s > 0


BackendOptions = TransformersOptions | VllmOptions | OpenAIOptions | DryRunOptions
OPTIONS: dict[str, type[BackendOptions]] = {options.name: options for options in typing.get_args(BackendOptions)}
BackendName = Literal[tuple(OPTIONS)]  # what a run config's backend.name may be
CardBackend = Literal[tuple(name for name, options in OPTIONS.items() if options.answers_from_model)]  # a card's
