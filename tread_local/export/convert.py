"""LIBERO HDF5 demos as a LeRobot v3.0 dataset: `tread convert libero`, and D when relabelling HDF5 input.

The source's episodes are written in index order through formats.lerobot_v3.write_dataset
(one mp4 per episode and camera, replaced atomically): features ``observation.images.image`` and
``observation.images.image2`` (videos), ``observation.state`` and ``action``; task = the file's
instruction. A demo that cannot be read (its Episode raises EpisodeError, or it has no instruction)
is skipped, so a copy's episode numbers can differ from the source's. ``meta/tread_source.json``
(sources/copy.py) records the source episode, file and demo of each copy episode, the skipped ones
with their errors, the options and the source files' fingerprint.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from tread_local.episodes import Episode, EpisodeError
from tread_local.formats.lerobot_v3 import DatasetError, NewEpisode, write_dataset
from tread_local.sources.copy import (
    SOURCE_MAP_PATH,
    Conversion,
    check_output,
    conversion,
    fingerprint,
    reused_copy,
    write_record,
)
from tread_local.sources.libero_hdf5 import LiberoHdf5Source, libero_files

__all__ = ["SOURCE_MAP_PATH", "Conversion", "convert_libero", "ensure_converted"]


def convert_libero(source: str | Path, out: str | Path, *, fps: int | None = None, unflip: bool = True) -> Conversion:
    """Write the LIBERO HDF5 file or folder `source` as a LeRobot v3.0 dataset at `out` (see the module doc).

    `fps` (default: the files' control rate, 20 in LIBERO) must be an int, as LeRobot's info.json
    holds it; `unflip` rotates the stored (upside-down) images upright, see sources.libero_hdf5.
    """
    src = LiberoHdf5Source(source, fps=fps, unflip=unflip)
    out = Path(out)
    check_output(src.root, out)
    rates = sorted({ep.fps for ep in src.episodes})
    if len(rates) != 1 or float(rates[0]) != int(rates[0]):
        raise DatasetError(f"{src.root}: control rates {rates} are not one whole number of Hz; give fps (--fps)")
    written: list[int] = []
    skipped: list[tuple[int, str]] = []

    def episodes() -> Iterator[NewEpisode]:
        for ep in src.episodes:
            try:
                episode = _new_episode(ep)
            except EpisodeError as e:
                skipped.append((ep.index, str(e)))
                continue
            written.append(ep.index)
            yield episode

    (out / SOURCE_MAP_PATH).unlink(missing_ok=True)  # an old copy stays marked unfinished until the new one is done
    try:
        write_dataset(out, fps=int(rates[0]), episodes=episodes(), robot_type=src.robot_type)
    except DatasetError:
        if skipped and not written:
            raise DatasetError(
                f"{src.root}: no demo could be converted ({len(skipped)} skipped; first: {skipped[0][1]})"
            ) from None
        raise
    demos = {d.index: d for d in src.demos}
    record = {
        "format": "libero_hdf5",
        "source": str(src.root.resolve()),
        "options": {"fps": fps, "unflip": unflip},
        "fps": int(rates[0]),
        "files": fingerprint(src.files),
        "episodes": [{"source_episode": i, "file": str(demos[i].file), "demo": demos[i].name} for i in written],
        "skipped": [
            {"source_episode": i, "file": str(demos[i].file), "demo": demos[i].name, "error": why} for i, why in skipped
        ],
    }
    write_record(out, record)
    kept = set(written)
    return conversion(out, record, sum(ep.length for ep in src.episodes if ep.index in kept), reused=False)


def ensure_converted(source: str | Path, out: str | Path, *, fps: int | None = None, unflip: bool = True) -> Conversion:
    """The LeRobot copy of `source` at `out`: kept if complete and made from the same files with the
    same options, else (re)written by convert_libero."""
    wanted = {
        "format": "libero_hdf5",
        "source": str(Path(source).resolve()),
        "options": {"fps": fps, "unflip": unflip},
        "files": fingerprint(libero_files(source)),
    }
    kept = reused_copy(Path(out), wanted)
    return kept or convert_libero(source, out, fps=fps, unflip=unflip)


def _new_episode(ep: Episode) -> NewEpisode:
    if not ep.instruction.strip():
        raise EpisodeError(
            f"{ep.source}: episode {ep.index}: attribute 'data/problem_info': no language_instruction for the task"
        )
    frames = {camera: ep.frames(camera, range(ep.length)) for camera in ep.cameras}
    return NewEpisode(task=ep.instruction, frames=frames, arrays=ep.arrays())
