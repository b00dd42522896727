"""Which frames of an episode the VLM sees, at the model card's fps and frame limit."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict

from tread_local.backends.base import Video
from tread_local.cards import VideoSettings
from tread_local.episodes import Episode


class VideoSampling(BaseModel):
    """What was sent to the VLM for one episode (kept in the labels)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int  # number of frames sent
    fps: float  # their rate on the model's time axis
    requested_fps: float  # the card's fps
    subsampled: bool  # True when the card's max_frames forced a lower rate than requested


def sample_indices(length: int, source_fps: float, settings: VideoSettings) -> tuple[list[int], VideoSampling]:
    """Frame indices at (about) the card's fps, uniformly thinned to max_frames.

    Qwen2.5-VL groups frames in temporal pairs, so the count is even and at least min_frames;
    frame k is taken at time k * duration / count, so the rate on the model's time axis is
    count / duration (equal to the card's fps unless rounding or max_frames changed it).
    """
    duration = length / source_fps
    wanted = max(1, math.ceil(duration * settings.fps - 1e-9))
    count = min(max(wanted, settings.min_frames), settings.max_frames)
    if count % 2:
        count = count + 1 if count < settings.max_frames else count - 1
    indices = [min(length - 1, int(math.floor(k * length / count + 1e-9))) for k in range(count)]
    sampling = VideoSampling(
        frames=count, fps=round(count / duration, 6), requested_fps=settings.fps, subsampled=count < wanted
    )
    return indices, sampling


def episode_video(episode: Episode, camera: str, settings: VideoSettings) -> tuple[Video, VideoSampling]:
    indices, sampling = sample_indices(episode.length, episode.fps, settings)
    frames = episode.frames(camera, indices)
    video = Video(
        frames=frames,
        frame_indices=tuple(indices),
        fps=sampling.fps,
        source_fps=episode.fps,
        total_frames=episode.length,
    )
    return video, sampling
