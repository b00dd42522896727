"""The run's engine: a run config resolved once into a frozen spec (the card with the config's
overrides, the backend's name, its typed options, the sampling settings), and the engine itself,
started only when a request needs an answer (a resume whose answers are all stored starts none)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from tread_local.backends.base import Backend, BackendError
from tread_local.backends.options import OPTIONS, BackendName, BackendOptions
from tread_local.backends.registry import create_backend
from tread_local.cache import model_identity
from tread_local.cards import CardError, ModelCard, load_card, weights_error
from tread_local.config import RunConfig
from tread_local.errors import ConfigError, validation_lines
from tread_local.query import SamplingSettings


@dataclass(frozen=True)
class EngineSpec:
    card: ModelCard  # the config's card with its weights / adapter overrides
    backend: BackendName  # the config's backend.name, else the card's
    options: BackendOptions  # backend.options, typed for that backend
    sampling: SamplingSettings  # the card's defaults with the config's overrides

    def create(self) -> Backend:
        return create_backend(self.backend, self.card, self.options)

    def check_weights(self) -> None:
        """Raise BackendError (how to get them) when the backend runs the model here and its weights
        are not on this machine: before a run creates anything, not at its first request."""
        if OPTIONS[self.backend].runs_model and self.card.weights_folder() is None:
            raise BackendError(weights_error(self.card, FileNotFoundError(self.card.weights_path())))

    def identity(self) -> dict[str, Any]:
        """What decides the answers besides the request (request cache keys, stage fingerprints):
        the model's identity. The dry run's answers are no model's: they are kept apart."""
        identity = model_identity(self.card)
        return identity if OPTIONS[self.backend].answers_from_model else {**identity, "answered_by": self.backend}


def engine_spec(config: RunConfig, where: str = "config") -> EngineSpec:
    """The config's engine, checked: an unknown card, or a backend option that backend does not take
    or whose value is wrong, is a ConfigError naming the field (`where`: the config file)."""
    try:
        card = load_card(config.model.card)
    except CardError as e:
        raise ConfigError(f"{where}: field 'model.card': {e}") from None
    update = {
        key: value for key, value in (("weights", config.model.weights), ("adapter", config.model.adapter)) if value
    }
    card = card.model_copy(update=update) if update else card
    name: BackendName = config.backend.name or card.backend
    try:
        options = OPTIONS[name].model_validate(config.backend.options)
    except ValidationError as e:
        raise ConfigError("\n".join(validation_lines(e, where, prefix=("backend", "options")))) from None
    if isinstance(getattr(options, "url", None), list):
        urls = options.url  # type: ignore[union-attr]
        if config.executor.kind != "ray":
            raise ConfigError(
                f"{where}: field 'backend.options.url': a list of servers ({urls!r}) is for the ray executor, whose "
                "worker n talks to url[n % len(url)]; a local run talks to one server: give one URL, or set "
                "executor.kind=ray"
            )
        if not urls:
            raise ConfigError(f"{where}: field 'backend.options.url': an empty list of servers")
    return EngineSpec(card, name, options, run_sampling(card, config))


def run_sampling(card: ModelCard, config: RunConfig) -> SamplingSettings:
    """The card's sampling defaults with the config's overrides."""
    return card.sampling.model_copy(update=config.sampling.model_dump(exclude_none=True))


class Engine:
    """The spec's backend, made by `make` (default: the registry's engine) at the first `backend`
    access, i.e. when the first request without a stored answer is sent."""

    def __init__(self, spec: EngineSpec, make: Callable[[EngineSpec], Backend] | None = None) -> None:
        self.spec, self._make = spec, make or EngineSpec.create
        self._backend: Backend | None = None
        self.load_seconds = 0.0  # starting it, in this process

    @property
    def started(self) -> bool:
        return self._backend is not None

    @property
    def backend(self) -> Backend:
        if self._backend is None:
            t0 = time.perf_counter()
            self._backend = self._make(self.spec)
            self.load_seconds += time.perf_counter() - t0
        return self._backend

    def close(self) -> None:
        if self._backend is not None:
            self._backend.close()
            self._backend = None
