"""Start vLLM's OpenAI-compatible server with the settings a model card implies, and wait until
it answers `/health`. Used by `tread serve` and by the tests (one server per test session). The
server never outlives the thread that started it (Linux: PR_SET_PDEATHSIG)."""

from __future__ import annotations

import collections
import contextlib
import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from tread_local.backends.vllm_engine import (
    cpu_memory_settings,
    engine_settings,
    lora_name,
)
from tread_local.cards import ModelCard, weights_error
from tread_local.errors import TreadError

MAX_CLIP_FPS = 30  # vLLM's cap; a clip sampled faster (an episode under min_frames/30 s) is thinned by the server


class ServerError(TreadError, RuntimeError):
    pass


def server_command(
    card: ModelCard, host: str = "127.0.0.1", port: int = 8000, extra_args: list[str] | None = None
) -> list[str]:
    """The vLLM server's command line: the card's engine settings as flags; it serves the card's
    name and its weights' name (what `vllm serve <weights>` would), and the card's LoRA adapter
    under `lora_name(card)`; it reports cached tokens."""
    given = {a.removeprefix("--").split("=", 1)[0].replace("-", "_") for a in extra_args or () if a.startswith("--")}
    settings = engine_settings(card) | cpu_memory_settings(card, given)
    argv = [sys.executable, "-m", "vllm.entrypoints.openai.api_server", "--host", host, "--port", str(port)]
    argv += ["--served-model-name", card.name, *([card.weights] if card.weights != card.name else [])]
    for key, value in settings.items():
        flag = f"--{key.replace('_', '-')}"
        if isinstance(value, bool):
            argv += [flag if value else f"--no-{flag[2:]}"]
        elif value is not None:
            argv += [flag, json.dumps(value) if isinstance(value, dict) else str(value)]
    if card.adapter is not None:  # served beside the base model, under the name the openai backend asks for
        argv += ["--lora-modules", f"{lora_name(card)}={card.adapter_path()}"]
    # Keep every frame of a video: tread-local has sampled them. vLLM's Qwen2-VL loader resamples
    # at `fps` (default 2) and ignores num_frames; other loaders take num_frames. Usage then also
    # says how many prompt tokens the prefix cache served.
    argv += [
        "--media-io-kwargs",
        json.dumps({"video": {"fps": MAX_CLIP_FPS, "num_frames": -1}}),
        "--enable-prompt-tokens-details",
    ]
    return argv + list(extra_args or [])


@dataclass
class Server:
    process: subprocess.Popen[bytes]
    url: str  # the OpenAI API root, ending in /v1

    @property
    def pid(self) -> int:
        return self.process.pid

    def stop(self, timeout_s: float = 30.0) -> None:
        """Terminate the server's process group (SIGTERM, then SIGKILL) and wait for the server."""
        if self.process.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.process.wait()

    def _signal(self, sig: signal.Signals) -> None:
        with contextlib.suppress(ProcessLookupError):  # gone already
            os.killpg(self.process.pid, sig)  # the server leads its own group: its engine processes too


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with(parent: int) -> Callable[[], None]:
    """What the server runs before exec (Linux): a SIGTERM when the thread that started it dies,
    even by SIGKILL, so that no server outlives `tread serve` or a test session. The function is
    looked up here, before the fork: the child only calls it."""
    prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform == "linux" else None

    def arrange() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # it died before that took effect
            os._exit(1)

    return arrange


def start_server(
    card: ModelCard,
    host: str = "127.0.0.1",
    port: int = 8000,
    extra_args: list[str] | None = None,
    log: Path | None = None,
    ready_timeout_s: float = 600.0,
) -> Server:
    """Start the server and return once `/health` answers 200, or raise ServerError naming the root
    cause from its output. `log`: a file its output is appended to (default: this process's stdout)."""
    weights = card.weights_path()
    if weights.startswith("/") and not Path(weights).exists():
        raise ServerError(weights_error(card, FileNotFoundError(weights)))
    env = os.environ | {"HF_HUB_OFFLINE": "1"}  # never download weights
    out: Any = log.open("ab") if log is not None else subprocess.PIPE
    # Its own session (so its own process group: a terminal's Ctrl-C reaches this process, which
    # stops it), ended by the kernel when this thread dies.
    process = subprocess.Popen(
        server_command(card, host, port, extra_args),
        env=env,
        stdout=out,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_die_with(os.getpid()),  # it calls one C function, looked up before the fork
    )
    relay = None if log is not None else _Relay(process.stdout)  # type: ignore[arg-type]
    server = Server(process, f"http://{host}:{port}/v1")
    try:
        _wait_ready(server, card, f"http://{host}:{port}/health", ready_timeout_s, log, relay)
    except BaseException:  # not ready, or interrupted (Ctrl-C, tread serve's SIGTERM) while it starts
        server.stop()
        raise
    return server


def _wait_ready(
    server: Server, card: ModelCard, health: str, timeout_s: float, log: Path | None, relay: _Relay | None
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.process.poll() is not None:
            if relay is not None:
                relay.join(5)  # its last lines
            raise ServerError(
                _failure(
                    f"the vLLM server for card {card.name!r} exited with code {server.process.returncode}", log, relay
                )
            )
        try:
            with urllib.request.urlopen(health, timeout=5) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise ServerError(
        _failure(f"the vLLM server for card {card.name!r} was not ready within {timeout_s:.0f} s", log, relay)
    )


class _Relay(threading.Thread):
    """Copies the server's output to this process's stdout as it comes, keeping its last lines."""

    def __init__(self, source: IO[bytes]) -> None:
        super().__init__(name="vllm-server-output", daemon=True)
        self.source, self.last = source, collections.deque[str](maxlen=200)
        self.start()

    def run(self) -> None:
        out = getattr(sys.stdout, "buffer", None)
        for line in iter(self.source.readline, b""):
            self.last.append(line.decode(errors="replace").rstrip("\n"))
            if out is not None:
                out.write(line)
                out.flush()
            else:
                sys.stdout.write(line.decode(errors="replace"))


# An exception's line in a traceback, after any "(EngineCore_DP0 pid=12)" prefix vLLM's processes add.
_EXCEPTION_LINE = re.compile(r"^\s*(?:\([^)]*\)\s*)?([A-Za-z_][\w.]*(?:Error|Exception): \S.*)$")


def _failure(what: str, log: Path | None, relay: _Relay | None) -> str:
    """`what`, with the first exception in the server's last lines (the root cause: vLLM re-raises
    it as "Engine core initialization failed", after) and, for a log file, where to read more."""
    if relay is not None:
        lines = list(relay.last)
    else:
        lines = log.read_text(errors="replace").splitlines()[-200:] if log is not None and log.exists() else []
    cause = next((m[1].strip() for m in map(_EXCEPTION_LINE.match, lines) if m), None)
    text = what + (f": {cause}" if cause else "")
    if log is not None and lines:
        text += f"; end of its log ({log}):\n" + "\n".join(lines[-15:])
    return text
