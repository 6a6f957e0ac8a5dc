"""argparse value types for the command line: a number parsed and range-checked, with one message
for what does not parse and one for what is out of range (argparse shows them as one line)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T", int, float)


def bounded(
    kind: Callable[[str], T], expected: str, ok: Callable[[T], bool], problem: str
) -> Callable[[str], T]:
    """An argparse ``type=``: ``kind(text)`` ("expected {expected}" if it does not parse), refused with
    ``problem`` (``{text}`` is the user's text) unless ``ok(value)``."""

    def parse(text: str) -> T:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(problem.format(text=text))
        return v

    return parse


def at_least(low: int) -> Callable[[str], int]:
    """A whole number >= ``low``."""
    return bounded(int, "a whole number", lambda v: v >= low, f"must be >= {low}, got {{text}}")
