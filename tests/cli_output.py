"""Reading what the console apps print in tests."""

from __future__ import annotations

import re

_FRAME = re.compile(r"[\s│╭╮╰╯─]")


def unboxed(text: str) -> str:
    """``text`` without click's error-box frame and without any whitespace: the box wraps and folds
    long lines anywhere, so compare against needles with their spaces removed too."""
    return _FRAME.sub("", text)
