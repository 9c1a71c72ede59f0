"""The trainer's configuration: a frozen dataclass with validated ``train.<key>=<value>`` overrides.

The model and loss configuration is :mod:`model.config`'s; this one holds what the loop, the data
pipeline and the checkpoints need. Every value has a type; an override with an unknown key or a
value that does not parse to that type is an error that lists the valid keys.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Union

from datatools.config_io import apply_overrides, from_dict, to_dict

__all__ = ["TrainConfig", "build_train_config", "preset_train_config", "train_config_from_dict", "AMP_MODES",
           "RESUME_DATA_MODES"]

AMP_MODES: tuple[str, ...] = ("off", "bf16", "fp16")
RESUME_DATA_MODES: tuple[str, ...] = ("exact", "reseed")


@dataclass(frozen=True)
class TrainConfig:
    """Training loop, optimisation, data pipeline and checkpointing.

    Attributes:
        steps: optimizer steps of the run (a step budget, not epochs: every rank takes exactly this many).
        batch_size: samples per rank per micro-batch.
        accumulate: micro-batches per optimizer step (effective batch = batch_size x accumulate x ranks).
        lr: peak learning rate of AdamW.
        backbone_lr_mult: the image backbone's learning rate is ``lr x backbone_lr_mult``.
        weight_decay: AdamW weight decay, on every parameter (GaussianFormer's optimiser setting).
        betas, eps: AdamW moments and epsilon.
        warmup_steps, warmup_start: linear warm-up length and its starting factor.
        warmup_max_fraction: the warm-up is cut to at most this share of ``steps``
            (:func:`model.train.schedule.bounded_warmup`), so no run spends its budget warming up.
        min_lr_ratio: the cosine ends at ``lr x min_lr_ratio``.
        grad_clip: max global gradient norm (0 disables clipping; the norm is still logged).
        amp: ``off``, ``bf16`` or ``fp16`` autocast on CUDA (ignored on CPU, which trains in fp32).
        max_nonfinite: steps with a non-finite loss or gradient are skipped and counted; the run stops
            with an error once more than this many were skipped.
        log_every: optimizer steps between metric records (JSONL, TensorBoard, progress bar).
        checkpoint_every: optimizer steps between checkpoints (the last step is always saved).
        keep_checkpoints: most recent step checkpoints kept in ``RUN/checkpoints/``.
        seed: seeds the model initialisation, the data order and the augmentation.
        num_workers: DataLoader worker processes per rank (0 reads in the training process).
        shuffle_buffer: samples in the shuffle buffer of each worker (0 keeps shard order).
        scene_sequential: stream every scene in time order, one scene stream per batch slot, so the
            temporal encoder gets each sample's previous keyframes (no sample shuffling; shard order is
            still reshuffled every pass). On by default; off (the shuffled random stream) needs
            ``model.temporal.history_frames=0``, since no history can arrive there.
        resume_data: ``exact`` replays the data stream up to the resumed step (samples are skipped
            before decoding, so losses after resuming equal those of an uninterrupted run);
            ``reseed`` starts a fresh random stream (no replay cost, for very long runs).
        augment: random resize, crop and horizontal flip of the images.
        aug_scale: range of the random resize factor relative to the scale that fits the image width.
        aug_flip: probability of a horizontal flip per camera image.
        pin_memory: pinned host memory for batches when training on CUDA.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        find_unused_parameters: DDP's flag; not needed because the loop makes every parameter take
            part in every step (see :mod:`model.train.distributed`).
        tensorboard: write TensorBoard event files beside ``metrics.jsonl``.
        image_every: optimizer steps between prediction-versus-truth pictures in TensorBoard
            (occupancy and plan of the batch's first sample; 0: none).
        deterministic: bitwise reproducible steps (so a resumed run's losses equal an uninterrupted
            run's exactly): ``torch.use_deterministic_algorithms`` and, on CPU, one intra-op thread,
            because threaded sparse scatter-adds sum in varying order. Slower; off by default.
    """

    steps: int = 1000
    batch_size: int = 1
    accumulate: int = 1
    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    warmup_steps: int = 500
    warmup_start: float = 1.0 / 3.0
    warmup_max_fraction: float = 0.1
    min_lr_ratio: float = 1e-3
    grad_clip: float = 35.0
    amp: str = "bf16"
    max_nonfinite: int = 20
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    seed: int = 0
    num_workers: int = 2
    shuffle_buffer: int = 64
    scene_sequential: bool = True
    resume_data: str = "exact"
    augment: bool = True
    aug_scale: tuple[float, float] = (1.0, 1.1)
    aug_flip: float = 0.5
    pin_memory: bool = True
    device: str = "auto"
    find_unused_parameters: bool = False
    tensorboard: bool = True
    image_every: int = 50
    deterministic: bool = False

    def __post_init__(self) -> None:
        problems = []
        for name in ("steps", "batch_size", "accumulate", "log_every", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                problems.append(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "max_nonfinite", "num_workers", "shuffle_buffer", "seed", "image_every"):
            if getattr(self, name) < 0:
                problems.append(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or self.backbone_lr_mult < 0 or self.weight_decay < 0 or self.grad_clip < 0:
            problems.append("train.lr must be > 0 and backbone_lr_mult, weight_decay, grad_clip >= 0")
        if not 0 < self.warmup_start <= 1 or not 0 <= self.min_lr_ratio <= 1:
            problems.append("train.warmup_start must lie in (0, 1] and train.min_lr_ratio in [0, 1]")
        if not 0 <= self.warmup_max_fraction <= 1:
            problems.append(f"train.warmup_max_fraction must lie in [0, 1], got {self.warmup_max_fraction}")
        if self.amp not in AMP_MODES:
            problems.append(f"train.amp must be one of {AMP_MODES}, got {self.amp!r}")
        if self.resume_data not in RESUME_DATA_MODES:
            problems.append(f"train.resume_data must be one of {RESUME_DATA_MODES}, got {self.resume_data!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            problems.append(f"train.device must be auto, cpu or cuda, got {self.device!r}")
        if not 0 < self.aug_scale[0] <= self.aug_scale[1]:
            problems.append(f"train.aug_scale must be (low, high) with 0 < low <= high, got {self.aug_scale}")
        if not 0 <= self.aug_flip <= 1:
            problems.append(f"train.aug_flip must lie in [0, 1], got {self.aug_flip}")
        if problems:
            raise ValueError("invalid train config: " + "; ".join(problems))

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples become lists); inverse of :func:`train_config_from_dict`."""
        return to_dict(self)


def build_train_config(overrides: Union[Mapping[str, Any], None] = None,
                       base: Union[TrainConfig, None] = None) -> TrainConfig:
    """A :class:`TrainConfig` with overrides applied.

    Args:
        overrides: ``{"steps": "200", "lr": 1e-4, ...}``; keys may carry the ``train.`` prefix the
            command line uses. Strings are parsed to the field's type (the rules are
            :mod:`datatools.config_io`'s).
        base: the config to start from (defaults).
    Raises:
        ValueError: unknown key (the message lists the valid ones), unparsable or invalid value.
    """
    return apply_overrides(base or TrainConfig(), overrides, what="train config", root="train")


def preset_train_config(preset: str) -> TrainConfig:
    """The trainer's defaults for a model preset (``gaussianad-train --config``); overrides go on top.

    ``paper`` keeps the paper's optimisation (AdamW 2e-4, the backbone at 0.1x: it starts from
    pretrained weights). ``tiny`` trains from scratch on a CPU budget of a few hundred steps, where
    2e-4 moves the zero-initialised refinement layers too little to leave the label prior it starts
    on: it takes 1e-3 and trains its randomly initialised backbone at the full rate
    (``bench/learning.py``, world seed 1, 300 steps: occupancy IoU 39.3 % at 2e-4 / 0.1x, 40.4 % at
    1e-3 / 1x, prior 36.9 %; plan L2 1.82 and 1.79 m).

    Raises:
        ValueError: unknown preset.
    """
    if preset == "paper":
        return TrainConfig()
    if preset == "tiny":
        return TrainConfig(lr=1e-3, backbone_lr_mult=1.0)
    raise ValueError(f"unknown preset {preset!r} (known: paper, tiny)")


def train_config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """Rebuild a config recorded by :meth:`TrainConfig.to_dict` (unknown keys raise ValueError)."""
    return from_dict(TrainConfig, data, what="train config")
