"""The training loop: a plain, readable loop over a step budget (no hook framework).

One optimizer step::

    lr = base_lr x schedule(step)                       (pure function of the step)
    for each of `accumulate` micro-batches:
        batch = next(stream).to(device, non_blocking=True)
        out = model(batch, temporal state)             (autocast bf16 / fp16 on CUDA)
        losses = compute_losses(out, batch)            (each term only on the samples with its labels)
        loss = total + 0 x every parameter             (every rank reduces every gradient, see distributed.py)
        backward (DDP synchronises on the last micro-batch only)
    skip the step if any rank saw a non-finite loss or the gradient norm is not finite
    clip, AdamW step, log (JSONL, TensorBoard, progress bar), checkpoint every K steps

Everything random is seeded, and a checkpoint holds everything the next step depends on (model,
optimizer, scaler, step, data position, RNG states, temporal state), so a resumed run with the
``exact`` data replay reproduces the losses of an uninterrupted one.

Outputs in the run folder ``RUN/``: ``metrics.jsonl`` (one JSON object per logged step),
``checkpoints/step-XXXXXXXX.pt`` (and ``checkpoints/last.pt``, the latest), ``tensorboard/`` event files, ``config.json`` (the full config),
``ranks/rank-<r>.json`` (each rank's final step count and parameter checksum: DDP ranks agree).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from datatools.config_io import changed_keys
from datatools.errors import DataError
from model.config import GaussianADConfig, config_from_dict, config_to_dict
from model.data.batch import Batch
from model.data.loader import DataSource, StreamConfig, build_loader
from model.losses.class_weights import (
    occupancy_label_counts,
    wants_label_class_weights,
    with_class_weights_from_counts,
)
from model.losses.total import LOSS_TERMS as _TERM_TABLE
from model.nn.gaussianad import LossOutput, build_model, compute_losses
from model.nn.occupancy import NUM_OCC_CHANNELS
from model.nn.output import ModelOutput
from model.nn.spconv_compat import describe_backend
from model.nn.temporal import TemporalFrame, TemporalState
from model.nn.weights import random_frozen_backbone
from model.train.checkpoint import (
    Checkpoint,
    capture_rng,
    latest_checkpoint,
    link_last,
    load_checkpoint,
    prune_checkpoints,
    restore_rng,
    save_checkpoint,
    step_checkpoint_path,
)
from model.train.distributed import (
    DistContext,
    all_reduce_sum,
    any_rank,
    barrier,
    init_distributed,
    touch_all_parameters,
    wrap_ddp,
)
from model.train.schedule import CosineSchedule, bounded_warmup
from model.train.train_config import TrainConfig, train_config_from_dict

__all__ = ["TrainRun", "TrainSummary", "TrainingDiverged", "ResumeMismatch", "train", "build_optimizer",
           "resolve_resume", "stream_config", "parameter_checksum", "LOSS_TERMS", "RESUMABLE_CHANGES"]

LOSS_TERMS: tuple[str, ...] = tuple(t.name for t in _TERM_TABLE)
"""The names of :data:`model.losses.total.LOSS_TERMS`, in its order (the log's ``loss/<term>`` keys)."""

RESUMABLE_CHANGES: frozenset[str] = frozenset({
    "log_every", "checkpoint_every", "keep_checkpoints", "num_workers", "tensorboard", "device",
    "pin_memory", "max_nonfinite"})
"""Train-config fields a resumed run may change (everything else must equal the checkpoint's). Not
``steps``: the learning rate is a cosine over ``steps`` (:mod:`model.train.schedule`), so another
budget would stretch or cut the schedule the run has followed so far."""

_BAR_TERMS = ("occupancy", "detection_cls", "planning")


class TrainingDiverged(RuntimeError):
    """More steps than ``train.max_nonfinite`` had a non-finite loss or gradient."""


class ResumeMismatch(ValueError):
    """A resumed run's configuration differs from its checkpoint's where it may not
    (:data:`RESUMABLE_CHANGES`); the message names the checkpoint and every field that changed."""


@dataclass(frozen=True)
class TrainRun:
    """One training run.

    Attributes:
        out: run folder (created).
        model: model and loss configuration.
        train: loop configuration.
        data: the shards.
        resume: a checkpoint to continue from (its configs must match, see RESUMABLE_CHANGES).
        progress: show the progress bar (rank 0 only).
    """

    out: Path
    model: GaussianADConfig
    train: TrainConfig
    data: DataSource
    resume: Optional[Path] = None
    progress: bool = True

    def __post_init__(self) -> None:
        """Refuse runs whose configuration would silently not train what it says.

        Raises:
            ValueError: temporal history that can never arrive (``history_frames > 0`` with the
                shuffled random stream, where every sample starts a scene), or a frozen randomly
                initialised backbone (:func:`model.nn.weights.random_frozen_backbone`), or shards whose
                label grid (from their manifest) is not the model's ``label_grid``.
        """
        problems = []
        frames = self.model.model.temporal.history_frames
        if frames > 0 and not self.train.scene_sequential:
            problems.append(f"model.temporal.history_frames={frames} needs the previous keyframes, but "
                            "train.scene_sequential=false streams shuffled samples, so every sample starts a "
                            "scene and the temporal encoder never sees a history; keep train.scene_sequential="
                            "true (the default) or set model.temporal.history_frames=0")
        frozen = random_frozen_backbone(self.model.model.backbone)
        if frozen is not None:
            problems.append(frozen)
        label_grid = self.model.model.label_grid
        if self.data.grid is not None and self.data.grid != label_grid:
            # The same shape is not the same grid: labels of another range would train silently.
            problems.append(f"the shards' label grid ({self.data.grid.range_min} .. {self.data.grid.range_max} m, "
                            f"voxel {self.data.grid.voxel_size}) differs from the model's model.label_grid "
                            f"({label_grid.range_min} .. {label_grid.range_max} m, voxel {label_grid.voxel_size}); "
                            "set model.label_grid.* and model.grid.* to the shards' range, or rebuild the labels")
        if problems:
            raise ValueError("cannot train this configuration: " + "; ".join(problems))


@dataclass(frozen=True)
class TrainSummary:
    """What a run did (returned on every rank; the files are written by rank 0).

    Attributes:
        steps: optimizer steps completed (the budget). first_step: where this process started.
        last_loss: mean total loss of the last logged window.
        nonfinite_skips: steps skipped for a non-finite loss or gradient, over the whole run.
        seconds: wall time of this process's loop; samples_per_s: over all ranks.
        checkpoint: the last checkpoint written.
        world_size: ranks.
    """

    steps: int
    first_step: int
    last_loss: float
    nonfinite_skips: int
    seconds: float
    samples_per_s: float
    checkpoint: Optional[Path]
    world_size: int


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with two parameter groups: the image backbone at ``lr x backbone_lr_mult``, the rest at ``lr``.

    Each group records its ``base_lr``; the loop sets ``lr = base_lr x schedule(step)``.
    """
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.split(".", 1)[0] == "backbone" else rest).append(p)
    groups = [{"params": rest, "base_lr": cfg.lr, "name": "model"},
              {"params": backbone, "base_lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"}]
    groups = [g for g in groups if g["params"]]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay)


def stream_config(run: TrainRun, rank: int, world_size: int, step: int, micro_batches: int,
                  cuda: bool = False) -> StreamConfig:
    """The data stream a rank of ``run`` reads from optimizer step ``step`` (``micro_batches`` consumed)."""
    cfg = run.train
    return StreamConfig(
        urls=run.data.urls, batch_size=cfg.batch_size, num_workers=cfg.num_workers,
        image_size=tuple(run.model.model.image_size), grid=run.data.grid or run.model.model.label_grid,
        shuffle_buffer=cfg.shuffle_buffer, scene_sequential=cfg.scene_sequential, augment=cfg.augment,
        aug_scale=cfg.aug_scale, aug_flip=cfg.aug_flip, seed=cfg.seed,
        reseed=step if cfg.resume_data == "reseed" else 0,
        skip_batches=micro_batches if cfg.resume_data == "exact" else 0,
        rank=rank, world_size=world_size, pin_memory=cfg.pin_memory and cuda)


def _schedule(cfg: TrainConfig) -> CosineSchedule:
    return CosineSchedule(cfg.steps, bounded_warmup(cfg.steps, cfg.warmup_steps, cfg.warmup_max_fraction),
                          cfg.warmup_start, cfg.min_lr_ratio)


def _autocast(ctx: DistContext, cfg: TrainConfig):
    if ctx.device.type != "cuda" or cfg.amp == "off":
        return contextlib.nullcontext()
    return torch.autocast("cuda", dtype=torch.bfloat16 if cfg.amp == "bf16" else torch.float16)


def _state_tensors(state: Optional[TemporalState]) -> list[dict[str, torch.Tensor]]:
    if state is None:
        return []
    return [{"means": f.means.cpu(), "features": f.features.cpu(), "valid": f.valid.cpu()} for f in state.frames]


def _state_from(frames: list, device: torch.device) -> Optional[TemporalState]:
    if not frames:
        return None
    return TemporalState(tuple(TemporalFrame(f["means"].to(device), f["features"].to(device), f["valid"].to(device))
                               for f in frames))


def _class_weighted(run: TrainRun, ck: Optional[Checkpoint], ctx: DistContext) -> GaussianADConfig:
    """The run's model config with the occupancy class weights it trains with (:mod:`model.losses.class_weights`):
    a resumed run takes the checkpoint's; otherwise every rank counts its share of the shards and
    the counts are summed over ranks, so all ranks get the same weights."""
    cfg = run.model
    if not wants_label_class_weights(cfg):
        return cfg
    saved = config_from_dict(ck.config["model"]) if ck is not None and "model" in ck.config else None
    if saved is not None and saved.loss.occ_class_weights:
        return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss,
                                                                 occ_class_weights=saved.loss.occ_class_weights))
    mine = run.data.urls[ctx.rank::ctx.world_size]
    local = occupancy_label_counts(mine, cfg.loss.use_camera_mask) if mine else (0,) * NUM_OCC_CHANNELS
    counts = all_reduce_sum(torch.tensor(local, dtype=torch.float64, device=ctx.device)).cpu()
    return with_class_weights_from_counts(cfg, [int(c) for c in counts.tolist()], run.data.description)


def _init_from_training_labels(model, run: TrainRun) -> int:
    """``model.init_from_labels``: the initial Gaussians start on the per-voxel prior of the run's
    training shards and the planner on their mean trajectory (every rank computes the same ones;
    without occupancy or planning labels that part keeps the default start). Returns the Gaussians
    placed."""
    from model.eval.metrics.baselines import fit_training_priors
    from shards.reader import open_shards

    priors = fit_training_priors(open_shards(list(run.data.urls)))
    if priors.planning is not None:
        counts = priors.planning.counts.astype(np.float64)
        model.init_plan_from_mean((priors.planning.means * counts[:, None, None]).sum(0) / counts.sum())
    if priors.occupancy is None:
        return 0
    return model.init_anchors_from_prior(priors.occupancy.labels, run.model.model.label_grid)


def _check_resume(ck: Checkpoint, run: TrainRun) -> None:
    """Refuse a resume whose configuration is not the checkpoint's (:class:`ResumeMismatch`) or whose
    shards have another schema (``DataError``)."""
    saved_model = ck.config.get("model")
    changed = changed_keys(config_from_dict(saved_model), run.model) if saved_model is not None else []
    changed += [(key, old, new) for key, old, new in changed_keys(train_config_from_dict(ck.config["train"]),
                                                                 run.train, "train")
                if key.split(".", 1)[1] not in RESUMABLE_CHANGES]
    if changed:
        what = "; ".join(f"{key} is {new!r}, the checkpoint's {old!r}" for key, old, new in changed)
        schedule = (" (train.steps sets the learning-rate schedule, a cosine over the run: another value would "
                    "stretch or cut it)" if any(key == "train.steps" for key, _, _ in changed) else "")
        raise ResumeMismatch(f"cannot resume from {ck.path}: {what}{schedule}. Only train."
                             f"{', train.'.join(sorted(RESUMABLE_CHANGES))} may change on resume; resume with the "
                             "run's own configuration (--resume RUN reads RUN/config.json) or start a new run")
    if ck.schema_version != run.data.schema_version:
        raise DataError(f"checkpoint trained on shard schema {ck.schema_version}, these shards are "
                        f"{run.data.schema_version}", ck.path, kind="resume_mismatch")


def _truncate_log(path: Path, last_step: int) -> None:
    """Drop records past ``last_step`` (written after the checkpoint a run resumes from)."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= last_step]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    tmp.replace(path)


class _Window:
    """Sums over the steps between two log records, reduced over ranks when logged."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.loss_sum = 0.0
        self.steps = 0
        self.term_sums = np.zeros(len(LOSS_TERMS))
        self.term_samples = np.zeros(len(LOSS_TERMS))
        self.grad_norm = 0.0
        self.samples = 0
        self.start = time.perf_counter()

    def add_terms(self, losses: LossOutput) -> None:
        """A micro-batch's loss terms, each weighted by the samples it was computed on."""
        for name, term in losses.terms():
            value = float(term.value.detach())
            if term.samples and math.isfinite(value):
                k = LOSS_TERMS.index(name)
                self.term_sums[k] += value * term.samples
                self.term_samples[k] += term.samples

    def add_step(self, loss: float, samples: int, grad_norm: float) -> None:
        """An optimizer step's total loss and samples; the last finite gradient norm is kept."""
        self.loss_sum += loss
        self.steps += 1
        self.samples += samples
        self.grad_norm = grad_norm if math.isfinite(grad_norm) else self.grad_norm

    def reduced(self, device: torch.device) -> tuple[float, np.ndarray, np.ndarray, float]:
        """Summed over ranks: (mean total loss per step, per-term sample-weighted loss sums, per-term
        samples, samples)."""
        t = torch.tensor([self.loss_sum, float(self.steps), self.samples, *self.term_sums, *self.term_samples],
                         dtype=torch.float64, device=device)
        t = all_reduce_sum(t).cpu().numpy()
        k = len(LOSS_TERMS)
        ranks_steps = max(t[1], 1.0)
        return float(t[0] / ranks_steps), t[3:3 + k], t[3 + k:], float(t[2])


def train(run: TrainRun) -> TrainSummary:
    """Train for ``run.train.steps`` optimizer steps (this rank's share of a torchrun job, or alone).

    Raises:
        TrainingDiverged: too many non-finite steps.
        DataError: bad shards, or a checkpoint that does not match the run.
    """
    ctx = init_distributed(run.train.device)
    with _determinism(run.train.deterministic, ctx.device):
        return _train(run, ctx)


@contextlib.contextmanager
def _determinism(enabled: bool, device: torch.device):
    """Deterministic kernels (and one CPU thread) for the duration of a run; restored afterwards."""
    if not enabled:
        yield
        return
    threads, was = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    if device.type == "cpu":
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(was)
        torch.set_num_threads(threads)


@dataclass
class _Progress:
    """What one optimizer step hands the next, and a checkpoint saves: the step count, the
    micro-batches drawn from the stream, the steps skipped as non-finite, the temporal state."""

    step: int = 0
    micro_batches: int = 0
    skipped: int = 0
    temporal: Optional[TemporalState] = None


@dataclass(frozen=True)
class _Optimization:
    """The trained model and what updates it (``params``: its trainable parameters in model order,
    the set whose gradient norm is clipped)."""

    model: nn.Module
    optimizer: torch.optim.AdamW
    scaler: torch.amp.GradScaler
    schedule: CosineSchedule
    params: tuple[nn.Parameter, ...]

    @property
    def use_scaler(self) -> bool:
        return self.scaler.is_enabled()


@dataclass(frozen=True)
class _StepResult:
    """One optimizer step: its mean total loss over the micro-batches, the gradient norm before
    clipping (may be non-finite), and the last micro-batch with the model's output on it."""

    loss: float
    grad_norm: float
    batch: Batch
    output: ModelOutput


def _train(run: TrainRun, ctx: DistContext) -> TrainSummary:
    """:func:`train` on this rank: set up (class weights, model, optimizer, a resumed checkpoint,
    the data stream, the run log), then optimizer steps, logging and checkpointing on schedule."""
    cfg = run.train
    out = Path(run.out)
    ck = load_checkpoint(run.resume, map_location="cpu") if run.resume is not None else None
    run = dataclasses.replace(run, model=_class_weighted(run, ck, ctx))
    if ck is not None:
        _check_resume(ck, run)
    opt = _build_optimization(run, ctx)
    progress = _resume(ck, run, opt, ctx, out) if ck is not None else _Progress()
    first_step = progress.step

    ddp_model = wrap_ddp(opt.model, ctx, cfg.find_unused_parameters)
    ddp_model.train()
    batches: Iterator[Batch] = build_loader(stream_config(run, ctx.rank, ctx.world_size, progress.step,
                                                          progress.micro_batches, ctx.device.type == "cuda"))
    config_doc = {"model": config_to_dict(run.model), "train": cfg.to_dict(), "data": run.data.to_dict()}
    log = _RunLog(out, ctx, run, config_doc, progress.step)
    window = _Window()
    last_loss = float("nan")
    last_ckpt: Optional[Path] = None
    t0 = time.perf_counter()
    try:
        while progress.step < cfg.steps:
            result = _optimizer_step(run, ctx, opt, ddp_model, batches, progress, window)
            step = progress.step
            if step % cfg.log_every == 0 or step == cfg.steps:
                last_loss = log.write(window, step, opt.optimizer.param_groups[0]["lr"], progress.skipped,
                                      time.perf_counter() - t0)
                window.reset()
            if cfg.image_every and step % cfg.image_every == 0:
                log.picture(result.output, result.batch, run.model, step)
            log.advance()
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                last_ckpt = _save(out / "checkpoints", run, ctx, opt, progress, config_doc)
    finally:
        log.close()
        close = getattr(batches, "close", None)
        if close is not None:
            close()
    seconds = time.perf_counter() - t0
    _write_rank_report(out, ctx, progress.step, progress.micro_batches, opt.model)
    samples_per_step = cfg.batch_size * cfg.accumulate * ctx.world_size
    done = progress.step - first_step
    return TrainSummary(steps=progress.step, first_step=first_step, last_loss=last_loss,
                        nonfinite_skips=progress.skipped, seconds=seconds,
                        samples_per_s=done * samples_per_step / max(seconds, 1e-9), checkpoint=last_ckpt,
                        world_size=ctx.world_size)


def _build_optimization(run: TrainRun, ctx: DistContext) -> _Optimization:
    """The seeded model (on the label prior when ``model.init_from_labels`` and not resuming),
    AdamW, the fp16 gradient scaler (a no-op unless CUDA with ``amp=fp16``) and the schedule."""
    cfg = run.train
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    model = build_model(run.model).to(ctx.device)
    if run.resume is None and run.model.model.init_from_labels:
        _init_from_training_labels(model, run)
    scaler = torch.amp.GradScaler("cuda", enabled=ctx.device.type == "cuda" and cfg.amp == "fp16")
    params = tuple(p for p in model.parameters() if p.requires_grad)
    return _Optimization(model, build_optimizer(model, cfg), scaler, _schedule(cfg), params)


def _resume(ck: Checkpoint, run: TrainRun, opt: _Optimization, ctx: DistContext, out: Path) -> _Progress:
    """Load a checkpoint that matches the run (:func:`_check_resume`) into the model, optimizer,
    scaler and RNGs; the log loses the records written after it."""
    opt.model.load_state_dict(ck.model)
    opt.optimizer.load_state_dict(ck.optimizer)
    if opt.use_scaler and ck.scaler:
        opt.scaler.load_state_dict(ck.scaler)
    restore_rng(ck.rng)
    if ctx.is_main:
        _truncate_log(out / "metrics.jsonl", ck.step)
    return _Progress(step=ck.step, micro_batches=ck.micro_batches,
                     skipped=int(ck.counters.get("nonfinite_skips", 0)),
                     temporal=_state_from(list(ck.temporal), ctx.device))


def _optimizer_step(run: TrainRun, ctx: DistContext, opt: _Optimization, ddp_model: nn.Module,
                    batches: Iterator[Batch], progress: _Progress, window: _Window) -> _StepResult:
    """One optimizer step over ``train.accumulate`` micro-batches; advances ``progress`` and adds
    to ``window``.

    Raises:
        TrainingDiverged: this step was non-finite and more than ``train.max_nonfinite`` were.
    """
    cfg = run.train
    factor = opt.schedule.factor(progress.step)
    for group in opt.optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor
    opt.optimizer.zero_grad(set_to_none=True)
    local_bad = False
    step_loss = 0.0
    for micro in range(cfg.accumulate):
        batch = next(batches).to(ctx.device, non_blocking=True)
        progress.micro_batches += 1
        sync = micro == cfg.accumulate - 1 or not ctx.distributed
        with (contextlib.nullcontext() if sync else ddp_model.no_sync()):
            with _autocast(ctx, cfg):
                output = ddp_model(batch, progress.temporal if cfg.scene_sequential else None)
                losses = compute_losses(output, batch, run.model)
            total = losses.total.float()
            if not bool(torch.isfinite(total)):
                # Still run a backward (of zeros) so every rank takes part in the reduction.
                local_bad = True
                total = torch.zeros((), device=ctx.device)
            loss = touch_all_parameters(ddp_model, total) / cfg.accumulate
            opt.scaler.scale(loss).backward()
        if cfg.scene_sequential:
            progress.temporal = output.state
        step_loss += float(total.detach()) / cfg.accumulate
        window.add_terms(losses)
    bad = any_rank(local_bad, ctx.device) if ctx.distributed else local_bad
    if opt.use_scaler:
        opt.scaler.unscale_(opt.optimizer)
    grad_norm = float(torch.nn.utils.clip_grad_norm_(opt.params, cfg.grad_clip if cfg.grad_clip > 0 else math.inf))
    # With fp16 an infinite norm is the scaler's business (it skips and lowers the scale).
    bad = bad or (not math.isfinite(grad_norm) and not opt.use_scaler)
    if bad:
        opt.optimizer.zero_grad(set_to_none=True)
        progress.skipped += 1
        if progress.skipped > cfg.max_nonfinite:
            raise TrainingDiverged(f"{progress.skipped} steps had a non-finite loss or gradient (limit "
                                   f"train.max_nonfinite={cfg.max_nonfinite}); last at step {progress.step}")
    else:
        opt.scaler.step(opt.optimizer)
    opt.scaler.update()
    progress.step += 1
    window.add_step(step_loss, cfg.batch_size * cfg.accumulate, grad_norm)
    return _StepResult(step_loss, grad_norm, batch, output)


def _save(ckpt_dir: Path, run: TrainRun, ctx: DistContext, opt: _Optimization, progress: _Progress,
          config_doc: dict) -> Path:
    """Rank 0 writes ``step-XXXXXXXX.pt`` (everything the next step depends on), points ``last.pt``
    at it and prunes old ones; every rank waits for it and returns its path."""
    path = step_checkpoint_path(ckpt_dir, progress.step)
    if ctx.is_main:
        save_checkpoint(
            path, step=progress.step, micro_batches=progress.micro_batches, model=opt.model.state_dict(),
            optimizer=opt.optimizer.state_dict(), scaler=opt.scaler.state_dict(),
            schedule=dataclasses.asdict(opt.schedule), rng=capture_rng(),
            counters={"nonfinite_skips": progress.skipped}, config=config_doc,
            schema_version=run.data.schema_version, temporal=_state_tensors(progress.temporal))
        link_last(path)
        prune_checkpoints(ckpt_dir, run.train.keep_checkpoints)
    barrier()
    return path


class _RunLog:
    """Rank 0's outputs of a run: ``config.json``, ``metrics.jsonl``, TensorBoard and the progress
    bar (on other ranks every method only takes part in the reductions)."""

    def __init__(self, out: Path, ctx: DistContext, run: TrainRun, config_doc: dict, step: int) -> None:
        self.ctx = ctx
        self.file = None
        self.writer = None
        self.bar = None
        if not ctx.is_main:
            return
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({**config_doc, "sparse_conv": describe_backend()}, indent=1, sort_keys=True))
        self.file = open(out / "metrics.jsonl", "a")
        if run.train.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out / "tensorboard"), purge_step=step + 1 if step else None)
        self.bar = tqdm(total=run.train.steps, initial=step, desc="train", unit="step", disable=not run.progress,
                        dynamic_ncols=True)

    def write(self, window: _Window, step: int, lr: float, skipped: int, time_s: float) -> float:
        """Reduce the window over ranks and log it; returns its mean total loss."""
        elapsed = time.perf_counter() - window.start
        loss_mean, term_sums, term_samples, samples = window.reduced(self.ctx.device)
        if self.file is None:
            return loss_mean
        record = {"step": step, "loss": loss_mean, "lr": lr, "grad_norm": window.grad_norm,
                  "samples_per_s": samples / max(elapsed, 1e-9), "nonfinite_skips": skipped, "time_s": time_s}
        for k, name in enumerate(LOSS_TERMS):
            used = int(term_samples[k])
            record[f"loss/{name}"] = float(term_sums[k] / used) if used else None
            record[f"samples/{name}"] = used
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.writer is not None:
            for key, value in record.items():
                if key != "step" and value is not None:
                    self.writer.add_scalar(key if "/" in key else f"train/{key}", value, step)
        if self.bar is not None:
            self.bar.set_postfix({"loss": f"{loss_mean:.3f}", "samples/s": f"{record['samples_per_s']:.1f}",
                                  **{t: f"{record[f'loss/{t}']:.3f}" for t in _BAR_TERMS
                                     if record[f"loss/{t}"] is not None}}, refresh=False)
        return loss_mean

    def picture(self, output: ModelOutput, batch: Batch, model_cfg: GaussianADConfig, step: int) -> None:
        """Prediction versus truth on TensorBoard (when it is on)."""
        if self.writer is None:
            return
        picture = _picture(output, batch, model_cfg)
        if picture is not None:
            self.writer.add_image("train/prediction_vs_truth", picture, step, dataformats="HWC")

    def advance(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.file is not None:
            self.file.close()
        if self.writer is not None:
            self.writer.close()


def _picture(output: ModelOutput, batch: Batch, model_cfg: GaussianADConfig) -> Optional[np.ndarray]:
    """Prediction versus truth (occupancy and plan) of the batch's first sample that has either
    label, as an RGB image; None when no sample has one."""
    from datatools.viz.compare import PredictionPair, render_prediction
    from model.eval.evaluate import upsample_labels

    sup = batch.supervision
    having = torch.nonzero(sup.occupancy | sup.planning, as_tuple=False)
    if having.numel() == 0:
        return None
    i = int(having[0, 0])
    grid = model_cfg.model.label_grid
    has_occ, has_plan = bool(sup.occupancy[i]), bool(sup.planning[i])
    pair = PredictionPair(
        token=batch.tokens[i], grid=grid,
        occ_pred=upsample_labels(output.occupancy[i].detach().cpu().numpy(), grid.shape).astype(np.uint8)
        if has_occ else None,
        occ_true=batch.occ_semantics[i].cpu().numpy().astype(np.uint8) if has_occ else None,
        plan_pred=output.waypoints[i].detach().float().cpu().numpy() if has_plan else None,
        plan_true=batch.ego_future[i].cpu().numpy() if has_plan else None,
        plan_valid=batch.ego_future_mask[i].cpu().numpy() if has_plan else None,
        command=int(batch.command[i]) if has_plan else -1)
    return render_prediction(pair)


def parameter_checksum(model: nn.Module) -> str:
    """SHA-256 of every parameter's bytes, in ``named_parameters`` order (equal models, equal digests)."""
    import hashlib

    h = hashlib.sha256()
    for name, p in model.named_parameters():
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _write_rank_report(out: Path, ctx: DistContext, step: int, micro_batches: int, model: nn.Module) -> None:
    """``RUN/ranks/rank-<r>.json``: steps and parameter checksum of this rank (DDP ranks must agree)."""
    folder = out / "ranks"
    folder.mkdir(parents=True, exist_ok=True)
    doc = {"rank": ctx.rank, "world_size": ctx.world_size, "steps": step, "micro_batches": micro_batches,
           "param_sha256": parameter_checksum(model)}
    (folder / f"rank-{ctx.rank:05d}.json").write_text(json.dumps(doc, indent=1))


def resolve_resume(out: Path, resume: Optional[str]) -> Optional[Path]:
    """``--resume`` with no value (``"auto"``) -> the latest checkpoint in ``RUN/checkpoints``; a path -> it."""
    if resume is None:
        return None
    if resume == "auto":
        found = latest_checkpoint(Path(out) / "checkpoints")
        if found is None:
            raise DataError("nothing to resume: no checkpoint in the run folder", Path(out) / "checkpoints",
                            kind="missing_checkpoint")
        return found
    return Path(resume)
