"""Which frames of an episode the VLM sees, at the model card's fps and frame limit."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict

from tread_local.cards import VideoSettings
from tread_local.episodes import Episode, EpisodeError
from tread_local.query import Video

FRAME_FACTOR = 2  # Qwen2.5-VL's temporal patch: frames go in pairs


class VideoSampling(BaseModel):
    """What was sent to the VLM for one episode (kept in the labels)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int  # number of frames sent
    fps: float  # their rate on the model's time axis
    requested_fps: float  # the card's fps
    subsampled: bool  # True when the card's max_frames forced a lower rate than requested


def sample_indices(length: int, source_fps: float, settings: VideoSettings) -> tuple[list[int], VideoSampling]:
    """Frame indices at (about) the card's fps, as qwen-vl-utils (the reference for Qwen2.5-VL's
    inputs) samples a video: the count is `smart_nframes`' (duration x fps, clamped to min_frames
    rounded up to even, to max_frames rounded down to even and to the episode's frames, then rounded
    down to even: Qwen2.5-VL takes frames in temporal pairs), spread like `torch.linspace(0,
    length - 1, count).round()`. The rate on the model's time axis is count / duration, as
    qwen-vl-utils' sample_fps; it equals the card's fps unless rounding, max_frames or a short
    episode changed it.

    Written here rather than imported: qwen_vl_utils imports torch and torchvision when it loads
    (3 s and about 340 MB in every preparation worker, which otherwise needs neither).
    tests/test_video.py checks both rules against qwen_vl_utils itself.
    """
    if length < FRAME_FACTOR:
        raise ValueError(f"{length} frame(s): Qwen2.5-VL needs a video of at least {FRAME_FACTOR} frames")
    duration = length / source_fps
    wanted = duration * settings.fps
    lowest = math.ceil(settings.min_frames / FRAME_FACTOR) * FRAME_FACTOR
    highest = settings.max_frames // FRAME_FACTOR * FRAME_FACTOR
    unbounded = int(min(max(wanted, lowest), length) // FRAME_FACTOR * FRAME_FACTOR)  # without max_frames
    count = min(unbounded, highest)
    indices = np.round(np.linspace(0, length - 1, count)).astype(int).tolist()
    sampling = VideoSampling(
        frames=count,
        fps=round(count / duration, 6),
        requested_fps=settings.fps,
        subsampled=count < unbounded,
    )
    return indices, sampling


def episode_video(episode: Episode, camera: str, settings: VideoSettings) -> tuple[Video, VideoSampling]:
    try:
        indices, sampling = sample_indices(episode.length, episode.fps, settings)
    except ValueError as e:
        raise EpisodeError(f"{episode.source}: episode {episode.index}: field 'length': {e}") from None
    frames = episode.frames(camera, indices)
    video = Video(
        frames=frames,
        frame_indices=tuple(indices),
        fps=sampling.fps,
        source_fps=episode.fps,
        total_frames=episode.length,
    )
    return video, sampling
