"""The transformers engine: the card's model (any family of tread_local.families) in this process,
answers constrained to the request's schema.

Slow but dependency-light; it runs the tiny test model on a CPU and real checkpoints wherever
vLLM is not available. Grammar-constrained decoding uses lm-format-enforcer (see grammar.py),
whatever the card's `structured_outputs` says (that section is for the vLLM engines).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future
from typing import Any

import torch
from transformers import AutoProcessor, GenerationConfig

from tread_local.backends.base import Backend, BackendError, take_queued
from tread_local.backends.grammar import AllowedTokens, GrammarError, json_grammar
from tread_local.backends.options import TransformersOptions
from tread_local.backends.qwen_inputs import conversation, model_inputs, prompt_text
from tread_local.cards import CardError, ModelCard, weights_error
from tread_local.families import family
from tread_local.query import Answer, Request

log = logging.getLogger(__name__)


class TransformersBackend(Backend):
    """The card's model through `transformers`, in one thread of this process: the requests submitted are
    generated in order, up to `batch_size` of the same sampling settings together."""

    capacity = 1  # one model: a batch's time is shared out among its requests

    def __init__(self, card: ModelCard, options: TransformersOptions | None = None) -> None:
        options = options or TransformersOptions()
        if options.threads is not None:
            torch.set_num_threads(options.threads)
        self.card = card
        self.device = options.device
        self.batch_size = options.batch_size
        weights = card.weights_path()
        try:
            self._processor = AutoProcessor.from_pretrained(weights, revision=card.revision, local_files_only=True)
            model_cls = family(card.family).model_cls()
            model = model_cls.from_pretrained(
                weights, revision=card.revision, dtype=getattr(torch, card.dtype), local_files_only=True
            )
        except (OSError, ValueError) as e:
            raise BackendError(weights_error(card, e)) from e
        if card.adapter is not None:
            model = with_adapter(model, card)
        self._tokenizer = self._processor.tokenizer
        self._tokenizer.padding_side = "left"  # batched prompts must end where generation starts
        # The grammar ends answers with the tokenizer's end of turn (<|im_end|>) and generation
        # stops there. Nothing else of the checkpoint's generation_config is kept: Qwen ships
        # sampling defaults (top_k=1, repetition_penalty=1.05) that would silently override the
        # requests' own settings wherever a field is left unset.
        self._end_id = self._tokenizer.eos_token_id
        model.generation_config = GenerationConfig(eos_token_id=self._end_id, pad_token_id=self._tokenizer.pad_token_id)
        self._model = model.to(self.device).eval()
        self._grammar = json_grammar(self._tokenizer, self._end_id)
        self._queue: queue.SimpleQueue[list[tuple[Request, Future[Answer]]] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="transformers-engine", daemon=True)
        self._thread.start()

    def submit(self, request: Request) -> Future[Answer]:
        return self.submit_all([request])[0]

    def submit_all(self, requests: Sequence[Request]) -> list[Future[Answer]]:
        """Queued together: batches form from them as if they had come at once."""
        items = [(request, Future()) for request in requests]
        self._queue.put(items)
        return [future for _, future in items]

    def _serve(self) -> None:
        """The engine thread: everything queued so far, generated in order in batches of up to
        `batch_size` consecutive requests of the same sampling settings; None stops it."""
        pending: deque[tuple[Request, Future[Answer]]] = deque()
        while True:
            items = take_queued(self._queue, wait=not pending)
            if None in items:  # close(): what is queued is given up
                for _, future in pending:
                    future.cancel()
                return
            for item in items:
                pending.extend(item)  # type: ignore[arg-type]
            batch = [pending.popleft()]
            while pending and len(batch) < self.batch_size and pending[0][0].sampling == batch[0][0].sampling:
                batch.append(pending.popleft())
            batch = [(r, f) for r, f in batch if f.set_running_or_notify_cancel()]  # cancelled: never generated
            if not batch:
                continue
            try:
                answers = self._generate_batch([r for r, _ in batch])
            except Exception as e:  # handed to the requests' futures
                for _, f in batch:
                    f.set_exception(e)
                continue
            for (_, f), answer in zip(batch, answers, strict=True):
                f.set_result(answer)

    def close(self) -> None:
        """Stops the engine thread after the batch it is generating; queued requests are cancelled."""
        self._queue.put(None)
        self._thread.join()

    def _generate_batch(self, batch: list[Request]) -> list[Answer]:
        started = time.perf_counter()
        try:
            inputs = self._inputs(batch)
        except ValueError as e:  # e.g. an image narrower than 1:200: find which request, answer the others
            if len(batch) > 1:
                return [answer for request in batch for answer in self._generate_batch([request])]
            return [Answer.refused(batch[0].id, f"the processor refused the input: {e}")]
        prompt_tokens = inputs["attention_mask"].sum(dim=1).tolist()
        too_long = {i: n for i, n in enumerate(prompt_tokens) if n >= self.card.max_model_len}
        if too_long:  # those fail alone; the others are answered
            fitting = iter(
                self._generate_batch([r for i, r in enumerate(batch) if i not in too_long])
                if len(too_long) < len(batch)
                else []
            )
            return [
                Answer.refused(r.id, _context_error(self.card, too_long[i]), too_long[i])
                if i in too_long
                else next(fitting)
                for i, r in enumerate(batch)
            ]
        constraints = [self._constraint(request) for request in batch]
        sampling = batch[0].sampling  # a batch shares its settings (see _serve)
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
        chats = [conversation(request) for request in batch]
        return model_inputs(self._processor, self.card, chats, [prompt_text(self._processor, c) for c in chats])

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


def with_adapter(model: Any, card: ModelCard) -> Any:
    """The base model with the card's LoRA adapter merged in (in memory): as fast as the base."""
    from peft import PeftModel

    try:
        card.adapter_config()
    except CardError as e:
        raise BackendError(str(e)) from None
    path = card.adapter_path()
    try:
        return PeftModel.from_pretrained(model, str(path), is_trainable=False).merge_and_unload()
    except (OSError, ValueError, RuntimeError, KeyError) as e:
        raise BackendError(
            f"card {card.name!r}: cannot apply the adapter in {path} to {card.weights_path()} ({type(e).__name__}: {e})"
        ) from e


def _context_error(card: ModelCard, prompt_tokens: int) -> str:
    return (
        f"the prompt has {prompt_tokens} tokens, which leaves no room for an answer within max_model_len "
        f"{card.max_model_len} of card {card.name!r}; send fewer or smaller images/frames or less text"
    )
