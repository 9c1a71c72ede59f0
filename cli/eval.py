"""`gaussianad-eval`: evaluate a checkpoint on shards; write a metrics JSON and print a table.

Beside the model it scores input-free baselines fitted on the manifest's ``train`` split (per-voxel
occupancy prior, Copy & Paste oracle, per-command mean plan, constant velocity), under ``baselines``,
and (unless ``--no-ablation``) the camera ablation: the same checkpoint with each sample's images
swapped for another scene's and with blank images, under ``ablations`` with the camera gain.

    gaussianad-eval --checkpoint RUN/checkpoints/step-00002000.pt --manifest S/manifest.json --split val \\
        --out RUN/eval.json [--dataroot D] [--render 4]
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from cli.app import new_app
from cli.errors import handle_errors
from cli.locations import require_path

app = new_app(__doc__.split("\n")[0])


class Device(str, Enum):
    """``--device``: where the model runs (``auto``: CUDA when there is one)."""

    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


@app.command()
def eval_command(
    checkpoint: Path = typer.Option(..., help="a training checkpoint"),
    shards: Optional[str] = typer.Option(None, help="shard URLs or a brace pattern"),
    manifest: Optional[str] = typer.Option(None, help="a shard manifest.json or its folder, a path or a URL "
                                           "(http(s)://, s3://, gs://, ...) instead of --shards"),
    split: Optional[str] = typer.Option(None, help="with --manifest: the split to evaluate (default: the version's "
                                        "evaluation split, val or mini_val, when the manifest holds it; else every "
                                        "split)"),
    out: Path = typer.Option(..., help="metrics JSON to write"),
    dataroot: Optional[Path] = typer.Option(None, help="nuScenes-format dataroot: detection through the devkit's GT"),
    version: Optional[str] = typer.Option(None, help="dataroot version (default: the manifest's source version)"),
    device: Device = typer.Option(Device.auto, help="auto, cpu or cuda"),
    max_samples: Optional[int] = typer.Option(None, help="evaluate only the first N samples"),
    render: int = typer.Option(0, min=0, help="prediction-vs-truth pictures of the first N samples"),
    render_dir: Optional[Path] = typer.Option(None, help="folder for those pictures (default: eval_pictures "
                                              "beside --out)"),
    progress: bool = typer.Option(True, help="show a progress bar"),
    baseline_split: Optional[str] = typer.Option(None, help="the manifest split whose labels fit the input-free "
                                                 "baselines (default: the version's training split, train or "
                                                 "mini_train)"),
    baselines: bool = typer.Option(True, help="score the input-free baselines beside the model"),
    ablation: bool = typer.Option(True, help="camera ablation: score the same checkpoint with each sample's images "
                                  "swapped for another scene's and with blank images"),
) -> None:
    """Evaluate planning, occupancy, 4D forecasting, detection and map metrics."""
    from model.data.loader import resolve_data_source
    from model.eval.evaluate import EvalConfig, evaluate, format_table, training_split_source, write_report
    from shards.manifest import ShardManifest
    from shards.splits import evaluation_splits

    if (shards is None) == (manifest is None):
        raise typer.BadParameter("give exactly one of --shards and --manifest")
    require_path(manifest, "--manifest")
    if not checkpoint.is_file():
        raise typer.BadParameter(f"checkpoint {checkpoint} does not exist")
    if dataroot is not None and not dataroot.is_dir():
        raise typer.BadParameter(f"dataroot {dataroot} is not a folder")
    with handle_errors():
        chosen = evaluation_splits(ShardManifest.load(manifest) if manifest is not None else None, split,
                                   baseline_split)
        for note in chosen.notes:
            typer.echo(note, err=True)
        split, baseline_split = chosen.split, chosen.baseline
        data = resolve_data_source(shards, manifest, split)
        pictures = render_dir if render_dir is not None else out.parent / "eval_pictures"
        train_split = training_split_source(data, baseline_split)
        train_data = train_split if baselines else None
        if baselines and train_data is None:
            typer.echo(f"no {baseline_split!r} split in the shards' manifest{chosen.baseline_missing}: no baselines",
                       err=True)
        elif train_data is not None and split == baseline_split:
            typer.echo(f"evaluating the {split!r} split the baselines are fitted on: they see its labels", err=True)
        report = evaluate(EvalConfig(checkpoint, data, dataroot, version, device.value, max_samples, progress, render,
                                     pictures if render else None, train_data, ablation, train_split))
    write_report(report, out)
    typer.echo(format_table(report))
    typer.echo(f"metrics written to {out}" + (f"; pictures in {pictures}" if render else ""))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
