"""Command-line values that name shards by a local path or a URL (see :mod:`shards.remote`)."""

from __future__ import annotations

from pathlib import Path

import typer

from shards.remote import is_url

__all__ = ["LOCATION_HELP", "existing_location"]

LOCATION_HELP = "a path or a URL: http(s)://, or s3://, gs://, ... with the remote extra"


def existing_location(value: str, name: str) -> str:
    """``value`` unchanged when it is a URL (checked when read) or an existing path.

    Raises:
        typer.BadParameter: a local path that does not exist (exit 2, as click's own check).
    """
    if not is_url(value) and not Path(value).exists():
        raise typer.BadParameter(f"{name} {value} does not exist")
    return value
