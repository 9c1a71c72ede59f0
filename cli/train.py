"""`gaussianad-train`: train GaussianAD on webdataset shards (one process, or one rank of torchrun).

    gaussianad-train --shards 'S/train-{000000..000123}.tar' --config tiny --steps 2000 --out RUN \\
        train.batch_size=2 train.lr=1e-4 model.num_gaussians=8192 loss.occ_weight=2

    torchrun --nproc_per_node 8 -m cli.train --manifest S/manifest.json --split train --config paper ...

Overrides are ``group.key=value`` words after the options: ``train.*`` (model.train.train_config.TrainConfig),
``model.*`` and ``loss.*`` (model.config). An unknown key is an error that lists the valid ones.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from cli.errors import handle_errors
from cli.overrides import key_values
from model.config import preset_names

app = typer.Typer(add_completion=False, help=__doc__.split("\n")[0], context_settings={"help_option_names": ["-h", "--help"]})


Preset = Enum("Preset", {name: name for name in preset_names()}, type=str)
"""``--config``: the presets of :func:`model.config.preset_names` (model.config does not import torch)."""


def split_overrides(words: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    """``["train.lr=1e-4", "model.num_gaussians=64"]`` -> (model/loss overrides, train overrides)."""
    model, train = {}, {}
    for key, value in key_values(words).items():
        group = key.split(".", 1)[0]
        if group == "train":
            train[key] = value
        elif group in ("model", "loss"):
            model[key] = value
        else:
            raise typer.BadParameter(f"override {key}={value!r}: keys start with train., model. or loss.")
    return model, train


@app.command()
def train_command(
    overrides: Optional[List[str]] = typer.Argument(None, help="group.key=value (train.*, model.*, loss.*)"),
    shards: Optional[str] = typer.Option(None, help="shard URLs or a brace pattern, e.g. 'S/train-{000000..000123}.tar'"),
    manifest: Optional[Path] = typer.Option(None, help="a shard manifest.json (or its folder) instead of --shards"),
    split: Optional[str] = typer.Option(None, help="with --manifest: the split to train on (default: the version's "
                                        "training split, train or mini_train, or the dataroot's splits.json)"),
    allow_eval_split: bool = typer.Option(False, "--allow-eval-split", help="allow training on the evaluation split "
                                          "(val, mini_val) or on a split sharing a scene with it"),
    config: Preset = typer.Option(Preset.tiny, help="model preset: tiny or paper"),
    steps: Optional[int] = typer.Option(None, help="optimizer steps (same as train.steps=N)"),
    out: Path = typer.Option(..., help="run folder: metrics.jsonl, checkpoints/, tensorboard/"),
    resume: bool = typer.Option(False, "--resume", help="continue from the latest checkpoint in --out"),
    resume_from: Optional[Path] = typer.Option(None, help="continue from this checkpoint"),
    progress: bool = typer.Option(True, help="show the progress bar"),
) -> None:
    """Train for a step budget; write RUN/metrics.jsonl, RUN/checkpoints/ and TensorBoard events."""
    from model.config import build_config
    from model.data.loader import resolve_data_source
    from model.label_grid import follow_label_grid
    from model.train.distributed import shutdown
    from model.train.loop import TrainRun, resolve_resume, train
    from model.train.train_config import build_train_config, preset_train_config

    if (shards is None) == (manifest is None):
        raise typer.BadParameter("give exactly one of --shards and --manifest")
    model_over, train_over = split_overrides(list(overrides or []))
    if steps is not None:
        train_over["train.steps"] = str(steps)
    try:
        model_cfg = build_config(config.value, model_over)
        train_cfg = build_train_config(train_over, base=preset_train_config(config.value))
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    try:
        with handle_errors():
            if manifest is not None:
                split = _training_split(manifest, split, allow_eval_split)
            data = resolve_data_source(shards, str(manifest) if manifest is not None else None, split)
            ckpt = resume_from if resume_from is not None else resolve_resume(out, "auto" if resume else None)
            try:
                model_cfg = follow_label_grid(model_cfg, data.grid, model_over)  # the shards' grid, unless set
                run = TrainRun(out=out, model=model_cfg, train=train_cfg, data=data, resume=ckpt, progress=progress)
            except ValueError as exc:
                raise typer.BadParameter(str(exc)) from None
            summary = train(run)
    finally:
        shutdown()
    if summary.world_size == 1 or __import__("os").environ.get("RANK", "0") == "0":
        typer.echo(f"trained steps {summary.first_step}..{summary.steps} in {summary.seconds:.1f} s "
                   f"({summary.samples_per_s:.2f} samples/s, {summary.nonfinite_skips} non-finite steps skipped); "
                   f"last loss {summary.last_loss:.4f}; checkpoint {summary.checkpoint}")


def _training_split(manifest: Path, split: Optional[str], allow_eval_split: bool) -> str:
    """The split of the manifest to train on (:func:`shards.splits.training_split`); training on the
    evaluation split without ``--allow-eval-split`` is a usage error."""
    from shards.manifest import ShardManifest
    from shards.splits import EvalSplitError, training_split

    try:
        return training_split(ShardManifest.load(manifest), split, allow_eval_split, where=str(manifest))
    except EvalSplitError as exc:
        raise typer.BadParameter(str(exc), param_hint="--split") from None


def main() -> None:
    app()


if __name__ == "__main__":
    main()
