"""The vLLM engine in this process: every request of a batch is submitted at once and vLLM
schedules them together (continuous batching, automatic prefix caching of the shared few-shot
prefix). Answers are constrained by vLLM's structured outputs with the request's own JSON schema.
A card's LoRA adapter goes with every request (vLLM's LoRA support: `enable_lora`, a LoRARequest).

`vllm` is imported only when this backend is chosen. vLLM starts a separate engine process by
default; scripts that build this backend then need an `if __name__ == "__main__":` guard
(the `tread` command has one). `separate_engine_process=False` keeps everything in this process.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from typing import Any

from tread_local.backends.base import Answer, AnswerCallback, Backend, BackendError, BackendStopped, Request, SamplingSettings, Video
from tread_local.backends.qwen_inputs import conversation, processor_kwargs, video_metadata
from tread_local.cards import ModelCard, weights_error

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
        raise ValueError(f"card {card.name!r}: the adapter's rank {rank} is above vLLM's largest max_lora_rank {LORA_RANKS[-1]}")
    return {"enable_lora": True, "max_lora_rank": allowed[0], "max_loras": 1}


def lora_name(card: ModelCard) -> str:
    """The name the card's adapter is served and requested under: the card's, tagged with its folder."""
    path = card.adapter_path()
    assert path is not None, "lora_name needs a card with an adapter"
    return f"{card.name}+lora-{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]}"


def sampling_params(sampling: SamplingSettings, schema: dict[str, Any]) -> Any:
    """vLLM SamplingParams for one request; whitespace outside strings is never allowed."""
    from vllm import SamplingParams
    from vllm.sampling_params import StructuredOutputsParams

    return SamplingParams(
        temperature=sampling.temperature,
        top_p=sampling.top_p,
        max_tokens=sampling.max_tokens,
        seed=sampling.seed if sampling.temperature > 0 else None,
        structured_outputs=StructuredOutputsParams(json=schema, whitespace_pattern=""),
    )


class VllmBackend(Backend):
    """Qwen2.5-VL on `vllm.LLM`; `engine_args` go to vllm.LLM as they are (e.g.
    tensor_parallel_size, gpu_memory_utilization, enforce_eager), except those the card sets."""

    name = "vllm"

    def __init__(self, card: ModelCard, separate_engine_process: bool = True, **engine_args: Any) -> None:
        settings = engine_settings(card)
        clash = sorted(set(engine_args) & set(settings))
        if clash:
            raise ValueError(f"backend.options {clash} are set by the model card {card.name!r}; change them there")
        os.environ["HF_HUB_OFFLINE"] = "1"  # weights come from a folder or the local cache, never a download
        os.environ["VLLM_ENABLE_V1_MULTIPROCESSING"] = "1" if separate_engine_process else "0"
        from transformers import AutoProcessor
        from vllm import LLM

        self.card = card
        try:
            self._processor = AutoProcessor.from_pretrained(settings["model"], revision=card.revision, local_files_only=True)
            self._llm = LLM(**settings, **engine_args)
        except (OSError, ValueError, RuntimeError) as e:
            raise BackendError(weights_error(card, e)) from e
        self._lora = None if card.adapter is None else self._load_lora(card)

    def generate(self, requests: list[Request], *, on_answer: AnswerCallback | None = None) -> list[Answer]:
        if not requests:
            return []
        prompts = [self._prompt(request) for request in requests]
        params = [sampling_params(request.sampling, request.schema) for request in requests]
        from vllm.exceptions import VLLMClientError

        started = time.perf_counter()
        try:
            outputs = self._llm.generate(prompts, params, use_tqdm=False, lora_request=self._lora)
        except (VLLMClientError, ValueError) as e:  # one request vLLM refuses (e.g. too long) fails the call
            if len(requests) == 1:
                answers = [Answer.refused(requests[0].id, f"vLLM refused the request: {e}")]
            else:  # one at a time: the refused one fails alone, the others are answered
                answers = []
                for request in requests:
                    (answer,) = self.generate([request])
                    if on_answer is not None:
                        on_answer(len(answers), answer)
                    answers.append(answer)
                return answers
        except Exception as e:  # the engine died or broke: nothing more can be answered
            raise BackendStopped(f"vLLM engine failed on requests {requests[0].id}..{requests[-1].id}: {type(e).__name__}: {e}") from e
        else:
            seconds = (time.perf_counter() - started) / len(requests)
            answers = [self._answer(request, output, seconds) for request, output in zip(requests, outputs, strict=True)]
        if on_answer is not None:  # vLLM's generate returns the whole batch at once
            for i, answer in enumerate(answers):
                on_answer(i, answer)
        return answers

    def _load_lora(self, card: ModelCard) -> Any:
        """The adapter's LoRARequest, loaded now so that an adapter vLLM cannot apply fails at start."""
        from vllm.lora.request import LoRARequest

        request = LoRARequest(lora_name(card), 1, str(card.adapter_path()))
        try:
            self._llm.llm_engine.add_lora(request)
        except Exception as e:  # vLLM raises several kinds here (ValueError, RuntimeError, its own)
            self.close()
            raise BackendError(f"card {card.name!r}: vLLM cannot load the adapter in {card.adapter_path()} "
                               f"({type(e).__name__}: {e}); `tread finetune merge` writes a checkpoint instead") from e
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
            log.warning("request %s: the answer hit the %d-token limit before the JSON ended", request.id, len(completion.token_ids))
        return Answer(
            request.id,
            completion.text,
            prompt_tokens=len(output.prompt_token_ids),
            completion_tokens=len(completion.token_ids),
            seconds=seconds,
            cached_tokens=output.num_cached_tokens or 0,
        )

    def close(self) -> None:
        llm = self.__dict__.pop("_llm", None)
        if llm is not None:
            llm.llm_engine.engine_core.shutdown()


def _vllm_metadata(video: Video) -> dict[str, Any]:
    # vLLM wants the loader's name and says itself whether to sample: the frames are final.
    return video_metadata(video) | {"video_backend": "tread-local", "do_sample_frames": False}
