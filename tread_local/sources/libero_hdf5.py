"""Episodes of raw LIBERO (robomimic-layout) HDF5 demo files, read lazily through h5py.

Layout read (LIBERO's ``scripts/create_dataset.py``; robomimic files share it)::

    data                      attrs: problem_info (JSON with language_instruction), env_args (JSON), ...
    data/demo_<i>             attrs: num_samples (= T)
    data/demo_<i>/actions     (T, 7) float
    data/demo_<i>/obs/        agentview_rgb, eye_in_hand_rgb (T, H, W, 3) uint8; ee_pos (T, 3),
                              ee_ori (T, 3, axis-angle), ee_states (T, 6), gripper_states (T, 2), ...

What an Episode shows, and why:

* Index: demos sorted by their number (demo_10 after demo_9), numbered 0, 1, ... across the files
  in sorted file order. For a LIBERO file (demo_0 ... demo_49) the index is the demo's number;
  messages always name the file and the demo as well.
* Cameras are named as in LeRobot's LIBERO datasets (``lerobot/libero``):
  ``observation.images.image`` = agentview_rgb, ``observation.images.image2`` = eye_in_hand_rgb.
* Orientation: LIBERO renders with OpenGL, so the stored images are upside down (LIBERO #11).
  With ``unflip=True`` (the default) every image is rotated 180 degrees (``image[::-1, ::-1]``), as
  openvla's LIBERO pipeline does; lerobot/libero and the policies trained on it see that
  orientation. ``unflip=False`` gives the pixels exactly as stored.
* Arrays, float32 like lerobot/libero: ``observation.state`` = ee_pos (3) + ee_ori (3, axis-angle)
  + gripper_states (2), i.e. lerobot/libero's 8-dim state (ee_states (6) stands in for ee_pos +
  ee_ori when they are absent; parts a file does not have are left out, so the width can be
  smaller); ``action`` = actions (T, 7).
* fps: the env's control rate, ``env_args["env_kwargs"]["control_freq"]`` (20 Hz in LIBERO),
  else 20; a given ``fps`` overrides it.
* Frames identity (what a rerun compares, Episode.frames_identity): the file's name, the demo's image
  dataset (path, dtype and shape, bytes stored), a digest of its first, middle and last stored frames
  and the orientation; three frames, not all: an episode's identity reads about 150 KB at 128 x 128.

What fails what: a path that is not an HDF5 file, a file without ``data/demo_*`` groups, or a
source where no demo has image observations raises DatasetError (the whole source). Each demo's
layout is checked against the first demo with images (cameras, image size, action and state
widths, at least 2 frames) when the source is opened, from metadata only; a demo that does not
fit, and one whose actions or state hold NaN or inf (checked on its first read), keeps its
Episode, whose frame and array readers raise EpisodeError naming the file, the demo and the
field, so the pipeline fails that episode alone. A file without a usable
``problem_info.language_instruction`` gives its episodes the instruction "", which fails them
at stage 1, as a LeRobot episode without a task does.

The LeRobot v3.0 copy (`tread convert libero`, and D when relabelling HDF5 input): the source's episodes
are written in index order through formats.lerobot_v3.write_dataset (one mp4 per episode and camera,
replaced atomically): features ``observation.images.image`` and ``observation.images.image2`` (videos),
``observation.state`` and ``action``; task = the file's instruction. A demo that cannot be read (its
Episode raises EpisodeError, or it has no instruction) is skipped, so a copy's episode numbers can differ
from the source's. ``meta/tread_source.json`` (sources/copy.py) records the source episode, file and demo
of each copy episode, the skipped ones with their errors, the options and the source files' fingerprint.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from pydantic import Field

from tread_local.episodes import Episode, EpisodeError
from tread_local.formats.lerobot_v3 import DatasetError, NewEpisode, write_dataset
from tread_local.sources.base import D_DIR, Source, SourceOptions, VideoMode
from tread_local.sources.copy import (
    SOURCE_MAP_PATH,
    Conversion,
    check_output,
    conversion,
    fingerprint,
    reused_copy,
    write_record,
)

AGENT_CAMERA = "observation.images.image"
WRIST_CAMERA = "observation.images.image2"
CAMERA_FIELDS = {AGENT_CAMERA: "obs/agentview_rgb", WRIST_CAMERA: "obs/eye_in_hand_rgb"}  # key -> path in a demo
# observation.state, in order: alternatives for each part (first present wins), (T, width) each
STATE_PARTS: tuple[tuple[tuple[str, ...], ...], ...] = (
    (("obs/ee_pos", "obs/ee_ori"), ("obs/ee_states",)),
    (("obs/gripper_states",),),
)
DEFAULT_FPS = 20  # LIBERO's control_freq
MIN_FRAMES = 2  # fewer frames show no motion to decompose or segment
SUFFIXES = (".hdf5", ".h5")
FORMAT = "libero_hdf5"  # as D's record names it
_DEMO = re.compile(r"demo_(\d+)")


def is_hdf5_path(path: str | Path) -> bool:
    """Whether `path` names LIBERO input by its shape: a .hdf5/.h5 file, or a folder holding some."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in SUFFIXES
    return path.is_dir() and bool(_hdf5_files(path))


