"""Atomic file operations: a file or a folder is replaced only once its new content is complete, so readers see
the old one or the new one, never a part.

- atomic_writer / write_atomic / dump_json: one file, written to a temp file in the same folder (".<name>.<random>
  .tmp"), fsynced and renamed over the target.
- staged_dir: a whole folder, built beside its target (".<name>.tmp-<tag>") and swapped in by two renames.
  What it replaces is only ever what a command wrote: check_replaceable refuses (OutputFolderError) a folder
  that holds other files than a folder of its FolderKind (a LeRobot dataset, a report, the tiny model...), and
  the working folder or one that contains it, empty or not.

tread_local.lock removes what a killed run left of either in its output folder (hidden names ending in ".tmp" or
holding ".tmp-" / ".old-").
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal

from tread_local.errors import OutputFolderError


@contextlib.contextmanager
def atomic_writer(path: Path, mode: Literal["w", "wb"] = "w") -> Iterator[IO]:
    """A file that replaces `path` when the block ends without an error (temp file in the same
    folder, fsync, atomic rename), and is removed otherwise. Readers see the old or the new file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _new_file_mode())  # mkstemp's 0600 would hide a shared output folder's files from the others
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _new_file_mode() -> int:
    """The mode open() gives a new file: 0666 less the umask (read by setting a stricter one for an instant)."""
    umask = os.umask(0o077)
    os.umask(umask)
    return 0o666 & ~umask


def write_atomic(path: Path, text: str) -> None:
    """Write text to path via a temp file in the same folder and an atomic rename."""
    with atomic_writer(path) as f:
        f.write(text)


def dump_json(path: Path, data: object) -> None:
    write_atomic(path, json.dumps(data, indent=2) + "\n")


@dataclass(frozen=True)
class FolderKind:
    """A kind of folder a command replaces whole: `what` names it in messages ("a LeRobot dataset"); `marks` are
    glob patterns, relative to the folder, of files that a folder of the kind holds (one is enough)."""

    what: str
    marks: tuple[str, ...]

    def holds(self, folder: Path) -> bool:
        """Whether `folder` holds a file matching one of the marks."""
        return any(p.is_file() for mark in self.marks for p in folder.glob(mark))


def check_replaceable(folder: Path, kind: FolderKind, hint: str = "choose another folder") -> None:
    """Refuse (OutputFolderError) to replace `folder` unless it is absent, an empty folder or a folder of `kind`,
    and is neither the working folder nor one that contains it. `hint` ends the message: how to choose another.

    staged_dir checks this itself; a command checks it first too where it has work to do before it writes.
    """
    folder = Path(folder)
    if not folder.exists():
        return
    if not folder.is_dir():
        raise OutputFolderError(f"{folder}: exists and is not a folder; {hint}")
    with contextlib.suppress(OSError):  # a working folder that was deleted contains nothing
        if Path.cwd().resolve().is_relative_to(folder.resolve()):
            raise OutputFolderError(f"{folder}: is the working folder or contains it; refusing to replace it ({hint})")
    if any(folder.iterdir()) and not kind.holds(folder):
        raise OutputFolderError(
            f"{folder}: exists and is not {kind.what}; refusing to replace it "
            f"(it holds no {' or '.join(kind.marks)}; {hint})"
        )


@contextlib.contextmanager
def staged_dir(out_root: Path, kind: FolderKind) -> Iterator[Path]:
    """An empty folder beside out_root that replaces it on success and is removed on failure.

    Readers see either the old folder or the complete new one: the swap is two renames on one
    filesystem (out_root is absent only between them), and the old copy is deleted afterwards.
    An existing out_root must be one check_replaceable allows for `kind` (checked before anything is written).
    """
    check_replaceable(out_root, kind)
    out_root = Path(os.path.abspath(out_root))  # "." and "a/.." have a name and a parent to stage beside
    out_root.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:12]
    stage = out_root.parent / f".{out_root.name}.tmp-{tag}"
    stage.mkdir()
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = out_root.parent / f".{out_root.name}.old-{tag}"
    had_old = out_root.exists()
    if had_old:
        os.rename(out_root, old)
    try:
        os.rename(stage, out_root)
    except BaseException:
        if had_old:
            os.rename(old, out_root)
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if had_old:
        shutil.rmtree(old)
