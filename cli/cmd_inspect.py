"""`gaussianad-data inspect S`: print the shards, samples, bytes and supervision counts of a shard folder."""

from __future__ import annotations

from pathlib import Path

import typer

from datatools.errors import DataError


def inspect(folder: Path = typer.Argument(..., exists=True, help="Shard folder (or its manifest.json).")) -> None:
    """Print one row per shard and the samples per supervision flag, from the manifest."""
    from shards.inspect import inspect_shards

    try:
        table = inspect_shards(folder)
    except DataError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(table.describe())
