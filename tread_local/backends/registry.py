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


def _load(target: str) -> Any:
    module, name = target.split(":")
    return getattr(import_module(module), name)


def backend_class(name: str) -> type[Backend]:
    if name not in OPTIONS:
        raise ConfigError(f"unknown backend {name!r} (field 'backend.name'); known: {', '.join(OPTIONS)}")
    return _load(OPTIONS[name].engine)


def request_encoder(name: str) -> Callable[[Request], Request] | None:
    """The backend's request encoder, without importing its engine (torch, vLLM); None: none needed."""
    encoder = OPTIONS[name].encoder
    return None if encoder is None else _load(encoder)


def create_backend(name: str, card: ModelCard, options: BackendOptions | None = None) -> Backend:
    """The engine `name` for the card, with its typed options (default: all defaults)."""
    cls = backend_class(name)
    return cls(card, options if options is not None else OPTIONS[name]())
