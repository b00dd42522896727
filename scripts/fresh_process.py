"""One measurement in a fresh Python process, for the bench scripts: the script runs itself with `--child SPEC`
(a JSON file), and the child prints its result as one `RESULT <json>` line.

    if child_requested():            # at the top of the script's main()
        serve_child(measure_one)     # measure_one(spec: dict) -> dict
        return
    result = run_child(__file__, spec_file, pythonpath=..., cwd=..., what="...")
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

PREFIX = "RESULT "


def child_requested() -> bool:
    return sys.argv[1:2] == ["--child"]


def serve_child(measure: Callable[[dict], dict]) -> None:
    """Run `measure` on the spec named by `--child SPEC` and print its result line."""
    print(PREFIX + json.dumps(measure(json.loads(Path(sys.argv[2]).read_text()))), flush=True)


def run_child(script: str, spec_file: Path, *, pythonpath: Path, cwd: Path, what: str) -> dict:
    """`script --child spec_file` in a fresh interpreter importing tread_local from `pythonpath`; its result, or
    SystemExit naming `what` with the child's stderr."""
    env = os.environ | {"PYTHONPATH": str(pythonpath), "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(
        [sys.executable, script, "--child", str(spec_file)], env=env, capture_output=True, text=True, cwd=cwd
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith(PREFIX)]
    if done.returncode or not lines:
        raise SystemExit(f"{what} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return json.loads(lines[-1][len(PREFIX) :])
