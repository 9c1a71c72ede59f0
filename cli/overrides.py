"""``key=value`` settings from the command line, for the configs' dotted overrides
(:func:`datatools.config_io.apply_overrides` parses and checks the values)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Optional

import typer

__all__ = ["key_values"]


def key_values(words: Iterable[str], param_hint: Optional[str] = None) -> dict[str, str]:
    """``["a.b=1", "c=x,y"]`` -> ``{"a.b": "1", "c": "x,y"}`` (a later key replaces an earlier one).

    Raises:
        typer.BadParameter: a word without ``=`` or with an empty key (a usage error, exit 2).
    """
    out: dict[str, str] = {}
    for word in words:
        key, sep, value = word.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"{word!r} is not key=value", param_hint=param_hint)
        out[key.strip()] = value
    return out
