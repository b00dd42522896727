"""The errors a user can cause and fix, and one-line messages for pydantic validation errors:
"<where>: field '<dotted.path>': <problem>"."""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import ValidationError
from pydantic_core import ErrorDetails


class TreadError(Exception):
    """The root of every error a user can cause and fix: bad input (a dataset, an episode, a file),
    configuration, an output folder in use, a backend that refused or stopped. The CLI prints its
    message as one line (exit code 2; a stopped backend: 3); any other exception is a bug and shows
    its traceback. Subclasses keep the builtin base they had (ValueError, RuntimeError...)."""


class MissingInput(TreadError, FileNotFoundError):
    """A file or folder that a command needs is not there (the message says which, and how to make it)."""


class DatasetError(TreadError, ValueError):
    """A dataset-level problem (missing folder or file, not v3.0, unknown camera); one line."""


class OutputFolderError(TreadError, ValueError):
    """A folder a command would replace but did not write: one holding other files, the working folder or one
    that contains it (tread_local.atomic.check_replaceable); one line naming it."""


class ConfigError(TreadError, ValueError):
    """A run, card or training config that does not validate; one line per problem, naming the file and the field."""


def field_name(loc: Sequence[int | str]) -> str:
    """A pydantic error location as a dotted field name (list positions included): "a.0.b"."""
    return ".".join(map(str, loc))


def field_problem(error: ErrorDetails, empty: str = "") -> str:
    """One problem as "field '<dotted.path>': <message>"; `empty` names the field when the problem is
    the whole value (an empty location)."""
    return f"field '{field_name(error['loc']) or empty}': {error['msg']}"


def first_problem(error: ValidationError, where: str, empty: str = "") -> str:
    """The first problem of a validation error, after `where` (a file, a line, a setting)."""
    return f"{where}: {field_problem(error.errors()[0], empty)}"


def validation_lines(error: ValidationError, where: str, prefix: Sequence[str] = ()) -> list[str]:
    """A pydantic error as one line per problem: "<where>: field '<dotted.path>': <message>"."""
    return [f"{where}: field '{field_name((*prefix, *err['loc']))}': {err['msg']}" for err in error.errors()]