def libero_files(path: str | Path) -> tuple[Path, ...]:
    """The HDF5 files of a source: the file itself, or a folder's *.hdf5 / *.h5 files sorted by name."""
    path = Path(path)
    if path.is_file():
        return (path,)
    if not path.is_dir():
        raise DatasetError(f"{path}: dataset file or folder does not exist")
    files = _hdf5_files(path)
    if not files:
        raise DatasetError(f"{path}: no LIBERO HDF5 files ({', '.join('*' + s for s in SUFFIXES)}) in the folder")
    return tuple(files)


def _hdf5_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)


@dataclass(frozen=True)
class Demo:
    """Where one episode lies: its file and its group, and the layout its readers use."""

    file: Path
    name: str  # "demo_3"
    index: int  # the Episode's index
    length: int  # frames (rows of actions)
    cameras: dict[str, str] = field(repr=False)  # camera key -> dataset path inside the file
    state: tuple[str, ...] = field(repr=False)  # dataset paths concatenated into observation.state
    problem: str | None = None  # why the demo cannot be used (found from metadata), or None

    @property
    def group(self) -> str:
        return f"data/{self.name}"

    def where(self, path: str | None = None) -> str:
        """The start of a message about this demo (or one of its fields, a path inside the demo)."""
        head = f"{self.file}: episode {self.index}"
        return f"{head}: field '{self.group}/{path}'" if path else f"{head} ({self.group})"


class LiberoDemos:
    """One Episode per demo of a LIBERO HDF5 file or folder of files, read lazily (see the module doc)."""

    def __init__(
        self, path: str | Path, camera: str | None = None, *, fps: float | None = None, unflip: bool = True
    ) -> None:
        self.root = Path(path)
        self.unflip = unflip
        self.files = libero_files(self.root)
        if fps is not None and not fps > 0:
            raise DatasetError(f"{self.root}: fps must be positive, not {fps!r}")
        self.demos: list[Demo] = []
        self.instructions: dict[Path, str] = {}  # per file
        self.fps_of: dict[Path, float] = {}  # per file
        reference = self._reference_layout()
        for file in self.files:
            with _open(file) as f:
                data, names = _demos_of(file, f)
                self.instructions[file] = _instruction(data.attrs)
                self.fps_of[file] = fps if fps is not None else _control_freq(data.attrs)
                if file == self.files[0]:
                    self.robot_type = _robot_type(data.attrs)
                for name in names:
                    self.demos.append(_demo(file, name, len(self.demos), data[name], reference))
        self.cameras: tuple[str, ...] = tuple(k for k in CAMERA_FIELDS if k in reference.cameras)
        chosen = self.cameras[0] if camera is None else camera
        if chosen not in self.cameras:
            raise DatasetError(
                f"{self.root}: unknown camera key {chosen!r} (field 'camera'; cameras: {', '.join(self.cameras)})"
            )
        self.cameras = (chosen, *(k for k in self.cameras if k != chosen))
        self.episodes = [
            Episode(
                source=str(demo.file),
                index=demo.index,
                instruction=self.instructions[demo.file],
                fps=self.fps_of[demo.file],
                length=demo.length,
                cameras=self.cameras,
                read_frames=reader.frames,
                read_arrays=reader.arrays,
                read_identity=reader.identity,
            )
            for demo, reader in ((d, _DemoReader(d, unflip)) for d in self.demos)
        ]

    def _reference_layout(self) -> _Layout:
        """The layout of the first demo with images: every demo is checked against it."""
        for file in self.files:
            with _open(file) as f:
                data, names = _demos_of(file, f)
                for name in names:
                    layout = _Layout.of(data[name])
                    if layout.cameras and layout.action_width is not None:
                        return layout
        fields = ", ".join(CAMERA_FIELDS.values())
        raise DatasetError(f"{self.root}: no demo has image observations ({fields}) and actions")


