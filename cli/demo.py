"""`make demo`: the whole path on the embedded synthetic world, in a few minutes on a laptop CPU.

    python -m cli.demo --out demo_out [--steps 12 --scenes 3 --samples 8]

1. a synthetic nuScenes-format dataroot (``datatools.synth``)      -> OUT/data
2. its labels: occupancy, masks, flow, futures, boxes, map (build-occ) -> OUT/labels
3. webdataset shards of the train and val splits with a manifest    -> OUT/shards
4. ``tiny`` trained on the train shards for ``--steps`` steps        -> OUT/run (metrics.jsonl, checkpoints, TensorBoard)
5. evaluation of the last checkpoint on the val shards, devkit detection included -> OUT/run/eval.json

Steps 1-3 are reused when OUT already holds them; the run folder is trained afresh. The numbers a
two-minute CPU run reaches are close to zero: the demo shows that every stage connects and what the
report looks like, not what the model can learn.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help=__doc__.split("\n")[0], context_settings={"help_option_names": ["-h", "--help"]})


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), help="folder for the dataroot, labels, shards and run"),
    steps: int = typer.Option(12, min=1, help="training steps of tiny (about 10 s each on a laptop core)"),
    scenes: int = typer.Option(3, min=2, help="synthetic scenes (the last one is the val split)"),
    samples: int = typer.Option(8, min=2, help="keyframes per scene"),
    workers: int = typer.Option(2, min=1, help="processes for label building and data loading"),
) -> None:
    """Generate, label, shard, train, evaluate, print the metric table."""
    from datatools.errors import DataError
    from datatools.synth import SynthConfig, generate
    from labels.build import build_occ
    from labels.config import OccConfig
    from model.config import build_config
    from model.evaluate import EvalConfig, evaluate, format_table, write_report
    from model.loader import resolve_data_source
    from model.train import TrainRun, train
    from model.train_config import build_train_config
    from shards.build import ShardConfig, write_shards
    from shards.plan import ShardLimits

    t0 = time.perf_counter()
    data, labels, shards, run = out / "data", out / "labels", out / "shards", out / "run"
    synth = SynthConfig(scenes=scenes, samples=samples, val_scenes=1)
    try:
        if not (data / synth.version / "scene.json").is_file():
            typer.echo(f"[1/5] synthetic dataroot -> {data}")
            generate(synth, data, overwrite=True)
        if not (labels / "manifest.json").is_file():
            typer.echo(f"[2/5] labels -> {labels}")
            build_occ(OccConfig(), data, synth.version, labels, workers=workers)
        for split in ("train", "val"):
            if not any(shards.glob(f"{split}-*.tar")):
                typer.echo(f"[3/5] {split} shards -> {shards}")
                write_shards(ShardConfig(data, synth.version, labels, shards, split=split,
                                         limits=ShardLimits(maxcount=2 * samples), fsync=False))
        typer.echo(f"[4/5] training tiny for {steps} steps -> {run}")
        shutil.rmtree(run, ignore_errors=True)
        summary = train(TrainRun(
            out=run, model=build_config("tiny"),
            train=build_train_config({"steps": steps, "batch_size": 1, "lr": 1e-3, "warmup_steps": max(steps // 10, 1),
                                      "log_every": 5, "checkpoint_every": steps, "num_workers": min(workers, 2)}),
            data=resolve_data_source(manifest=str(shards / "manifest.json"), split="train")))
        typer.echo(f"      loss {summary.last_loss:.3f} after {summary.steps} steps ({summary.seconds:.0f} s)")
        typer.echo("[5/5] evaluating on the val shards")
        report = evaluate(EvalConfig(summary.checkpoint, resolve_data_source(manifest=str(shards / "manifest.json"),
                                                                              split="val"), dataroot=data))
    except DataError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    write_report(report, run / "eval.json")
    typer.echo(format_table(report))
    typer.echo(f"metrics: {run / 'eval.json'}   training log: {run / 'metrics.jsonl'}   "
               f"({time.perf_counter() - t0:.0f} s in all)")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
