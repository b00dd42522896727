"""The vLLM engine in this process, fed continuously: one engine thread adds each submitted request
to vLLM's engine as it arrives (rendered exactly as `LLM.generate` renders it) and steps the engine
while it holds any, so vLLM schedules whatever is in flight together (continuous batching,
automatic prefix caching of the shared few-shot prefix) and never waits for a batch to fill.
Answers are constrained by vLLM's structured outputs with the request's own JSON schema. A card's
LoRA adapter goes with every request (vLLM's LoRA support: `enable_lora`, a LoRARequest).

`vllm` is imported only when this backend is chosen. vLLM starts a separate engine process by
default; scripts that build this backend then need an `if __name__ == "__main__":` guard
(the `tread` command has one). `separate_engine_process=False` keeps everything in this process.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import itertools
import logging
import os
import queue
import threading
import time
from collections.abc import Iterable
from concurrent.futures import Future
from typing import Any

from tread_local.backends.base import Backend, BackendError, BackendStopped, take_queued
from tread_local.backends.options import VllmOptions
from tread_local.backends.qwen_inputs import (
    conversation,
    processor_kwargs,
    video_metadata,
)
from tread_local.cards import CardError, ModelCard, weights_error
from tread_local.query import Answer, Request, SamplingSettings, Video

log = logging.getLogger(__name__)


def engine_settings(card: ModelCard) -> dict[str, Any]:
    """vLLM engine arguments (EngineArgs field names) that the model card decides.

    The multimodal limits also size vLLM's start-up profiling: its dummy images and videos are
    the card's largest (frames at the card's pixel budget), not the processor's defaults."""
    image_side = int(card.image.max_pixels**0.5)
    frame_side = int(card.video.pixels.max_pixels**0.5)
    return {
        "model": card.weights_path(),
        "revision": card.revision,
        "dtype": card.dtype,
        "max_model_len": card.max_model_len,
        "limit_mm_per_prompt": {
            "image": {"count": card.media_per_prompt.images, "width": image_side, "height": image_side},
            "video": {
                "count": card.media_per_prompt.videos,
                "num_frames": card.video.max_frames,
                "width": frame_side,
                "height": frame_side,
            },
        },
        "mm_processor_kwargs": processor_kwargs(card),
        "structured_outputs_config": card.structured_outputs.model_dump(),
        "seed": card.sampling.seed,
    } | lora_settings(card)


# What sizes vLLM's KV cache: a run that sets one of these (option, or environment) is left to it.
MEMORY_SETTINGS = ("kv_cache_memory_bytes", "gpu_memory_utilization")


def cpu_memory_settings(card: ModelCard, given: Iterable[str]) -> dict[str, Any]:
    """With vLLM's CPU build: the card's KV cache (cpu_kv_cache_gib), unless `given` (the engine
    arguments the run sets) or VLLM_CPU_KVCACHE_SPACE size it. Its own default would reserve 0.92 x
    the machine's memory and stop when other processes use more than the rest."""
    if not vllm_cpu_build() or set(given) & set(MEMORY_SETTINGS) or os.environ.get("VLLM_CPU_KVCACHE_SPACE"):
        return {}
    return {"kv_cache_memory_bytes": int(card.cpu_kv_cache_gib * 2**30)}


def vllm_cpu_build() -> bool:
    """Whether the vLLM installed here is its CPU build (the `vllm-cpu` distribution)."""
    try:
        importlib.metadata.distribution("vllm-cpu")
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


LORA_RANKS = (1, 8, 16, 32, 64, 128, 256, 320, 512)  # the values vLLM takes for max_lora_rank


def lora_settings(card: ModelCard) -> dict[str, Any]:
    """vLLM's LoRA engine arguments for the card's adapter (none without one): room for one
    adapter of its rank (the smallest max_lora_rank vLLM allows at or above it)."""
    if card.adapter is None:
        return {}
    config = card.adapter_config()
    rank = max([int(config.get("r", 8)), *map(int, (config.get("rank_pattern") or {}).values())])
    allowed = [r for r in LORA_RANKS if r >= rank]
    if not allowed:
        raise CardError(
            f"card {card.name!r}: the adapter's rank {rank} is above vLLM's largest max_lora_rank {LORA_RANKS[-1]}"
        )
    return {"enable_lora": True, "max_lora_rank": allowed[0], "max_loras": 1}


def lora_name(card: ModelCard) -> str:
    """The name the card's adapter is served and requested under: the card's, tagged with its folder."""
    path = card.adapter_path()
    assert path is not None, "lora_name needs a card with an adapter"
    return f"{card.name}+lora-{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]}"


def sampling_params(sampling: SamplingSettings, schema: dict[str, Any]) -> Any:
    """vLLM SamplingParams for one request; whitespace outside strings is never allowed; only the
    final output is reported (as LLM.generate asks)."""
    from vllm import SamplingParams
    from vllm.sampling_params import RequestOutputKind, StructuredOutputsParams

    return SamplingParams(
        temperature=sampling.temperature,
        top_p=sampling.top_p,
        max_tokens=sampling.max_tokens,
        seed=sampling.seed if sampling.temperature > 0 else None,
        structured_outputs=StructuredOutputsParams(json=schema, whitespace_pattern=""),
        output_kind=RequestOutputKind.FINAL_ONLY,
    )


