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
from model.nn.gaussianad import build_model, compute_losses
from model.nn.occupancy import NUM_OCC_CHANNELS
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

__all__ = ["TrainRun", "TrainSummary", "TrainingDiverged", "train", "build_optimizer", "resolve_resume",
           "stream_config", "parameter_checksum", "LOSS_TERMS", "RESUMABLE_CHANGES"]

LOSS_TERMS: tuple[str, ...] = tuple(t.name for t in _TERM_TABLE)
"""The names of :data:`model.losses.total.LOSS_TERMS`, in its order (the log's ``loss/<term>`` keys)."""

RESUMABLE_CHANGES: frozenset[str] = frozenset({
    "steps", "log_every", "checkpoint_every", "keep_checkpoints", "num_workers", "tensorboard", "device",
    "pin_memory", "max_nonfinite"})
"""Train-config fields a resumed run may change (everything else must equal the checkpoint's)."""

_BAR_TERMS = ("occupancy", "detection_cls", "planning")


class TrainingDiverged(RuntimeError):
    """More steps than ``train.max_nonfinite`` had a non-finite loss or gradient."""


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
    saved_model = ck.config.get("model")
    if saved_model is not None and config_from_dict(saved_model) != run.model:
        raise DataError("the model configuration differs from the checkpoint's; resume with the same "
                        "--config and model./loss. overrides", ck.path, kind="resume_mismatch")
    saved = train_config_from_dict(ck.config["train"])
    changed = [f.name for f in dataclasses.fields(TrainConfig)
               if getattr(saved, f.name) != getattr(run.train, f.name) and f.name not in RESUMABLE_CHANGES]
    if changed:
        raise DataError(f"train settings {changed} differ from the checkpoint's (only {sorted(RESUMABLE_CHANGES)} "
                        "may change on resume)", ck.path, kind="resume_mismatch")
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

    def reduced(self, device: torch.device) -> tuple[float, np.ndarray, np.ndarray, float, int]:
        t = torch.tensor([self.loss_sum, float(self.steps), self.samples, *self.term_sums, *self.term_samples],
                         dtype=torch.float64, device=device)
        t = all_reduce_sum(t).cpu().numpy()
        k = len(LOSS_TERMS)
        ranks_steps = max(t[1], 1.0)
        return float(t[0] / ranks_steps), t[3:3 + k], t[3 + k:], float(t[2]), int(self.steps)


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


