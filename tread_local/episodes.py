"""The one Episode record that stages and exports see of a source dataset.

Frame indices are 0-based positions inside the episode; ranges are half-open [start, end).
Times are seconds from the episode's first frame: frame i is at i / fps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from tread_local.errors import TreadError

FrameReader = Callable[[str, Sequence[int]], np.ndarray]
"""(camera key, frame indices) -> uint8 array (N, H, W, 3), RGB, in the order asked."""

ArrayReader = Callable[[], dict[str, np.ndarray]]
"""() -> per-frame numeric columns of the episode, e.g. {"observation.state": (T, S), "action": (T, A)}."""

IdentityReader = Callable[[str], str]
"""camera key -> the identity of the files its frames of the episode are read from (Episode.frames_identity)."""


class EpisodeError(TreadError, ValueError):
    """Bad input in one episode: the message names the file, the episode and the field."""


@dataclass(frozen=True)
class Episode:
    source: str  # root folder (or file) of the source dataset
    index: int  # the episode's index in its source (LeRobot: episode_index)
    instruction: str  # the original language instruction (LeRobot: the episode's task)
    fps: float  # frames per second at which the episode was recorded and encoded
    length: int  # number of frames
    cameras: tuple[str, ...]  # camera keys, e.g. ("observation.images.image", ...)
    read_frames: FrameReader = field(repr=False, compare=False)
    read_arrays: ArrayReader = field(repr=False, compare=False)
    unreadable: str = ""  # why the source cannot give it (an RLDS copy's skipped episode): the first stage fails it
    read_identity: IdentityReader | None = field(default=None, repr=False, compare=False)  # None: the source gives none

    @property
    def key(self) -> str:
        """Stable id of the episode inside its source, used in labels and file names."""
        return f"episode_{self.index:06d}"

    @property
    def duration(self) -> float:
        """Seconds covered by the episode: length / fps."""
        return self.length / self.fps

    def frames(self, camera: str, indices: Sequence[int]) -> np.ndarray:
        if camera not in self.cameras:
            raise self.unknown_camera(camera)
        bad = [i for i in indices if not 0 <= i < self.length]
        if bad:
            raise EpisodeError(
                f"{self.source}: episode {self.index}: frame indices {bad[:5]} outside 0..{self.length - 1}"
            )
        return self.read_frames(camera, list(indices))

    def unknown_camera(self, camera: str) -> EpisodeError:
        return EpisodeError(
            f"{self.source}: episode {self.index}: unknown camera key {camera!r} "
            f"(field 'camera'; available: {', '.join(self.cameras)})"
        )

    def arrays(self) -> dict[str, np.ndarray]:
        return self.read_arrays()

    def frames_identity(self, camera: str) -> str:
        """A short string that changes when the files `camera`'s frames of this episode are read from change (a
        re-encoded or re-rendered video of the same length), so that a rerun notices labels made from other frames.

        Each format builds it from what is cheap to read for every episode of a large dataset (a file's path inside
        the dataset and its size, the episode's span in it, a few stored frames; never a whole video): deterministic,
        and free of mtimes and absolute paths, so a dataset copied to another folder keeps its identities.
        "" where the source gives none (unknown). Raises EpisodeError where the files cannot be read."""
        if camera not in self.cameras:
            raise self.unknown_camera(camera)
        if self.unreadable:
            raise EpisodeError(self.unreadable)
        return "" if self.read_identity is None else self.read_identity(camera)

    def check(self, min_frames: int) -> dict[str, np.ndarray]:
        """What the stages and the exports rely on, checked before an episode's first request:
        at least one minimum segment of frames, finite numeric columns, and every camera's video
        decodable at its first and last frame (a truncated file fails here, not half-way).
        Returns each camera's first frame, decoded for the check (stage 1 shows one)."""
        if self.length < min_frames:
            raise EpisodeError(
                f"{self.source}: episode {self.index}: field 'length': {self.length} frame{'s' * (self.length != 1)}, "
                f"fewer than one minimum segment ({min_frames} frames at {self.fps:g} fps, segment.min_segment_s)"
            )
        for key, values in self.arrays().items():
            if values.dtype.kind == "f" and not np.isfinite(values).all():
                rows = np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(axis=1))
                raise EpisodeError(
                    f"{self.source}: episode {self.index}: field {key!r}: NaN or infinite values in "
                    f"{len(rows)} frames, the first at frame {rows[0]}"
                )
        return {camera: self.frames(camera, [0, self.length - 1])[0] for camera in self.cameras}
