"""Contact sheets: stage 2's other input form (`segment.input: sheets`). An episode's frames, sampled at
`segment.sheets.fps`, tiled left to right and top to bottom into grids of `columns` x (`frames_per_sheet` /
`columns`), each tile stamped in its top-left corner with its frame's time (seconds from the episode's first frame,
as "012.50s"), so the model reads exact times off the image instead of inferring them from a video's temporal
positions. lerobot-annotate shows its model episodes this way (src/lerobot/annotations/steerable_pipeline/frames.py
and modules/plan_subtasks_memory.py: 2 fps, 5 columns, 20 frames a sheet, 224-pixel tiles).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from PIL import Image as PILImage
from PIL import ImageDraw, ImageFont

from tread_local.config import SheetSettings
from tread_local.episodes import Episode
from tread_local.query import Image
from tread_local.video import VideoSampling


def sheet_indices(length: int, source_fps: float, settings: SheetSettings) -> tuple[list[int], VideoSampling]:
    """The frames the sheets show: one every 1 / fps seconds from the episode's first frame (the nearest frame to
    each time); where that needs more than max_sheets sheets, as many as those hold, spread evenly from the first
    frame to the last (recorded as subsampled)."""
    step = max(1.0, source_fps / settings.fps)  # source frames between two shown (every frame at most)
    wanted = math.floor((length - 1) / step + 1e-9) + 1
    most = settings.max_sheets * settings.frames_per_sheet
    if wanted <= most:
        indices = np.round(np.arange(wanted) * step).astype(int).tolist()
    else:
        indices = np.round(np.linspace(0, length - 1, most)).astype(int).tolist()
    sampling = VideoSampling(
        frames=len(indices),
        fps=round(source_fps / step if wanted <= most else len(indices) / (length / source_fps), 6),
        requested_fps=settings.fps,
        subsampled=wanted > most,
    )
    return indices, sampling


def time_label(seconds: float) -> str:
    """What a tile shows of its frame's time: "012.50s"."""
    return f"{seconds:06.2f}s"


@functools.cache
def _font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)  # Pillow's own scalable font: no font file needed


def render_sheets(frames: np.ndarray, times: Sequence[float], settings: SheetSettings) -> list[np.ndarray]:
    """uint8 RGB (N, H, W, 3) frames at `times` (seconds) -> the sheets, uint8 RGB, frames_per_sheet tiles each."""
    height, width = frames.shape[1:3]
    tile_w = settings.tile
    tile_h = max(2, round(tile_w * height / width / 2) * 2)
    font = _font(max(10, tile_w // 11))
    sheets = []
    for start in range(0, len(frames), settings.frames_per_sheet):
        chunk = range(start, min(start + settings.frames_per_sheet, len(frames)))
        rows = math.ceil(len(chunk) / settings.columns)
        sheet = PILImage.new("RGB", (settings.columns * tile_w, rows * tile_h))
        draw = ImageDraw.Draw(sheet)
        for k, i in enumerate(chunk):
            x, y = (k % settings.columns) * tile_w, (k // settings.columns) * tile_h
            sheet.paste(PILImage.fromarray(frames[i]).resize((tile_w, tile_h), PILImage.Resampling.BILINEAR), (x, y))
            text = time_label(times[i])
            left, top, right, bottom = draw.textbbox((x + 3, y + 2), text, font=font)
            draw.rectangle((left - 2, top - 2, right + 2, bottom + 2), fill=(0, 0, 0))
            draw.text((x + 3, y + 2), text, fill=(255, 255, 255), font=font)
        sheets.append(np.asarray(sheet))
    return sheets


def episode_sheets(episode: Episode, camera: str, settings: SheetSettings) -> tuple[tuple[Image, ...], VideoSampling]:
    """The episode's sheets from `camera`, and what they show (kept in the labels as stage 2's `video`)."""
    indices, sampling = sheet_indices(episode.length, episode.fps, settings)
    frames = episode.frames(camera, indices)
    sheets = render_sheets(frames, [i / episode.fps for i in indices], settings)
    return tuple(Image(sheet) for sheet in sheets), sampling
