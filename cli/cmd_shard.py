"""`gaussianad-data shard`: pack a dataroot and its label store into webdataset shards with a manifest."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import typer

from cli.errors import handle_errors

_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_size(text: str) -> int:
    """``1GB`` / ``500MB`` / ``1.5GiB`` / ``1000000`` -> bytes (decimal units, binary with ``i``)."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([a-zA-Z]*)\s*", text)
    if m is None or m.group(2).lower() not in _UNITS:
        raise typer.BadParameter(f"expected a size such as 1GB, 500MB or 2GiB, got {text!r}")
    size = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if size <= 0:
        raise typer.BadParameter(f"size must be positive, got {text!r}")
    return size


def shard(
    dataroot: Path = typer.Option(..., "--dataroot", exists=True, file_okay=False, help="nuScenes-format dataroot."),
    version: str = typer.Option(..., "--version", help="Table folder, e.g. v1.0-trainval or v1.0-synth."),
    labels: Path = typer.Option(..., "--labels", exists=True, file_okay=False,
                                help="Label store written by build-occ (its manifest.json gives grid and flags)."),
    out: str = typer.Option(..., "--out", help="Shard folder S: S/<split>-NNNNNN.tar, S/manifest.json, .parquet; "
                            "or a URL that fsspec can write (s3://bucket/S, file:///S, ...)."),
    split: Optional[str] = typer.Option(None, "--split", help="Devkit split (train, val, mini_train, ...) or a key "
                                        "of the dataroot's <version>/splits.json; default every scene ('all')."),
    maxsize: str = typer.Option("1GB", "--maxsize", help="Close a shard before it would exceed this size."),
    maxcount: int = typer.Option(100_000, "--maxcount", min=1, help="Close a shard before it would exceed this "
                                 "many samples (a scene is never split)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Processes writing shards in parallel "
                                          "(default: all cores)."),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad input instead of skipping it."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace shards of another origin in --out."),
    progress: bool = typer.Option(True, "--progress/--no-progress", " /--quiet", help="Progress bars (--quiet: "
                                  "--no-progress)."),
) -> None:
    """Write one split as deterministic webdataset shards (resumes a killed run), then its manifest."""
    from datatools.workers import default_workers
    from shards.build import ShardConfig, write_shards
    from shards.plan import ShardLimits
    from shards.remote import is_url

    try:
        size = parse_size(maxsize)
    except typer.BadParameter as exc:
        raise typer.BadParameter(exc.message, param_hint="--maxsize") from None
    config = ShardConfig(dataroot, version, labels, out if is_url(out) else Path(out), split, ShardLimits(size, maxcount),
                         workers or default_workers(), strict, overwrite, progress=progress)
    with handle_errors():
        summary = write_shards(config)
    typer.echo(summary.describe())
