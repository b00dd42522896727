"""Backend names used in configs and model cards -> engine classes (imported only when chosen)."""

from __future__ import annotations

from importlib import import_module
from typing import Any

from tread_local.backends.base import Backend
from tread_local.cards import ModelCard

BACKENDS: dict[str, str] = {
    "transformers": "tread_local.backends.hf:TransformersBackend",
    "vllm": "tread_local.backends.vllm_engine:VllmBackend",
    "openai": "tread_local.backends.openai_server:OpenAIServerBackend",
}


def create_backend(name: str, card: ModelCard, options: dict[str, Any] | None = None) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r} (field 'backend'); known: {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name].split(":")
    return getattr(import_module(module), cls)(card, **(options or {}))
