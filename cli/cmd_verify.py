"""`gaussianad-data verify S`: re-read every shard; exit 1 naming the bad shard and sample."""

from __future__ import annotations

from typing import Optional

import typer

from cli.errors import EXIT_DATA, handle_errors
from cli.locations import LOCATION_HELP, require_path


def verify(
    folder: str = typer.Argument(..., help=f"Shard folder (or its manifest.json), {LOCATION_HELP}."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Processes checking shards in parallel "
                                          "(default: all cores)."),
    images: bool = typer.Option(True, "--images/--no-images", help="Decode the JPEG pixels too (without: the CRCs "
                                "are still checked)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", " /--quiet", help="Progress bar (--quiet: "
                                  "--no-progress)."),
) -> None:
    """Check checksums, members, shapes and counts of every shard against the manifest and schema."""
    from datatools.workers import default_workers
    from shards.verify import verify_shards

    require_path(folder, "shard folder")
    with handle_errors():
        report = verify_shards(folder, workers=workers or default_workers(), images=images, progress=progress)
    typer.echo(report.describe(), err=not report.ok)
    if not report.ok:
        raise typer.Exit(EXIT_DATA)
