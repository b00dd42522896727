"""A wheel (`pip install .`, not editable) holds what the package reads at run time: every file of the top-level
prompts/ and model_cards/ where tread_local/paths.py looks for them once installed (the symlinks tread_local/_prompts
and tread_local/_model_cards, shipped as package data: pyproject.toml), and every file of tread_local/ itself. The
expected files come from the folders, so a new prompt, card or template left out of the wheel fails here."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILT_FROM = ("pyproject.toml", "README.md", "tread_local", "prompts", "model_cards")  # what the wheel is made of
DATA = ("prompts", "model_cards")  # top-level folders the package reads through its symlinks


def files(folder: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under `folder` (not through symlinked folders), bytecode left out."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and "__pycache__" not in p.parts
    }


def test_wheel_ships_prompts_model_cards_and_package(tmp_path: Path) -> None:
    assert importlib.util.find_spec("setuptools"), "setuptools (the build backend) is not in this venv"
    # built from a copy: pip builds in the tree (build/, *.egg-info), where an earlier build's files would linger
    src = tmp_path / "src"
    src.mkdir()
    for name in BUILT_FROM:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    wheel_dir = tmp_path / "wheel"
    build = subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir), str(src)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    [wheel] = wheel_dir.glob("tread_local-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        assert {n.split("/")[0] for n in z.namelist()} == {"tread_local", f"{wheel.name.split('-py3')[0]}.dist-info"}
        z.extractall(site)

    # the lookups of the installed package, run from the unpacked wheel (it comes before this venv's own install)
    probe = (
        "import json, tread_local.paths as p; "
        "print(json.dumps([p.__file__, str(p.PROMPTS_DIR), str(p.MODEL_CARDS_DIR)]))"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    module, prompts, model_cards = map(Path, json.loads(out.stdout))
    assert module.is_relative_to(site), module
    looked_up = {"prompts": prompts, "model_cards": model_cards}

    for name in DATA:
        expected = files(ROOT / name)
        assert expected, f"{name}/ is empty"
        shipped = files(looked_up[name])
        missing = sorted(set(expected) - set(shipped))
        assert not missing, f"not in the wheel under {looked_up[name].relative_to(site)}: {missing}"
        assert [k for k in expected if shipped[k] != expected[k]] == []
    package = files(ROOT / "tread_local")
    shipped = files(site / "tread_local")
    assert sorted(set(package) - set(shipped)) == [], "files of tread_local/ missing from the wheel"
    assert [k for k in package if shipped[k] != package[k]] == []
