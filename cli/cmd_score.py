"""`gaussianad-data score`: label quality of a label store against an analytic truth folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from cli.errors import handle_errors


def score(
    labels: Path = typer.Option(..., exists=True, file_okay=False, help="Label store written by build-occ"),
    truth: Path = typer.Option(..., exists=True, file_okay=False,
                               help="Truth folder <truth>/<scene>/<sample_token>.npz (the synthetic world's DIR/truth)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the scores as JSON here"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar over keyframes"),
) -> None:
    """Score labels against truth: precision, recall, IoU, mIoU and per-class IoU."""
    from labels.score_store import score_store

    with handle_errors():
        result = score_store(labels, truth, progress=progress)
    typer.echo(result.table())
    if json_out is not None:
        json_out.write_text(json.dumps({"samples": result.samples, **result.score.to_dict()}, indent=2) + "\n")
