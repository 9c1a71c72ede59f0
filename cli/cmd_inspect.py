"""`gaussianad-data inspect S`: print the shards, samples, bytes and supervision counts of a shard folder."""

from __future__ import annotations

import typer

from cli.errors import handle_errors
from cli.locations import LOCATION_HELP, require_path


def inspect(folder: str = typer.Argument(..., help=f"Shard folder (or its manifest.json), {LOCATION_HELP}.")) -> None:
    """Print one row per shard and the samples per supervision flag, from the manifest."""
    from shards.inspect import inspect_shards

    require_path(folder, "shard folder")
    with handle_errors():
        table = inspect_shards(folder)
    typer.echo(table.describe())
