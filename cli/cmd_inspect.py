"""`gaussianad-data inspect S`: print the shards, samples, bytes and supervision counts of a shard folder."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import handle_errors


def inspect(folder: Path = typer.Argument(..., exists=True, help="Shard folder (or its manifest.json).")) -> None:
    """Print one row per shard and the samples per supervision flag, from the manifest."""
    from shards.inspect import inspect_shards

    with handle_errors():
        table = inspect_shards(folder)
    typer.echo(table.describe())
