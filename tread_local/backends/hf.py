"""The transformers engine: Qwen2.5-VL in this process, answers constrained to the request's schema.

Slow but dependency-light; it runs the tiny test model on a CPU and real checkpoints wherever
vLLM is not available. Grammar-constrained decoding uses lm-format-enforcer (see grammar.py),
whatever the card's `structured_outputs` says (that section is for the vLLM engines).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import AutoProcessor, GenerationConfig, Qwen2_5_VLForConditionalGeneration

from tread_local.backends.base import Answer, Backend, BackendError, Image, Message, Request, Video
from tread_local.backends.grammar import AllowedTokens, GrammarError, JsonGrammar
from tread_local.cards import ModelCard, PixelBudget

log = logging.getLogger(__name__)

TINY_CARD = "tiny-qwen2.5-vl"
FPS_TOLERANCE = 1e-3  # relative; Video.fps may be rounded (to 6 decimals by tread_local.video)


class TransformersBackend(Backend):
    """Qwen2.5-VL through `transformers`; requests run `batch_size` at a time."""

    name = "transformers"

    def __init__(self, card: ModelCard, device: str = "cpu", batch_size: int = 1, threads: int | None = None) -> None:
        """`threads`: CPU threads for torch in this whole process (default: torch's, one per core).
        On a shared or busy CPU, 1 can be several times faster than contending for every core."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be at least 1, got {threads}")
            torch.set_num_threads(threads)
        self.card = card
        self.device = device
        self.batch_size = batch_size
        weights = card.weights_path()
        try:
            self._processor = AutoProcessor.from_pretrained(weights, revision=card.revision, local_files_only=True)
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
                weights, revision=card.revision, dtype=getattr(torch, card.dtype), local_files_only=True
            )
        except (OSError, ValueError) as e:
            raise BackendError(_load_error(card, e)) from e
        self._tokenizer = self._processor.tokenizer
        self._tokenizer.padding_side = "left"  # batched prompts must end where generation starts
        # The grammar ends answers with the tokenizer's end of turn (<|im_end|>) and generation
        # stops there. Nothing else of the checkpoint's generation_config is kept: Qwen ships
        # sampling defaults (top_k=1, repetition_penalty=1.05) that would silently override the
        # requests' own settings wherever a field is left unset.
        self._end_id = self._tokenizer.eos_token_id
        model.generation_config = GenerationConfig(eos_token_id=self._end_id, pad_token_id=self._tokenizer.pad_token_id)
        self._model = model.to(device).eval()
        self._grammar = JsonGrammar(self._tokenizer, end_token_id=self._end_id)

    def generate(self, requests: list[Request]) -> list[Answer]:
        answers: list[Answer] = []
        for batch in _batches(requests, self.batch_size):
            answers.extend(self._generate_batch(batch))
        return answers

    def _generate_batch(self, batch: list[Request]) -> list[Answer]:
        started = time.perf_counter()
        try:
            inputs = self._inputs(batch)
        except ValueError as e:  # e.g. an image narrower than 1:200
            raise BackendError(f"requests {', '.join(r.id for r in batch)}: the processor refused the input: {e}") from e
        prompt_tokens = inputs["attention_mask"].sum(dim=1).tolist()
        for request, n in zip(batch, prompt_tokens, strict=True):
            if n >= self.card.max_model_len:
                raise BackendError(
                    f"request {request.id}: the prompt has {n} tokens, which leaves no room for an answer "
                    f"within max_model_len {self.card.max_model_len} of card {self.card.name!r}; "
                    "send fewer or smaller images/frames or less text"
                )
        constraints = [self._constraint(request) for request in batch]
        sampling = batch[0].sampling  # a batch shares its settings (see _batches)
        max_new_tokens = min(sampling.max_tokens, self.card.max_model_len - max(prompt_tokens))
        if sampling.temperature > 0:
            # top_k=0: no top-k cut (transformers' default is 50; vLLM's, none)
            config = GenerationConfig(
                max_new_tokens=max_new_tokens,
                do_sample=True,
                temperature=sampling.temperature,
                top_p=sampling.top_p,
                top_k=0,
            )
            torch.manual_seed(sampling.seed)
        else:
            config = GenerationConfig(max_new_tokens=max_new_tokens, do_sample=False)
        with torch.inference_mode():
            output = self._model.generate(
                **inputs.to(self.device),
                generation_config=config,
                prefix_allowed_tokens_fn=lambda row, token_ids: constraints[row](token_ids.tolist()),
            )
        seconds = (time.perf_counter() - started) / len(batch)
        generated = output[:, inputs["input_ids"].shape[1] :].tolist()
        return [
            self._answer(request, ids, n, seconds, config.max_new_tokens)
            for request, ids, n in zip(batch, generated, prompt_tokens, strict=True)
        ]

    def _inputs(self, batch: list[Request]) -> Any:
        """Token ids, pixels and grids of a batch of requests, as the model's forward takes them."""
        texts: list[str] = []
        images: list[np.ndarray] = []
        videos: list[Video] = []
        for request in batch:
            conversation = [_chat_message(request.id, message, images, videos) for message in request.messages]
            texts.append(self._processor.apply_chat_template(conversation, tokenize=False, add_generation_prompt=True))
        return self._processor(
            text=texts,
            images=images or None,
            videos=[video.frames for video in videos] or None,
            padding=True,
            return_tensors="pt",
            images_kwargs={"size": _size(self.card.image)},
            videos_kwargs={
                "size": _size(self.card.video.pixels),
                # The caller sampled the frames already; the metadata says from where, so that
                # the processor's fps (frames / duration) sets Qwen's temporal position ids.
                "do_sample_frames": False,
                "video_metadata": [_video_metadata(video) for video in videos],
                # The card's video budget is per frame; the reference's extra cap on the whole
                # video only bites beyond max_model_len anyway.
                "cap_pixels_per_frame": False,
            },
        )

    def _constraint(self, request: Request) -> AllowedTokens:
        try:
            return self._grammar.allowed_tokens(request.schema)
        except GrammarError as e:
            raise BackendError(f"request {request.id}: {e}") from e

    def _answer(self, request: Request, ids: list[int], prompt_tokens: int, seconds: float, limit: int) -> Answer:
        end = next((i for i, token in enumerate(ids) if token == self._end_id), None)  # padding follows it
        if end is None:
            log.warning("request %s: the answer hit the %d-token limit before the JSON ended", request.id, limit)
        length = len(ids) if end is None else end + 1  # the end token counts, as in vLLM's usage numbers
        text = self._tokenizer.decode(ids[:length], skip_special_tokens=True, clean_up_tokenization_spaces=False)
        return Answer(request.id, text, prompt_tokens, length, seconds)


