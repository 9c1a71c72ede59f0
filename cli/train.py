"""`gaussianad-train`: train GaussianAD on webdataset shards (one process, or one rank of torchrun).

    gaussianad-train --shards 'S/train-{000000..000123}.tar' --config tiny --steps 2000 --out RUN \\
        train.batch_size=2 train.lr=1e-4 model.num_gaussians=8192 loss.occ_weight=2

    gaussianad-train --manifest S --config RUN/config.json --out RUN2     # repeat a run from its record
    gaussianad-train --manifest S --resume RUN                             # continue it, as it was configured
    gaussianad-train --config my-run.yaml --print-config                   # the resolved configuration

    torchrun --nproc_per_node 8 -m cli.train --manifest S/manifest.json --split train --config paper ...

``--config`` is a preset or a JSON / YAML file with ``model``, ``loss`` and ``train`` sections
(:mod:`model.train.run_config`). Overrides are ``group.key=value`` words after the options, applied on
top: ``train.*`` (model.train.train_config.TrainConfig), ``model.*`` and ``loss.*`` (model.config). An
unknown key is an error that lists the valid ones.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, List, Optional

import typer

from cli.app import new_app
from cli.errors import handle_errors
from cli.locations import require_path
from cli.overrides import key_values
from model.config import preset_names
from model.train.run_config import CONFIG_SUFFIXES, RunConfig, resolve_run_config

if TYPE_CHECKING:
    from model.data.loader import DataSource

app = new_app(__doc__.split("\n")[0])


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
    overrides: Optional[List[str]] = typer.Argument(None, help="group.key=value (train.*, model.*, loss.*), on top "
                                                    "of --config"),
    shards: Optional[str] = typer.Option(None, help="shard URLs or a brace pattern, e.g. 'S/train-{000000..000123}.tar'"),
    manifest: Optional[str] = typer.Option(None, help="a shard manifest.json or its folder, a path or a URL "
                                           "(http(s)://, s3://, gs://, ...) instead of --shards"),
    split: Optional[str] = typer.Option(None, help="with --manifest: the split to train on (default: the version's "
                                        "training split, train or mini_train, or the dataroot's splits.json)"),
    allow_eval_split: bool = typer.Option(False, "--allow-eval-split", help="allow training on the evaluation split "
                                          "(val, mini_val) or on a split sharing a scene with it"),
    config: Optional[str] = typer.Option(None, help=f"a preset ({', '.join(preset_names())}) or a config file "
                                         f"({', '.join(CONFIG_SUFFIXES)}) with model, loss and train sections, "
                                         "e.g. a run's RUN/config.json (default: tiny; with --resume, the run's "
                                         "RUN/config.json)"),
    steps: Optional[int] = typer.Option(None, help="optimizer steps (same as train.steps=N)"),
    out: Optional[Path] = typer.Option(None, help="run folder: metrics.jsonl, checkpoints/, tensorboard/, "
                                       "config.json (default with --resume: that run's folder)"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="continue the run in this folder from its latest "
                                          "checkpoint, configured as it recorded (RUN/config.json), on the shards it "
                                          "recorded unless --shards or --manifest names others"),
    resume_from: Optional[Path] = typer.Option(None, help="continue from this checkpoint, configured by --config "
                                               "and the overrides"),
    print_config: bool = typer.Option(False, "--print-config", help="print the resolved configuration as JSON "
                                      "(a --config file) and exit without training"),
    progress: bool = typer.Option(True, help="show the progress bar"),
) -> None:
    """Train for a step budget; write RUN/metrics.jsonl, RUN/checkpoints/, RUN/config.json and TensorBoard events."""
    hint = "--config" if config is not None else None
    if resume is not None:
        out = _resumed_run_folder(resume, out, resume_from)
        if config is None:
            config, hint = str(resume / "config.json"), "--resume"
    model_over, train_over = split_overrides(list(overrides or []))
    if steps is not None:
        train_over["train.steps"] = str(steps)
    try:
        run_config = resolve_run_config(config, model_over, train_over)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=hint) from None
    if print_config:
        typer.echo(json.dumps(run_config.to_dict(), indent=1))
        return
    if out is None:
        raise typer.BadParameter("name the run folder (--out RUN), or continue one with --resume RUN",
                                 param_hint="--out")
    if shards is not None and manifest is not None or (shards is None and manifest is None and resume is None):
        raise typer.BadParameter("give exactly one of --shards and --manifest (with --resume RUN: the shards RUN "
                                 "recorded, when neither is given)")
    require_path(manifest, "--manifest")
    require_path(resume_from, "--resume-from")
    _train(run_config, model_over, shards, manifest, split, allow_eval_split, out, resume, resume_from, progress)


def _resumed_run_folder(resume: Path, out: Optional[Path], resume_from: Optional[Path]) -> Path:
    """``--resume RUN``: the run folder it continues in (RUN; ``--out`` may only repeat it)."""
    if resume_from is not None:
        raise typer.BadParameter("give --resume RUN or --resume-from CKPT, not both", param_hint="--resume")
    if not resume.is_dir():
        raise typer.BadParameter(f"run folder {resume} does not exist", param_hint="--resume")
    if out is not None and out.resolve() != resume.resolve():
        raise typer.BadParameter(f"--resume {resume} continues in {resume}, not in --out {out}; to continue into "
                                 f"another folder, use --resume-from {resume / 'checkpoints' / 'last.pt'} --out {out}",
                                 param_hint="--out")
    return resume


def _train(run_config: RunConfig, model_over: dict[str, str], shards: Optional[str], manifest: Optional[str],
           split: Optional[str], allow_eval_split: bool, out: Path, resume: Optional[Path], resume_from: Optional[Path],
           progress: bool) -> None:
    """Resolve the shards, the split and the checkpoint, train, and print the summary (rank 0)."""
    from model.data.loader import resolve_data_source
    from model.label_grid import follow_label_grid
    from model.train.distributed import shutdown
    from model.train.loop import ResumeMismatch, TrainRun, resolve_resume, train

    try:
        with handle_errors():
            if manifest is not None:
                split = _training_split(manifest, split, allow_eval_split)
            data = (resolve_data_source(shards, manifest, split) if shards is not None or manifest is not None
                    else _recorded_data(resume))
            ckpt = resume_from if resume_from is not None else resolve_resume(out, "auto" if resume else None)
            try:
                # the shards' label grid, unless the configuration sets one
                model_cfg = follow_label_grid(run_config.model, data.grid, model_over)
                run = TrainRun(out=out, model=model_cfg, train=run_config.train, data=data, resume=ckpt,
                               progress=progress)
            except ValueError as exc:
                raise typer.BadParameter(str(exc)) from None
            try:
                summary = train(run)
            except ResumeMismatch as exc:
                raise typer.BadParameter(str(exc), param_hint="--resume") from None
    finally:
        shutdown()
    if summary.world_size == 1 or __import__("os").environ.get("RANK", "0") == "0":
        typer.echo(f"trained steps {summary.first_step}..{summary.steps} in {summary.seconds:.1f} s "
                   f"({summary.samples_per_s:.2f} samples/s, {summary.nonfinite_skips} non-finite steps skipped); "
                   f"last loss {summary.last_loss:.4f}; checkpoint {summary.checkpoint}")


def _recorded_data(run: Path) -> DataSource:
    """The shards ``run`` trained on, as its ``config.json`` records them (``--resume RUN`` alone)."""
    from datatools.errors import DataError
    from model.data.loader import DataSource

    record = run / "config.json"
    try:
        return DataSource.from_dict(json.loads(record.read_text())["data"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"the run's record names no shards to resume on ({exc}); give --shards or --manifest",
                        record, kind="missing_manifest") from None


def _training_split(manifest: str, split: Optional[str], allow_eval_split: bool) -> str:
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
