"""Two runs on one output folder: the second is refused before it touches anything; a killed
holder leaves no stale lock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from concurrent.futures import Future

import pytest
from typer.testing import CliRunner

from tread_local.backends.base import Backend
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.lock import LOCK_FILE, OutputLocked, output_lock
from tread_local.query import Answer, Request


class Untouchable(Backend):
    def submit(self, request: Request) -> Future[Answer]:
        raise AssertionError("a refused run must not ask the model anything")


def test_a_second_run_on_the_same_folder_is_refused(sample_dataset, tmp_path):
    out = tmp_path / "out"
    cfg = load_config(None, {"dataset": str(sample_dataset), "output": str(out), "episodes": [0]})
    with output_lock(out):
        with pytest.raises(OutputLocked, match=rf"another tread run \(PID {os.getpid()}\)"):
            relabel(cfg, make_backend=lend(Untouchable()))
        result = CliRunner().invoke(app, ["relabel", "--dataset", str(sample_dataset), "--output", str(out)])
        assert result.exit_code == 2 and "is using this output folder" in result.output
        assert not (out / "labels.jsonl").exists()
    with output_lock(out):  # released: the lock can be taken again
        pass


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import time; from pathlib import Path; from tread_local.lock import output_lock\n"
            f"with output_lock(Path({str(out)!r})):\n    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(OutputLocked, match=rf"PID {holder.pid}"), output_lock(out):
        pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with output_lock(out):
        assert (out / LOCK_FILE).read_text().strip() == str(os.getpid())
