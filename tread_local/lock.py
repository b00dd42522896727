"""One run at a time per output folder: an exclusive lock on `<output>/.tread.lock`.

The lock is an flock, so the kernel releases it when its holder dies (SIGKILL included): a
killed run never leaves a stale lock behind."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_FILE = ".tread.lock"


class OutputLocked(RuntimeError):
    pass


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the output folder's lock, or raise OutputLocked naming the process that holds it."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / LOCK_FILE).open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise OutputLocked(
                f"{out}: another tread run (PID {holder}) is using this output folder; wait for it to end or stop it"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