def open_libero_hdf5(
    path: str | Path, camera: str | None = None, *, fps: float | None = None, unflip: bool = True
) -> list[Episode]:
    """One Episode per demo, in index order; `camera` (default: agentview) comes first in Episode.cameras."""
    return LiberoDemos(path, camera, fps=fps, unflip=unflip).episodes


def convert_libero(source: str | Path, out: str | Path, *, fps: int | None = None, unflip: bool = True) -> Conversion:
    """Write the LIBERO HDF5 file or folder `source` as a LeRobot v3.0 dataset at `out` (see the module doc).

    `fps` (default: the files' control rate, 20 in LIBERO) must be an int, as LeRobot's info.json
    holds it; `unflip` rotates the stored (upside-down) images upright, see sources.libero_hdf5.
    """
    src = LiberoDemos(source, fps=fps, unflip=unflip)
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
        "format": FORMAT,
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


class LiberoOptions(SourceOptions):
    """`source.options` of LIBERO HDF5 input (those of `tread convert libero`)."""

    fps: int | None = Field(None, ge=1)  # None: the files' control rate (20 in LIBERO)
    unflip: bool = True  # rotate the stored (upside-down) images upright


@dataclass(frozen=True)
class LiberoHdf5Source(Source):
    format = FORMAT
    options_model = LiberoOptions
    options: LiberoOptions

    @classmethod
    def detect(cls, path: Path) -> bool:
        return is_hdf5_path(path)

    def episodes(self, camera: str | None, out: Path) -> list[Episode]:
        return open_libero_hdf5(self.path, camera, fps=self.options.fps, unflip=self.options.unflip)

    def d_copy(self, out: Path, video_mode: VideoMode) -> Conversion:
        """D at `<out>/D`: kept if complete and made from the same files with the same options, else
        (re)written by convert_libero (video encoded: `video_mode` does not apply)."""
        fps, unflip = self.options.fps, self.options.unflip
        wanted = {
            "format": self.format,
            "source": str(self.path.resolve()),
            "options": {"fps": fps, "unflip": unflip},
            "files": fingerprint(libero_files(self.path)),
        }
        kept = reused_copy(out / D_DIR, wanted)
        return kept or convert_libero(self.path, out / D_DIR, fps=fps, unflip=unflip)

    def files(self) -> list[Path]:
        return list(libero_files(self.path))


def _new_episode(ep: Episode) -> NewEpisode:
    if not ep.instruction.strip():
        raise EpisodeError(
            f"{ep.source}: episode {ep.index}: attribute 'data/problem_info': no language_instruction for the task"
        )
    frames = {camera: ep.frames(camera, range(ep.length)) for camera in ep.cameras}
    return NewEpisode(task=ep.instruction, frames=frames, arrays=ep.arrays())


# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _open(path: Path) -> Iterator[h5py.File]:
    """h5py.File(path, "r"), with DatasetError for a file that is not HDF5 or cannot be opened."""
    if not h5py.is_hdf5(path):
        raise DatasetError(f"{path}: not an HDF5 file (LIBERO demos are HDF5)")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the HDF5 file: {exc}") from exc
    with f:
        yield f


def _demos_of(file: Path, f: h5py.File) -> tuple[h5py.Group, list[str]]:
    """The 'data' group and its demo names sorted by number (demo_10 after demo_9)."""
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        raise DatasetError(f"{file}: not a LIBERO/robomimic demo file (no group 'data')")
    names = sorted((n for n in data if _DEMO.fullmatch(n)), key=lambda n: int(n[len("demo_") :]))
    if not names:
        raise DatasetError(f"{file}: group 'data' holds no demos (data/demo_<i>)")
    return data, names


def _attr_text(attrs: h5py.AttributeManager, name: str) -> str | None:
    value = attrs.get(name)
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, bytes | np.bytes_):
        value = value.decode("utf-8", "replace")
    return value if isinstance(value, str) else None


def _json_attr(attrs: h5py.AttributeManager, name: str) -> dict[str, Any]:
    try:
        value = json.loads(_attr_text(attrs, name) or "")
    except json.JSONDecodeError:
        return {}
    return value if isinstance(value, dict) else {}


