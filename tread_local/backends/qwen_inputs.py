"""A Request as the Qwen VL processors take it: the chat conversation, its images and videos, pixel budgets
and video metadata (Qwen3-VL writes each temporal patch's time into the prompt from it). Shared by the
engines, so that every backend sees the same inputs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tread_local.backends.base import BackendError
from tread_local.cards import ModelCard, PixelBudget
from tread_local.families import family
from tread_local.query import Image, Request, Video

FPS_TOLERANCE = 1e-3  # relative; Video.fps may be rounded (to 6 decimals by tread_local.video)


@dataclass(frozen=True)
class Conversation:
    """A request's messages in the chat template's format; images and videos in prompt order."""

    messages: list[dict[str, Any]]
    images: list[np.ndarray]
    videos: list[Video]


def conversation(request: Request) -> Conversation:
    """The request as chat-template messages with `{"type": "image"}` / `{"type": "video"}`
    placeholders, after checking every image and video (uint8 RGB, consistent timing)."""
    images: list[np.ndarray] = []
    videos: list[Video] = []
    messages: list[dict[str, Any]] = []
    for message in request.chat:
        content: list[dict[str, str]] = []
        for part in message.content:
            if isinstance(part, str):
                content.append({"type": "text", "text": part})
            elif isinstance(part, Image):
                check_image(request.id, part)
                images.append(part.pixels)
                content.append({"type": "image"})
            elif isinstance(part, Video):
                check_video(request.id, part)
                videos.append(part)
                content.append({"type": "video"})
            else:
                raise BackendError(f"request {request.id}: unsupported message part {type(part).__name__}")
        messages.append({"role": message.role, "content": content})
    return Conversation(messages, images, videos)


def check_image(request_id: str, image: Image) -> None:
    _check_pixels(request_id, "image", image.pixels, ndim=3)


def check_video(request_id: str, video: Video) -> None:
    _check_pixels(request_id, "video", video.frames, ndim=4)
    if len(video.frame_indices) != len(video.frames):
        raise BackendError(
            f"request {request_id}: video has {len(video.frames)} frames but {len(video.frame_indices)} frame_indices"
        )
    # The processors take the clip's rate to be frames / duration (as qwen-vl-utils does), and
    # Qwen's temporal position ids follow it; Video.fps must say the same.
    rate = len(video.frames) / video.duration
    if abs(rate - video.fps) > FPS_TOLERANCE * video.fps:
        raise BackendError(
            f"request {request_id}: video fps {video.fps} disagrees with its {len(video.frames)} frames over "
            f"{video.duration:.3f} s of episode ({rate:.6f} fps); frames must be sampled over the whole episode"
        )


def _check_pixels(request_id: str, kind: str, pixels: np.ndarray, ndim: int) -> None:
    if pixels.dtype != np.uint8 or pixels.ndim != ndim or pixels.shape[-1] != 3 or 0 in pixels.shape:
        shape = "(H, W, 3)" if ndim == 3 else "(N, H, W, 3)"
        raise BackendError(f"request {request_id}: {kind} must be uint8 RGB {shape}, got {pixels.dtype} {pixels.shape}")


def pixel_size(budget: PixelBudget) -> dict[str, int]:
    """A pixel budget in the Qwen2-VL processors' terms (pixels per image or frame)."""
    return {"shortest_edge": budget.min_pixels, "longest_edge": budget.max_pixels}


def processor_kwargs(card: ModelCard) -> dict[str, dict[str, Any]]:
    """The card's pixel budgets as its family's processor's images/videos kwargs.

    Frames are sampled by tread-local (see tread_local.video), never again by the processor. The card's
    video budget is per frame. Qwen2.5-VL's processor takes it as it is (the reference's extra cap on the
    whole clip only bites beyond max_model_len anyway); Qwen3-VL's `size` is the whole clip's, so there the
    per-frame ceiling is the processor's own per-frame cap (qwen-vl-utils' rule: `max_video_tokens` tokens a
    frame, floored at 1.05 x shortest_edge) under a clip budget of max_frames such frames. Its min_pixels
    bounds the whole clip there, so frames smaller than it are not upscaled as Qwen2.5-VL's are."""
    videos: dict[str, Any] = {"size": pixel_size(card.video.pixels), "do_sample_frames": False}
    spec = family(card.family)
    if spec.clip_pixel_budget:
        pixels = card.video.pixels
        videos |= {
            "size": {"shortest_edge": pixels.min_pixels, "longest_edge": pixels.max_pixels * card.video.max_frames},
            "cap_pixels_per_frame": True,
            "max_video_tokens": pixels.max_pixels // spec.merged_patch**2,
        }
    else:
        videos["cap_pixels_per_frame"] = False
    return {"images_kwargs": {"size": pixel_size(card.image)}, "videos_kwargs": videos}


def video_metadata(video: Video) -> dict[str, Any]:
    """transformers' VideoMetadata for frames the caller sampled from an episode: the processor's
    fps (frames / duration) then sets Qwen2.5-VL's temporal position ids, and Qwen3-VL's timestamps are the
    frames' own times (frame index / the episode's fps)."""
    height, width = video.frames.shape[1:3]
    return {
        "total_num_frames": video.total_frames,
        "fps": video.source_fps,
        "duration": video.duration,
        "frames_indices": list(video.frame_indices),
        "height": height,
        "width": width,
    }


def prompt_text(processor: Any, chat: Conversation) -> str:
    """The chat as the model reads it, up to where the assistant's answer starts."""
    return processor.apply_chat_template(chat.messages, tokenize=False, add_generation_prompt=True)


def model_inputs(processor: Any, card: ModelCard, chats: list[Conversation], texts: list[str]) -> Any:
    """Token ids, pixels and grids of templated texts (one per chat, its media in prompt order), as
    the model's forward takes them. The transformers engine and fine-tuning both build inputs here."""
    images = [image for c in chats for image in c.images]
    videos = [video for c in chats for video in c.videos]
    kwargs = processor_kwargs(card)
    if "max_video_tokens" in kwargs["videos_kwargs"]:
        # transformers 5.19's Qwen3-VL video processor takes the per-frame cap from itself, not from the call
        processor.video_processor.max_video_tokens = kwargs["videos_kwargs"]["max_video_tokens"]
    return processor(
        text=texts,
        images=images or None,
        videos=[video.frames for video in videos] or None,
        padding=True,
        return_tensors="pt",
        images_kwargs=kwargs["images_kwargs"],
        videos_kwargs=kwargs["videos_kwargs"] | {"video_metadata": [video_metadata(v) for v in videos]},
    )
