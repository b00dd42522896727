"""Run a module that imports TensorFlow in a child process (``python -m <module>``, JSON in on stdin,
JSON out on its last stdout line).

TensorFlow and triton (vLLM's) both carry LLVM, and importing TensorFlow before triton in one process
aborts it, so tread never imports TensorFlow itself. A child reports bad input as one stderr line
``rlds-error: <message>`` (exit 2); `run_tf_child` raises it as `error`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

ERROR_PREFIX = "rlds-error: "


def run_tf_child(module: str, payload: object, error: type[Exception], what: str) -> Any:
    """The child's JSON answer; `error` with its one-line message (or what failed, `what`) otherwise."""
    env = {
        **os.environ,
        "TF_CPP_MIN_LOG_LEVEL": "2",
        "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES", ""),
    }
    proc = subprocess.run(
        [sys.executable, "-m", module],
        input=json.dumps(payload),
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        mine = [ln[len(ERROR_PREFIX) :] for ln in lines if ln.startswith(ERROR_PREFIX)]
        if mine:
            raise error(mine[-1])
        if any("No module named 'tensorflow" in ln for ln in lines):
            raise error(
                "RLDS needs TensorFlow and tensorflow-datasets: pip install -e '.[rlds]' "
                "(scripts/setup.sh installs requirements-rlds.txt)"
            )
        raise error(f"{what} failed (exit {proc.returncode}): {lines[-1] if lines else 'no output'}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def child_main(work: Any) -> int:
    """A child's main: `work(payload)` -> its JSON answer on stdout; a ValueError (DatasetError,
    EpisodeError, RldsError: one line naming the file and episode) -> one `rlds-error:` line, exit 2."""
    import logging

    logging.getLogger("absl").setLevel(logging.ERROR)
    payload = json.loads(sys.stdin.read())
    try:
        answer = work(payload)
    except ValueError as e:
        print(f"{ERROR_PREFIX}{' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(json.dumps(answer))
    return 0
