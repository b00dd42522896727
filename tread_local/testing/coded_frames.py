"""Coded frames: every frame carries a 16-bit code (camera, episode, frame) as a 4 x 4 grid of black/white 16-pixel
blocks, which survives lossy coding, so a decoded frame tells which source frame it is; and LeRobot v3.0 episodes
of such frames with known arrays, the tests' datasets (written at FPS)."""

from __future__ import annotations

import numpy as np

from tread_local.formats.lerobot_v3 import NewEpisode

FPS = 10
SIDE = 64  # pixels; 4 x 4 blocks of 16
CAMERAS = ("observation.images.front", "observation.images.wrist")


def frame_code(camera: int, episode: int, frame: int) -> int:
    return (camera << 12) | (episode << 8) | frame


def coded_frames(codes: np.ndarray) -> np.ndarray:
    """uint8 (T, 64, 64, 3) frames showing each 16-bit code as 4 x 4 black/white blocks."""
    bits = (np.asarray(codes)[:, None] >> np.arange(16)) & 1  # (T, 16), bit k -> block k
    blocks = bits.reshape(-1, 4, 4).astype(np.uint8) * 255
    image = blocks.repeat(SIDE // 4, axis=1).repeat(SIDE // 4, axis=2)
    return np.repeat(image[..., None], 3, axis=3)


def read_codes(frames: np.ndarray) -> list[int]:
    """The codes shown by decoded frames (N, 64, 64, 3)."""
    means = frames.reshape(len(frames), 4, SIDE // 4, 4, SIDE // 4, 3).mean(axis=(2, 4, 5))
    bits = (means > 127).reshape(len(frames), 16)
    return [int((row.astype(int) << np.arange(16)).sum()) for row in bits]


def coded_episode(episode: int, length: int, task: str, cameras: tuple[str, ...] = CAMERAS) -> NewEpisode:
    t = np.arange(length)
    return NewEpisode(
        task=task,
        frames={key: coded_frames(frame_code(c, episode, t)) for c, key in enumerate(cameras)},
        arrays={
            "observation.state": np.stack([np.full(length, episode), t, np.sin(t), np.cos(t)], 1).astype(np.float32),
            "action": (np.stack([t, -t, t * episode], 1) / 7).astype(np.float32),
            "next.reward": (t == length - 1).astype(np.float32),
        },
    )
