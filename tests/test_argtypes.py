"""The command line's number types: parse, range, and the one-line messages argparse shows."""

from __future__ import annotations

import argparse
import math
import re

import pytest

from redpar_hil.argtypes import at_least, bounded

UNIT_INTERVAL = bounded(float, "a fraction", lambda v: 0 < v <= 1, "must be in (0, 1], got {text}")


def test_a_value_in_range_is_returned_as_its_kind() -> None:
    assert UNIT_INTERVAL("0.95") == 0.95
    assert at_least(1)("3") == 3 and isinstance(at_least(1)("3"), int)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("lots", "expected a fraction, got 'lots'"),
        ("0", "must be in (0, 1], got 0"),
        ("1.5", "must be in (0, 1], got 1.5"),
        ("nan", "must be in (0, 1], got nan"),  # NaN fails every comparison: refused, not passed on
    ],
)
def test_bad_text_is_one_line_naming_what_was_wrong(text: str, message: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as err:
        UNIT_INTERVAL(text)
    assert str(err.value) == message


def test_at_least_names_its_bound() -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape("must be >= 1, got 0")):
        at_least(1)("0")
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape("expected a whole number, got '2.5'")):
        at_least(0)("2.5")
    assert math.isfinite(at_least(0)("0"))