def _train(run: TrainRun, ctx: DistContext) -> TrainSummary:
    cfg = run.train
    out = Path(run.out)
    ckpt_dir = out / "checkpoints"
    if ctx.is_main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    ck = load_checkpoint(run.resume, map_location="cpu") if run.resume is not None else None
    run = dataclasses.replace(run, model=_class_weighted(run, ck, ctx))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    model = build_model(run.model).to(ctx.device)
    if run.resume is None and run.model.model.init_from_labels:
        _init_from_training_labels(model, run)
    optimizer = build_optimizer(model, cfg)
    use_scaler = ctx.device.type == "cuda" and cfg.amp == "fp16"
    scaler = torch.amp.GradScaler("cuda", enabled=use_scaler)
    schedule = _schedule(cfg)

    step, micro_batches, skipped = 0, 0, 0
    temporal: Optional[TemporalState] = None
    if ck is not None:
        _check_resume(ck, run)
        model.load_state_dict(ck.model)
        optimizer.load_state_dict(ck.optimizer)
        if use_scaler and ck.scaler:
            scaler.load_state_dict(ck.scaler)
        restore_rng(ck.rng)
        step, micro_batches = ck.step, ck.micro_batches
        skipped = int(ck.counters.get("nonfinite_skips", 0))
        temporal = _state_from(list(ck.temporal), ctx.device)
        if ctx.is_main:
            _truncate_log(out / "metrics.jsonl", step)
    first_step = step

    ddp_model = wrap_ddp(model, ctx, cfg.find_unused_parameters)
    ddp_model.train()
    stream = stream_config(run, ctx.rank, ctx.world_size, step, micro_batches, ctx.device.type == "cuda")
    batches: Iterator[Batch] = build_loader(stream)

    config_doc = {"model": config_to_dict(run.model), "train": cfg.to_dict(), "data": run.data.to_dict()}
    writer = None
    log_file = None
    bar = None
    if ctx.is_main:
        (out / "config.json").write_text(json.dumps(config_doc, indent=1, sort_keys=True))
        log_file = open(out / "metrics.jsonl", "a")
        if cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tensorboard"), purge_step=step + 1 if step else None)
        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", disable=not run.progress,
                   dynamic_ncols=True)

    window = _Window()
    last_loss = float("nan")
    last_ckpt: Optional[Path] = None
    t0 = time.perf_counter()
    samples_per_step = cfg.batch_size * cfg.accumulate * ctx.world_size
    params = [p for p in model.parameters() if p.requires_grad]
    try:
        while step < cfg.steps:
            factor = schedule.factor(step)
            for group in optimizer.param_groups:
                group["lr"] = group["base_lr"] * factor
            optimizer.zero_grad(set_to_none=True)
            local_bad = False
            step_loss = 0.0
            for micro in range(cfg.accumulate):
                batch = next(batches).to(ctx.device, non_blocking=True)
                micro_batches += 1
                sync = micro == cfg.accumulate - 1 or not ctx.distributed
                with (contextlib.nullcontext() if sync else ddp_model.no_sync()):
                    with _autocast(ctx, cfg):
                        output = ddp_model(batch, temporal if cfg.scene_sequential else None)
                        losses = compute_losses(output, batch, run.model)
                    total = losses.total.float()
                    finite = bool(torch.isfinite(total))
                    if not finite:
                        # Still run a backward (of zeros) so every rank takes part in the reduction.
                        local_bad = True
                        total = torch.zeros((), device=ctx.device)
                    loss = touch_all_parameters(ddp_model, total) / cfg.accumulate
                    scaler.scale(loss).backward()
                if cfg.scene_sequential:
                    temporal = output.state
                step_loss += float(total.detach()) / cfg.accumulate
                for name, term in losses.terms():
                    value = float(term.value.detach())
                    if term.samples and math.isfinite(value):
                        k = LOSS_TERMS.index(name)
                        window.term_sums[k] += value * term.samples
                        window.term_samples[k] += term.samples
            bad = any_rank(local_bad, ctx.device) if ctx.distributed else local_bad
            if use_scaler:
                scaler.unscale_(optimizer)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip if cfg.grad_clip > 0 else math.inf))
            # With fp16 an infinite norm is the scaler's business (it skips and lowers the scale).
            bad = bad or (not math.isfinite(grad_norm) and not use_scaler)
            if bad:
                optimizer.zero_grad(set_to_none=True)
                skipped += 1
                if skipped > cfg.max_nonfinite:
                    raise TrainingDiverged(f"{skipped} steps had a non-finite loss or gradient (limit "
                                           f"train.max_nonfinite={cfg.max_nonfinite}); last at step {step}")
            else:
                scaler.step(optimizer)
            scaler.update()
            step += 1
            window.loss_sum += step_loss
            window.steps += 1
            window.samples += cfg.batch_size * cfg.accumulate
            window.grad_norm = grad_norm if math.isfinite(grad_norm) else window.grad_norm

            if step % cfg.log_every == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - window.start
                loss_mean, term_sums, term_samples, samples, n = window.reduced(ctx.device)
                last_loss = loss_mean
                if ctx.is_main:
                    record = {"step": step, "loss": loss_mean, "lr": optimizer.param_groups[0]["lr"],
                              "grad_norm": window.grad_norm, "samples_per_s": samples / max(elapsed, 1e-9),
                              "nonfinite_skips": skipped, "time_s": time.perf_counter() - t0}
                    for k, name in enumerate(LOSS_TERMS):
                        used = int(term_samples[k])
                        record[f"loss/{name}"] = float(term_sums[k] / used) if used else None
                        record[f"samples/{name}"] = used
                    log_file.write(json.dumps(record) + "\n")
                    log_file.flush()
                    if writer is not None:
                        for key, value in record.items():
                            if key != "step" and value is not None:
                                writer.add_scalar(key if "/" in key else f"train/{key}", value, step)
                    if bar is not None:
                        bar.set_postfix({"loss": f"{loss_mean:.3f}", "samples/s": f"{record['samples_per_s']:.1f}",
                                         **{t: f"{record[f'loss/{t}']:.3f}" for t in _BAR_TERMS
                                            if record[f"loss/{t}"] is not None}}, refresh=False)
                window.reset()
            if writer is not None and cfg.image_every and step % cfg.image_every == 0:
                picture = _picture(output, batch, run.model)
                if picture is not None:
                    writer.add_image("train/prediction_vs_truth", picture, step, dataformats="HWC")
            if bar is not None:
                bar.update(1)

            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                if ctx.is_main:
                    last_ckpt = save_checkpoint(
                        step_checkpoint_path(ckpt_dir, step), step=step, micro_batches=micro_batches,
                        model=model.state_dict(), optimizer=optimizer.state_dict(), scaler=scaler.state_dict(),
                        schedule=dataclasses.asdict(schedule), rng=capture_rng(),
                        counters={"nonfinite_skips": skipped}, config=config_doc,
                        schema_version=run.data.schema_version, temporal=_state_tensors(temporal))
                    link_last(last_ckpt)
                    prune_checkpoints(ckpt_dir, cfg.keep_checkpoints)
                else:
                    last_ckpt = step_checkpoint_path(ckpt_dir, step)
                barrier()
    finally:
        if bar is not None:
            bar.close()
        if log_file is not None:
            log_file.close()
        if writer is not None:
            writer.close()
        close = getattr(batches, "close", None)
        if close is not None:
            close()
    seconds = time.perf_counter() - t0
    _write_rank_report(out, ctx, step, micro_batches, model)
    done = step - first_step
    return TrainSummary(steps=step, first_step=first_step, last_loss=last_loss, nonfinite_skips=skipped,
                        seconds=seconds, samples_per_s=done * samples_per_step / max(seconds, 1e-9),
                        checkpoint=last_ckpt, world_size=ctx.world_size)


def _picture(output, batch: Batch, model_cfg: GaussianADConfig) -> Optional[np.ndarray]:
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
