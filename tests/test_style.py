"""The code stays formatted and lint-clean: ruff, configured in pyproject.toml ([tool.ruff]). Only the project's own
files are checked (what a user leaves in the tree, such as an example's output, is not), and the Python the hooks
generate is held to the same settings (conftest.ruff_problems, used by the hooks' tests)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("tread_local", "tests", "scripts", "finetune")  # and the top-level *.py files


def project_paths(root: Path = ROOT) -> list[str]:
    """The project's folders under `root` that exist, and its top-level Python files."""
    return [name for name in PROJECT if (root / name).is_dir()] + sorted(p.name for p in root.glob("*.py"))


@pytest.mark.parametrize("args", [("check",), ("format", "--check")], ids=" ".join)
def test_ruff_passes(args):
    paths = project_paths()
    result = subprocess.run([sys.executable, "-m", "ruff", *args, *paths], cwd=ROOT, capture_output=True, text=True)
    fix = f"ruff check --fix {' '.join(paths)}` / `ruff format {' '.join(paths)}"
    assert result.returncode == 0, f"ruff {' '.join(args)} (fix with `{fix}`):\n{result.stdout}{result.stderr}"


def test_what_a_user_leaves_in_the_tree_is_not_checked(tmp_path):
    """README's examples may leave `sample/` and `sample.tread/` (a hook's generated Python in it) in the root."""
    for folder in ("tread_local", "tests", "sample.tread/mix_D_A_1-2/openpi", "outputs"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "sample.tread/mix_D_A_1-2/openpi/pi0_fast_mix_D_A_1-2.py").write_text("x = 1\n")
    (tmp_path / "setup.py").write_text("")
    assert project_paths(tmp_path) == ["tread_local", "tests", "setup.py"]
