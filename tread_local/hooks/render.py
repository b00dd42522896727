"""The generated training files' text: Jinja templates in hooks/templates/, rendered exactly.

The hooks (hooks.py, openpi.py, octo.py) keep the logic (validation, weights, dataset kwargs) and pass
plain values; the templates hold the files' text. Set up like prompts.py's environment (a missing value
is an error, no HTML escaping), with two differences the generated files need: the template's final
newline is kept (the files end with one), and a block tag on a line of its own leaves no blank line.

Filters for values spliced into code (plain ``{{ x }}`` is ``str(x)``, for comments and prose):

* ``py``: ``python_literal(x)``, a Python literal (strings, numbers, lists, tuples and dicts of them) as ruff
  format writes it; ``py(indent)`` for one that starts on a line indented by `indent`, ``py(indent, at=column)``
  for an assignment's right-hand side starting at `column` (ruff wraps one that fits no other way in parentheses);
* ``sh``: ``shlex.quote(x)``, one shell word.

Generated Python (``*.py.j2``) keeps the project's own style (pyproject.toml's [tool.ruff]: ``ruff check`` and
``ruff format --check`` pass on the hooks' files, tests/hooks/test_openpi_v21.py and tests/hooks/test_rlds_octo.py): the
templates are written as ruff formats them, the literals too, and a line that nothing can shorten (a long path in
a string or a comment) gets ``# noqa: E501``.
"""

from __future__ import annotations

import functools
import io
import math
import shlex
import tokenize
import unicodedata
from pathlib import Path, PurePath
from typing import Any

import jinja2

TEMPLATES_DIR = Path(__file__).resolve().parent / "templates"  # package data (pyproject.toml)
LINE_LENGTH = 120  # pyproject.toml's [tool.ruff] line-length, which generated Python keeps
INLINE = 60  # the longest list, tuple or dict literal written on one line (a template's prefix leaves the rest)
NOQA_LONG = "  # noqa: E501"


@functools.cache
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES_DIR),
        undefined=jinja2.StrictUndefined,  # a template naming a missing value is an error, not ""
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )
    env.filters["py"] = python_literal
    env.filters["sh"] = shlex.quote
    return env


def render(template: str, **values: Any) -> str:
    """The text of templates/<template> with `values` (Python, *.py.j2: with its unshortenable lines marked)."""
    try:
        text = _environment().get_template(template).render(**values)
    except jinja2.TemplateNotFound as e:
        raise FileNotFoundError(
            f"{TEMPLATES_DIR}: template {e.name} not found (is the package data installed?)"
        ) from None
    return mark_long_lines(text) if template.endswith(".py.j2") else text


def python_literal(value: Any, indent: int = 0, at: int | None = None) -> str:
    """`value` (str, Path, int, float, bool, None, and lists, tuples and dicts of them) as ruff format writes it:
    strings in double quotes (single ones where that saves escapes); a list, tuple or dict on one line when that
    takes at most INLINE characters, else one item a line with a trailing comma (which ruff keeps), its items
    indented by `indent` + 4. `at`: the column where an assignment's right-hand side starts; ruff puts one that
    is too long there but fits on a line of its own in parentheses, and so does this."""
    text = _literal(value, indent)
    if at is not None and "\n" not in text and at + _width(text) > LINE_LENGTH >= indent + 4 + _width(text):
        return f"(\n{' ' * (indent + 4)}{text}\n{' ' * indent})"
    return text


def _literal(value: Any, indent: int) -> str:
    if isinstance(value, PurePath):
        value = str(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{value!r}: a float with no Python literal")
    if value is None or isinstance(value, bool | int | float):
        return repr(value)
    if isinstance(value, dict):
        return _container(
            "{", [f"{_literal(k, indent + 4)}: {_literal(v, indent + 4)}" for k, v in value.items()], "}", indent
        )
    if isinstance(value, tuple) and len(value) == 1:  # its comma is no magic trailing comma for ruff
        return f"({_literal(value[0], indent)},)"
    if isinstance(value, tuple | list):
        brackets = "()" if isinstance(value, tuple) else "[]"
        return _container(brackets[0], [_literal(v, indent + 4) for v in value], brackets[1], indent)
    raise TypeError(f"{type(value).__name__} {value!r}: no Python literal for it")


def _container(opening: str, items: list[str], closing: str, indent: int) -> str:
    inline = f"{opening}{', '.join(items)}{closing}"
    if _width(inline) <= INLINE and "\n" not in inline:
        return inline
    return opening + "\n" + "".join(f"{' ' * (indent + 4)}{item},\n" for item in items) + " " * indent + closing


def _string(text: str) -> str:
    """A string literal in ruff format's quotes: double, unless the text holds more double quotes than single."""
    quote = "'" if text.count('"') > text.count("'") else '"'
    escaped = ("\\" + c if c in (quote, "\\") else c if c.isprintable() else repr(c)[1:-1] for c in text)
    return quote + "".join(escaped) + quote


def _width(line: str) -> int:
    """The columns a line takes, as ruff counts them (wide East Asian characters take two)."""
    return sum(2 if unicodedata.east_asian_width(c) in "WF" else 1 for c in line)


def _too_long(line: str) -> bool:
    """Whether ruff's E501 takes `line` as too long: wider than LINE_LENGTH, and neither one word (nothing to
    break) nor ending in a URL that starts within the limit."""
    width, words = _width(line), line.split()
    if width <= LINE_LENGTH or len(words) < 2:
        return False
    return not ("://" in words[-1] and width - _width(words[-1]) <= LINE_LENGTH)


def mark_long_lines(source: str) -> str:
    """`source` (Python) with NOQA_LONG after each line ruff's E501 would flag: a template's own lines are short,
    so these hold a long value that no line break can shorten (a path in a string or a comment). A line inside a
    multi-line string is marked at the string's last line, where ruff reads it."""
    lines = source.split("\n")
    last_line: dict[int, int] = {}  # 0-based line inside a multi-line string -> the string's last line
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.STRING and token.start[0] < token.end[0]:
            last_line.update(dict.fromkeys(range(token.start[0] - 1, token.end[0]), token.end[0] - 1))
    for n in sorted({last_line.get(i, i) for i, line in enumerate(lines) if _too_long(line)}):
        lines[n] += NOQA_LONG
    return "\n".join(lines)