def _batches(requests: list[Request], size: int) -> Iterator[list[Request]]:
    """Consecutive runs of requests with the same sampling settings, at most `size` long."""
    batch: list[Request] = []
    for request in requests:
        if batch and (len(batch) == size or request.sampling != batch[0].sampling):
            yield batch
            batch = []
        batch.append(request)
    if batch:
        yield batch


def _chat_message(request_id: str, message: Message, images: list[np.ndarray], videos: list[Video]) -> dict[str, Any]:
    """One message in the chat template's format; its images and videos are appended in prompt order."""
    content: list[dict[str, str]] = []
    for part in message.content:
        if isinstance(part, str):
            content.append({"type": "text", "text": part})
        elif isinstance(part, Image):
            _check_frames(request_id, "image", part.pixels, ndim=3)
            images.append(part.pixels)
            content.append({"type": "image"})
        elif isinstance(part, Video):
            _check_frames(request_id, "video", part.frames, ndim=4)
            _check_timing(request_id, part)
            videos.append(part)
            content.append({"type": "video"})
        else:
            raise BackendError(f"request {request_id}: unsupported message part {type(part).__name__}")
    return {"role": message.role, "content": content}


def _check_frames(request_id: str, kind: str, pixels: np.ndarray, ndim: int) -> None:
    if pixels.dtype != np.uint8 or pixels.ndim != ndim or pixels.shape[-1] != 3 or 0 in pixels.shape:
        shape = "(H, W, 3)" if ndim == 3 else "(N, H, W, 3)"
        raise BackendError(f"request {request_id}: {kind} must be uint8 RGB {shape}, got {pixels.dtype} {pixels.shape}")


def _check_timing(request_id: str, video: Video) -> None:
    if len(video.frame_indices) != len(video.frames):
        raise BackendError(
            f"request {request_id}: video has {len(video.frames)} frames but {len(video.frame_indices)} frame_indices"
        )
    # The processor takes the clip's rate to be frames / duration (as qwen-vl-utils does), and
    # Qwen's temporal position ids follow it; Video.fps must say the same.
    rate = len(video.frames) / video.duration
    if abs(rate - video.fps) > FPS_TOLERANCE * video.fps:
        raise BackendError(
            f"request {request_id}: video fps {video.fps} disagrees with its {len(video.frames)} frames over "
            f"{video.duration:.3f} s of episode ({rate:.6f} fps); frames must be sampled over the whole episode"
        )


def _size(budget: PixelBudget) -> dict[str, int]:
    """A pixel budget in the Qwen2-VL processors' terms (pixels per image or frame)."""
    return {"shortest_edge": budget.min_pixels, "longest_edge": budget.max_pixels}


def _video_metadata(video: Video) -> dict[str, Any]:
    """transformers' VideoMetadata for frames the caller sampled from an episode."""
    height, width = video.frames.shape[1:3]
    return {
        "total_num_frames": video.total_frames,
        "fps": video.source_fps,
        "duration": video.duration,
        "frames_indices": list(video.frame_indices),
        "height": height,
        "width": width,
    }


def _load_error(card: ModelCard, error: Exception) -> str:
    weights = card.weights_path()
    if Path(weights).exists():
        problem = f"cannot load the model in {weights} ({type(error).__name__}: {error})"
    else:  # transformers' own message talks about repo ids and connections here
        problem = f"no model at {weights}"
    if card.name == TINY_CARD:
        hint = f"(re)build it with `tread model build-tiny {weights}` (seconds, offline)"
    else:
        hint = (
            "put a Qwen2.5-VL checkpoint (config.json, *.safetensors, tokenizer and processor files) there or "
            "point the card's `weights` at one; a hub id must already be in the local Hugging Face cache "
            "($HF_HOME/hub), as nothing is downloaded"
        )
    return f"card {card.name!r}: {problem}; {hint}"
