"""What the results' rich renderings share (their `__rich__` / `__rich_console__`, see rich's Console Protocol)."""

from __future__ import annotations

from rich.text import Text


def unwrapped(line: str) -> Text:
    """A line (console markup) shown as it is: paths and numbers not recoloured, never wrapped; printed with
    crop=False, never cut at the terminal's width either (as console.print(line, highlight=False, soft_wrap=True))."""
    text = Text.from_markup(line, overflow="ignore")
    text.no_wrap = True
    return text