class VllmBackend(Backend):
    """Qwen2.5-VL on `vllm.LLM`; the options' vllm.LLM arguments go to it as they are (e.g.
    tensor_parallel_size, gpu_memory_utilization, enforce_eager), except those the card sets."""

    def __init__(self, card: ModelCard, options: VllmOptions | None = None) -> None:
        options = options or VllmOptions()
        settings = engine_settings(card)
        engine_args = options.llm_args()
        clash = sorted(set(engine_args) & set(settings))
        if clash:
            raise BackendError(f"backend.options {clash} are set by the model card {card.name!r}; change them there")
        os.environ["HF_HUB_OFFLINE"] = "1"  # weights come from a folder or the local cache, never a download
        os.environ["VLLM_ENABLE_V1_MULTIPROCESSING"] = "1" if options.separate_engine_process else "0"
        from transformers import AutoProcessor
        from vllm import LLM

        self.card = card
        try:
            self._processor = AutoProcessor.from_pretrained(
                settings["model"], revision=card.revision, local_files_only=True
            )
            self._llm = LLM(**settings, **engine_args, **cpu_memory_settings(card, engine_args))
        except (OSError, ValueError, RuntimeError) as e:
            raise BackendError(weights_error(card, e)) from e
        self._lora = None if card.adapter is None else self._load_lora(card)
        self._queue: queue.SimpleQueue[tuple[Request, Future[Answer]] | None] = queue.SimpleQueue()
        self._ids = itertools.count()
        self._thread = threading.Thread(target=self._serve, name="vllm-engine", daemon=True)
        self._thread.start()

    def submit(self, request: Request) -> Future[Answer]:
        future: Future[Answer] = Future()
        self._queue.put((request, future))
        return future

    def _serve(self) -> None:
        """The engine thread: add what was submitted, step while vLLM holds requests; None stops it."""
        from vllm.exceptions import VLLMClientError

        engine = self._llm.llm_engine
        pending: dict[str, tuple[Request, Future[Answer], float]] = {}  # vLLM request id -> request, future, added at
        stopping = False
        while not stopping:
            for item in take_queued(self._queue, wait=not pending):
                if item is None:
                    stopping = True
                    continue
                request, future = item
                if not future.set_running_or_notify_cancel():  # cancelled before it was sent
                    continue
                rid = str(next(self._ids))
                try:  # rendered as LLM.generate renders a prompt (chat template, multimodal processor)
                    engine.add_request(
                        rid,
                        self._llm._preprocess_cmpl_one(self._prompt(request)),
                        sampling_params(request.sampling, request.schema),
                        lora_request=self._lora,
                    )
                except (VLLMClientError, ValueError) as e:  # this request only (e.g. longer than the context)
                    future.set_result(Answer.refused(request.id, f"vLLM refused the request: {e}"))
                    continue
                except Exception as e:  # e.g. a BackendError for bad pixels: the caller's to raise
                    future.set_exception(e)
                    continue
                pending[rid] = (request, future, time.perf_counter())
            if stopping or not pending:
                continue
            try:
                outputs = engine.step()
            except Exception as e:  # the engine died or broke: nothing more can be answered
                stopped = BackendStopped(
                    f"vLLM engine failed with {len(pending)} requests in flight: {type(e).__name__}: {e}"
                )
                for _, future, _ in pending.values():
                    future.set_exception(stopped)
                pending.clear()
                continue
            for output in outputs:
                if output.finished and output.request_id in pending:
                    request, future, added = pending.pop(output.request_id)
                    future.set_result(self._answer(request, output, time.perf_counter() - added))
        for _, future, _ in pending.values():
            future.set_exception(BackendStopped("the vLLM engine was closed with this request unanswered"))

    def _load_lora(self, card: ModelCard) -> Any:
        """The adapter's LoRARequest, loaded now so that an adapter vLLM cannot apply fails at start."""
        from vllm.lora.request import LoRARequest

        request = LoRARequest(lora_name(card), 1, str(card.adapter_path()))
        try:
            self._llm.llm_engine.add_lora(request)
        except Exception as e:  # vLLM raises several kinds here (ValueError, RuntimeError, its own)
            self._llm.llm_engine.engine_core.shutdown()
            raise BackendError(
                f"card {card.name!r}: vLLM cannot load the adapter in {card.adapter_path()} "
                f"({type(e).__name__}: {e}); `tread finetune merge` writes a checkpoint instead"
            ) from e
        return request

    def _prompt(self, request: Request) -> dict[str, Any]:
        chat = conversation(request)
        text = self._processor.apply_chat_template(chat.messages, tokenize=False, add_generation_prompt=True)
        data: dict[str, Any] = {}
        if chat.images:
            data["image"] = chat.images
        if chat.videos:
            data["video"] = [(video.frames, _vllm_metadata(video)) for video in chat.videos]
        return {"prompt": text, "multi_modal_data": data} if data else {"prompt": text}

    def _answer(self, request: Request, output: Any, seconds: float) -> Answer:
        completion = output.outputs[0]
        if completion.finish_reason == "length":
            log.warning(
                "request %s: the answer hit the %d-token limit before the JSON ended",
                request.id,
                len(completion.token_ids),
            )
        return Answer(
            request.id,
            completion.text,
            prompt_tokens=len(output.prompt_token_ids),
            completion_tokens=len(completion.token_ids),
            seconds=seconds,
            cached_tokens=output.num_cached_tokens or 0,
        )

    def close(self) -> None:
        """Stops the engine thread (requests in flight get BackendStopped) and vLLM's engine."""
        thread = self.__dict__.pop("_thread", None)
        if thread is not None:
            self._queue.put(None)
            thread.join()
        llm = self.__dict__.pop("_llm", None)
        if llm is not None:
            llm.llm_engine.engine_core.shutdown()


def _vllm_metadata(video: Video) -> dict[str, Any]:
    # vLLM wants the loader's name and says itself whether to sample: the frames are final.
    return video_metadata(video) | {"video_backend": "tread-local", "do_sample_frames": False}
