"""`gaussianad-data check`: what a dataroot holds and lacks, per label group, with what each absence
costs, its splits and an estimate of build-occ and shard on this machine; exit 1 when the default
path cannot run."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.errors import EXIT_DATA


def check(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes-format dataroot (holds <version>/, samples/, "
                                  "sweeps/, maps/)."),
    version: str = typer.Option(..., "--version", help="Table folder, e.g. v1.0-mini or v1.0-trainval."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="build-occ workers the estimate assumes "
                                          "(default: all cores, as build-occ)."),
    strict: bool = typer.Option(False, "--strict", help="Exit 1 when anything at all is missing, not only what "
                                "stops the default path."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars over scenes and keyframes."),
) -> None:
    """Report every missing part of a dataroot with its consequence, before any long job."""
    from datatools.check import check_dataroot
    from datatools.workers import default_workers

    report = check_dataroot(dataroot, version, workers=workers or default_workers(), progress=progress)
    typer.echo(report.describe())
    if not report.ok or (strict and not report.complete):
        raise typer.Exit(EXIT_DATA)
