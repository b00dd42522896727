"""Make an installed lerobot 0.6.x importable on Python 3.11: rewrite its PEP 695 syntax (Python 3.12) into the
older spelling with the same meaning. For the tests that check our output with lerobot 0.6.1's own code on this
machine's Python 3.11 (scripts/setup.sh installs it under .venv/lerobot-v61); a Python 3.12 box installs lerobot
normally instead.

    python scripts/lerobot_py311.py DIR/lerobot

The sites (lerobot 0.6.1): `type X = ...` aliases (motors/motors_bus.py, datasets/aggregate.py), the generic classes
`DataProcessorPipeline[TInput, TOutput]` (processor/pipeline.py) and `Backtrackable[T]`
(datasets/streaming_dataset.py) and the generic function `deserialize_json_into_object[T: JsonLike]`
(utils/io_utils.py). Each file is compiled afterwards: a site this script does not know stops it, naming the file.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ALIAS = re.compile(r"^type (\w+) = ", re.M)  # a type alias statement -> a plain assignment
# generic classes and functions, with their decorators (the type variables go above those)
GENERIC_CLASS = re.compile(r"^((?:@.*\n)*)class (\w+)\[([\w, ]+)\](?:\((.*)\))?:", re.M)
GENERIC_DEF = re.compile(r"^((?:@.*\n)*)def (\w+)\[(\w+): (\w+)\]\(", re.M)


def _typevars(names: str, bound: str | None = None) -> str:
    extra = f", bound={bound!r}" if bound else ""
    return "".join(f'{n.strip()} = _TypeVar("{n.strip()}"{extra})\n' for n in names.split(","))


def backport(text: str) -> str:
    text = ALIAS.sub(r"\1 = ", text)
    header = "from typing import Generic as _Generic, TypeVar as _TypeVar\n"
    text = GENERIC_CLASS.sub(
        lambda m: f"{header}{_typevars(m[3])}{m[1]}class {m[2]}({m[4] + ', ' if m[4] else ''}_Generic[{m[3]}]):", text
    )
    return GENERIC_DEF.sub(lambda m: f"{header}{_typevars(m[3], m[4])}{m[1]}def {m[2]}(", text)


def main(package: Path) -> None:
    changed = 0
    for path in sorted(package.rglob("*.py")):
        text = path.read_text()
        new = backport(text)
        if new != text:
            path.write_text(new)
            changed += 1
        try:
            compile(new, str(path), "exec")
        except SyntaxError as e:
            raise SystemExit(
                f"lerobot_py311: {path}:{e.lineno}: not valid Python 3.11 after the rewrite: {e.msg}"
            ) from None
    print(f"lerobot_py311: {changed} files of {package} rewritten for Python 3.11")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
