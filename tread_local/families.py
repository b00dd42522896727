"""The model families tread-local runs, as data: what differs between Qwen2.5-VL and Qwen3-VL for the code that
builds prompts, loads checkpoints and measures budgets (the transformers classes, the processors' geometry and
defaults, the chat template, the tokenizer's added tokens).

One entry per family a card may name (ModelCard.family); the rest of the code asks `family(name)` instead of
testing names.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from tread_local.paths import MODEL_CARDS_DIR

FamilyName = Literal["qwen2_5_vl", "qwen3_vl", "qwen3_vl_moe"]

FIRST_ADDED_ID = 151643  # Qwen2's vocabulary ends here; every family's added tokens follow in id order
# Qwen2.5-VL's added tokens: the first 14 are special (skipped when decoding with skip_special_tokens), the
# other 8 ordinary added tokens, as in the released checkpoints.
QWEN2_5_VL_SPECIAL = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
QWEN2_5_VL_ADDED = (
    "<tool_call>",
    "</tool_call>",
    "<|fim_prefix|>",
    "<|fim_middle|>",
    "<|fim_suffix|>",
    "<|fim_pad|>",
    "<|repo_name|>",
    "<|file_sep|>",
)
# Qwen3's tokenizer (Qwen3-VL's too) adds four ordinary tokens after those: ids 151665-151668.
QWEN3_ADDED = (*QWEN2_5_VL_ADDED, "<tool_response>", "</tool_response>", "<think>", "</think>")


class Family(BaseModel):
    """One model family: its transformers classes, processor settings and tokenizer as the released
    checkpoints ship them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: FamilyName
    title: str  # as people write it, for messages
    model_class: str  # transformers' ...ForConditionalGeneration
    processor_class: str
    image_processor_class: str
    video_processor_class: str
    # The checkpoints' preprocessor_config.json / video_preprocessor_config.json settings that differ from
    # the transformers classes' defaults.
    image_processor: dict[str, Any]
    video_processor: dict[str, Any]
    chat_template: str  # a file in model_cards/templates/
    special_tokens: tuple[str, ...] = QWEN2_5_VL_SPECIAL
    added_tokens: tuple[str, ...]
    vocab_size: int  # the padded embedding size of the checkpoints (more rows than tokens)
    model_max_length: int
    patch_size: int  # pixels; with the 2x2 merge, sizes round to multiples of 2 x patch_size
    # True when the video processor's `size` budget covers the whole clip (frames x height x width), as
    # Qwen3-VL's does; False when it is per frame (Qwen2.5-VL's).
    clip_pixel_budget: bool
    # True when the prompt carries each temporal patch's time as text ("<1.5 seconds>"), computed by the
    # processor from the video's metadata (fps, frame indices); False when time is in the position ids.
    text_timestamps: bool

    @property
    def merged_patch(self) -> int:
        """The side in pixels of one vision token (2x2 merged patches)."""
        return 2 * self.patch_size

    def token_id(self, token: str) -> int:
        """The id of one of the family's added tokens."""
        return FIRST_ADDED_ID + (self.special_tokens + self.added_tokens).index(token)

    def chat_template_text(self) -> str:
        return (MODEL_CARDS_DIR / "templates" / self.chat_template).read_text()

    def processor(self, tokenizer: Any) -> Any:
        """The family's processor (chat template, image and video processors) around `tokenizer`, built in
        memory with no model."""
        import transformers

        return getattr(transformers, self.processor_class)(
            image_processor=getattr(transformers, self.image_processor_class)(**self.image_processor),
            video_processor=getattr(transformers, self.video_processor_class)(**self.video_processor),
            tokenizer=tokenizer,
            chat_template=self.chat_template_text(),
        )

    def model_cls(self) -> Any:
        """transformers' model class for the family's checkpoints."""
        import transformers

        return getattr(transformers, self.model_class)


_QWEN3_VL_PROCESSORS: dict[str, Any] = {
    "processor_class": "Qwen3VLProcessor",
    "image_processor_class": "Qwen2VLImageProcessor",
    "video_processor_class": "Qwen3VLVideoProcessor",
    # Qwen3-VL's preprocessor_config.json: 16 px patches, mean/std 0.5, 64..16384 tokens per image.
    "image_processor": {
        "size": {"shortest_edge": 65536, "longest_edge": 16777216},
        "patch_size": 16,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    },
    # video_preprocessor_config.json: the class defaults (fps 2, 4..768 frames) but the clip's budget.
    "video_processor": {"size": {"shortest_edge": 4096, "longest_edge": 25165824}},
    "chat_template": "qwen3_vl_chat.jinja",
    "added_tokens": QWEN3_ADDED,
    "vocab_size": 151936,
    "model_max_length": 262144,
    "patch_size": 16,
    "clip_pixel_budget": True,
    "text_timestamps": True,
}

FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            name="qwen2_5_vl",
            title="Qwen2.5-VL",
            model_class="Qwen2_5_VLForConditionalGeneration",
            processor_class="Qwen2_5_VLProcessor",
            image_processor_class="Qwen2VLImageProcessor",
            video_processor_class="Qwen2VLVideoProcessor",
            image_processor={"size": {"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 16384}},
            video_processor={},
            chat_template="qwen2_5_vl_chat.jinja",
            added_tokens=QWEN2_5_VL_ADDED,
            vocab_size=152064,
            model_max_length=131072,
            patch_size=14,
            clip_pixel_budget=False,
            text_timestamps=False,
        ),
        Family(
            name="qwen3_vl", title="Qwen3-VL", model_class="Qwen3VLForConditionalGeneration", **_QWEN3_VL_PROCESSORS
        ),
        Family(
            name="qwen3_vl_moe",
            title="Qwen3-VL MoE",
            model_class="Qwen3VLMoeForConditionalGeneration",
            **_QWEN3_VL_PROCESSORS,
        ),
    )
}


def family(name: str) -> Family:
    return FAMILIES[name]