def _instruction(attrs: h5py.AttributeManager) -> str:
    text = _json_attr(attrs, "problem_info").get("language_instruction")
    return " ".join(text.split()) if isinstance(text, str) else ""


def _control_freq(attrs: h5py.AttributeManager) -> float:
    kwargs = _json_attr(attrs, "env_args").get("env_kwargs")
    freq = kwargs.get("control_freq") if isinstance(kwargs, dict) else None
    ok = isinstance(freq, int | float) and not isinstance(freq, bool) and freq > 0
    return freq if ok else DEFAULT_FPS


def _robot_type(attrs: h5py.AttributeManager) -> str:
    kwargs = _json_attr(attrs, "env_args").get("env_kwargs")
    robots = kwargs.get("robots") if isinstance(kwargs, dict) else None
    robot = robots[0] if isinstance(robots, list) and robots else robots
    return robot.lower() if isinstance(robot, str) and robot else "unknown"  # LIBERO: "panda"


@dataclass(frozen=True)
class _Layout:
    """What a demo holds, from metadata: camera paths and image sizes, state parts, action width."""

    cameras: dict[str, tuple[str, tuple[int, int]]]  # key -> (path, (H, W)), well-formed images only
    state: tuple[tuple[str, int], ...]  # (path, width) in observation.state order
    action_width: int | None

    @classmethod
    def of(cls, group: h5py.Group) -> _Layout:
        cameras = {}
        for key, path in CAMERA_FIELDS.items():
            ds = group.get(path)
            if isinstance(ds, h5py.Dataset) and ds.ndim == 4 and ds.shape[3] == 3:
                cameras[key] = (path, tuple(ds.shape[1:3]))
        state = []
        for alternatives in STATE_PARTS:
            for paths in alternatives:
                found = [group.get(p) for p in paths]
                if all(isinstance(ds, h5py.Dataset) and ds.ndim == 2 for ds in found):
                    state += [(p, ds.shape[1]) for p, ds in zip(paths, found, strict=True)]
                    break
        actions = group.get("actions")
        width = actions.shape[1] if isinstance(actions, h5py.Dataset) and actions.ndim == 2 else None
        return cls(cameras, tuple(state), width)


def _demo(file: Path, name: str, index: int, group: h5py.Group, reference: _Layout) -> Demo:
    """The demo's Demo record, with the first problem its metadata shows (compared with `reference`)."""
    actions = group.get("actions")
    if isinstance(actions, h5py.Dataset) and actions.ndim >= 1:
        length = actions.shape[0]
    else:
        samples = group.attrs.get("num_samples")
        length = int(samples) if isinstance(samples, int | np.integer) and samples >= 0 else 0
    cameras = {key: path for key, (path, _) in reference.cameras.items()}
    demo = Demo(file, name, index, length, cameras, tuple(p for p, _ in reference.state))
    return replace(demo, problem=_layout_problem(demo, group, actions, reference))


def _layout_problem(demo: Demo, group: h5py.Group, actions: Any, reference: _Layout) -> str | None:
    def shape_of(ds: h5py.Dataset) -> str:
        return f"{ds.dtype} {ds.shape}"

    if not isinstance(actions, h5py.Dataset):
        return f"{demo.where('actions')}: missing"
    if actions.ndim != 2 or actions.shape[1] != reference.action_width or actions.dtype.kind not in "biuf":
        return f"{demo.where('actions')}: {shape_of(actions)}, need numbers (T, {reference.action_width})"
    if demo.length < MIN_FRAMES:
        frames = "1 frame" if demo.length == 1 else f"{demo.length} frames"
        return f"{demo.where('actions')}: {frames}; a demo needs at least {MIN_FRAMES}"
    samples = group.attrs.get("num_samples")
    if samples is not None and samples != demo.length:
        return f"{demo.where()}: attribute 'num_samples' is {samples}, but field 'actions' has {demo.length} rows"
    for path, (height, width) in reference.cameras.values():
        ds = group.get(path)
        if not isinstance(ds, h5py.Dataset):
            return f"{demo.where(path)}: missing (a demo needs image observations)"
        if ds.shape != (demo.length, height, width, 3) or ds.dtype != np.uint8:
            return f"{demo.where(path)}: {shape_of(ds)}, need uint8 ({demo.length}, {height}, {width}, 3)"
    for path, width in reference.state:
        ds = group.get(path)
        if not isinstance(ds, h5py.Dataset):
            return f"{demo.where(path)}: missing (other demos have it in observation.state)"
        if ds.shape != (demo.length, width) or ds.dtype.kind not in "biuf":
            return f"{demo.where(path)}: {shape_of(ds)}, need numbers ({demo.length}, {width})"
    return None


