"""Command-line values that name a local path or a URL (see :mod:`shards.remote`)."""

from __future__ import annotations

from pathlib import Path
from typing import Union

import typer

from shards.remote import is_url

__all__ = ["LOCATION_HELP", "require_path"]

LOCATION_HELP = "a path or a URL: http(s)://, or s3://, gs://, ... with the remote extra"


def require_path(value: Union[str, Path, None], option: str) -> None:
    """A local path named on the command line that does not exist is a usage error (exit 2), like
    click's ``exists=True``; None and URLs (checked when they are read) pass.

    Raises:
        typer.BadParameter: ``value`` is a local path that does not exist.
    """
    if value is not None and not is_url(str(value)) and not Path(value).exists():
        raise typer.BadParameter(f"{value} does not exist", param_hint=option)
