"""Backend names used in configs and model cards -> engine classes (imported only when chosen)."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from typing import Any

from tread_local.backends.base import Backend
from tread_local.backends.options import OPTIONS, BackendOptions
from tread_local.cards import ModelCard
from tread_local.errors import ConfigError
from tread_local.query import Request

BACKENDS: dict[str, str] = {
    "transformers": "tread_local.backends.hf:TransformersBackend",
    "vllm": "tread_local.backends.vllm_engine:VllmBackend",
    "openai": "tread_local.backends.openai_server:OpenAIServerBackend",
    "dryrun": "tread_local.backends.dryrun:DryRunBackend",
}
assert BACKENDS.keys() == OPTIONS.keys()
# What a backend's requests are turned into where they are prepared (the runner's worker processes),
# so that its own process only sends them: media as data URLs for a server. Others take them as they are.
ENCODERS: dict[str, str] = {
    "openai": "tread_local.backends.openai_server:encode",
}


def _load(target: str) -> Any:
    module, name = target.split(":")
    return getattr(import_module(module), name)


def backend_class(name: str) -> type[Backend]:
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend {name!r} (field 'backend.name'); known: {', '.join(BACKENDS)}")
    return _load(BACKENDS[name])


def request_encoder(name: str) -> Callable[[Request], Request] | None:
    """The backend's request encoder, without importing its engine (torch, vLLM); None: none needed."""
    return _load(ENCODERS[name]) if name in ENCODERS else None


def create_backend(name: str, card: ModelCard, options: BackendOptions | None = None) -> Backend:
    """The engine `name` for the card, with its typed options (default: all defaults)."""
    cls = backend_class(name)
    return cls(card, options if options is not None else OPTIONS[name]())