class _DemoReader:
    """Frame and array readers of one demo; the file is opened per read, so nothing stays open."""

    def __init__(self, demo: Demo, unflip: bool) -> None:
        self.demo, self.unflip = demo, unflip
        self._finite = False  # the arrays were read once and hold finite numbers only

    def frames(self, camera: str, indices: Sequence[int]) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB in the order of `indices`, rotated 180 degrees if unflip."""
        path = self.demo.cameras[camera]
        wanted = sorted(set(indices))
        with self._open() as f:
            if not self._finite:
                self._arrays(f)
            if not wanted:
                raise EpisodeError(f"{self.demo.where(path)}: no frame indices asked for")
            ds = f[self.demo.group][path]
            lo, hi = wanted[0], wanted[-1] + 1
            try:
                # One contiguous read unless the frames asked for are sparse (h5py point selection is slow).
                block = ds[lo:hi][np.array(wanted) - lo] if hi - lo <= 2 * len(wanted) else ds[wanted]
            except OSError as exc:
                raise EpisodeError(f"{self.demo.where(path)}: cannot read: {exc}") from exc
        position = {i: k for k, i in enumerate(wanted)}
        frames = block[[position[i] for i in indices]]
        return np.ascontiguousarray(frames[:, ::-1, ::-1] if self.unflip else frames)

    def arrays(self) -> dict[str, np.ndarray]:
        with self._open() as f:
            return self._arrays(f)

    def identity(self, camera: str) -> str:
        """Episode.frames_identity: the file's name, the demo's image dataset of `camera` (path, dtype and shape, bytes
        stored), a digest of three of its frames as stored (first, middle, last: an uncompressed file rewritten with
        other pixels keeps its sizes) and the orientation they are read in (source.options.unflip)."""
        path = self.demo.cameras[camera]
        with self._open() as f:
            ds = f[self.demo.group][path]
            try:
                sampled = ds[sorted({0, self.demo.length // 2, self.demo.length - 1})]
            except OSError as exc:
                raise EpisodeError(f"{self.demo.where(path)}: cannot read: {exc}") from exc
            layout = f"{self.demo.group}/{path} {ds.dtype}{list(ds.shape)} {ds.id.get_storage_size()}"
        digest = hashlib.sha256(np.ascontiguousarray(sampled).tobytes()).hexdigest()[:16]
        return f"{self.demo.file.name} {layout} {digest} {'upright' if self.unflip else 'as-stored'}"

    @contextlib.contextmanager
    def _open(self) -> Iterator[h5py.File]:
        if self.demo.problem:
            raise EpisodeError(self.demo.problem)
        try:
            f = h5py.File(self.demo.file, "r")
        except OSError as exc:  # the file changed or went away since the source was opened
            raise EpisodeError(f"{self.demo.where()}: cannot open the file: {exc}") from exc
        with f:
            yield f

    def _arrays(self, f: h5py.File) -> dict[str, np.ndarray]:
        """The demo's arrays, once they are found to hold finite numbers (a cheap read: T x 15 values).

        Frames are read only after this check too, so a demo with NaN actions fails at its first read.
        """
        group = f[self.demo.group]
        arrays: dict[str, np.ndarray] = {}
        try:
            parts = {path: group[path][()] for path in self.demo.state}
            actions = group["actions"][()]
        except OSError as exc:
            raise EpisodeError(f"{self.demo.where()}: cannot read the arrays: {exc}") from exc
        for path, values in (*parts.items(), ("actions", actions)):
            bad = ~np.isfinite(values)
            if bad.any():
                rows = np.flatnonzero(bad.any(axis=1))
                raise EpisodeError(
                    f"{self.demo.where(path)}: {int(bad.sum())} NaN or infinite values (first at row {rows[0]})"
                )
        if parts:
            arrays["observation.state"] = np.concatenate(list(parts.values()), axis=1).astype(np.float32)
        arrays["action"] = actions.astype(np.float32)
        self._finite = True
        return arrays
