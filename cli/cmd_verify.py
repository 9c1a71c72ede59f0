"""`gaussianad-data verify S`: re-read every shard; exit 1 naming the bad shard and sample."""

from __future__ import annotations

import typer

from cli.errors import EXIT_DATA, handle_errors
from cli.locations import LOCATION_HELP, existing_location


def verify(
    folder: str = typer.Argument(..., help=f"Shard folder (or its manifest.json), {LOCATION_HELP}."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes checking shards in parallel."),
    no_images: bool = typer.Option(False, "--no-images", help="Skip decoding the JPEG pixels (CRCs are still "
                                   "checked)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Check checksums, members, shapes and counts of every shard against the manifest and schema."""
    from shards.verify import verify_shards

    existing_location(folder, "shard folder")
    with handle_errors():
        report = verify_shards(folder, workers=workers, images=not no_images, progress=not quiet)
    typer.echo(report.describe(), err=not report.ok)
    if not report.ok:
        raise typer.Exit(EXIT_DATA)
