"""Input-free baselines fitted on the training split's labels: what a model must beat to have learnt
anything from its cameras.

- **Occupancy prior**: every voxel takes the class it has most often in the training labels
  (ids 1..17; GT 0 and 255 are not counted; a voxel never seen with a known class is empty). It is
  also the forecasting prior: the same grid, whatever the horizon.
- **Copy & Paste** (OccWorld's oracle row): the present labels, unchanged, as the forecast of every
  future step. It reads the current ground truth, so it is an upper reference, not a baseline a
  camera model is expected to beat.
- **Per-command mean plan**: the mean training trajectory of each driving command (0 right,
  1 left, 2 straight), per waypoint over the valid ones; a command never seen in training takes the
  mean of all of them.
- **Constant velocity** (uses ego state): the LiDAR keeps the displacement of its last history step
  (0.5 s), straight on; without a valid last history step, the ego velocity (m/s, ego frame) of the
  sample. It reads the ego's past, which a camera-only planner does not get.

All coordinates are the keyframe's ego frame (x forward, y left), metres; waypoints are where the
LiDAR origin will be (docs/design.md, time).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Optional

import numpy as np

from datatools.classes import OCC_EMPTY, OCC_NUM_CLASSES
from datatools.horizons import FUTURE_STEPS

__all__ = ["OccupancyPrior", "CommandMeanPlanner", "TrainingPriors", "fit_occupancy_prior", "fit_command_mean",
           "fit_training_priors", "constant_velocity_plan", "NUM_COMMANDS"]

NUM_COMMANDS = 3
"""Driving commands: 0 right, 1 left, 2 straight."""


@dataclass(frozen=True)
class OccupancyPrior:
    """The per-voxel most frequent class of the training labels.

    Attributes:
        labels: ``(X, Y, Z)`` uint8 ids in ``1..17`` on the label grid.
        num_samples: training grids it was counted from.
    """

    labels: np.ndarray
    num_samples: int


@dataclass(frozen=True)
class CommandMeanPlanner:
    """The mean training trajectory per driving command.

    Attributes:
        means: ``(3, T, 2)`` float64 ``(x, y)`` metres per command (commands without samples hold the
            overall mean).
        counts: ``(3,)`` training samples per command.
    """

    means: np.ndarray
    counts: np.ndarray

    def plan(self, command: int) -> np.ndarray:
        """``(T, 2)`` waypoints for a command (0 right, 1 left, 2 straight)."""
        if not 0 <= int(command) < NUM_COMMANDS:
            raise ValueError(f"driving command must be 0, 1 or 2, got {command}")
        return self.means[int(command)]


@dataclass(frozen=True)
class TrainingPriors:
    """Every input-free baseline of one training split (None where the split has no such labels)."""

    occupancy: Optional[OccupancyPrior]
    planning: Optional[CommandMeanPlanner]


class _VoxelClassCounts:
    """Per-voxel class counts, ``(17, X, Y, Z)`` int32 (ids 1..17)."""

    def __init__(self) -> None:
        self.counts: Optional[np.ndarray] = None
        self.num = 0

    def add(self, semantics: np.ndarray) -> None:
        sem = np.asarray(semantics)
        if self.counts is None:
            self.counts = np.zeros((OCC_EMPTY, *sem.shape), np.int32)
        elif self.counts.shape[1:] != sem.shape:
            raise ValueError(f"occupancy grids of different shapes: {self.counts.shape[1:]} and {sem.shape}")
        for c in range(1, OCC_NUM_CLASSES):
            self.counts[c - 1] += sem == c
        self.num += 1

    def prior(self) -> Optional[OccupancyPrior]:
        if self.counts is None:
            return None
        # argmax takes the first maximum: ties go to the lower id; no count at all -> empty.
        labels = (np.argmax(self.counts, axis=0) + 1).astype(np.uint8)
        labels[self.counts.sum(axis=0) == 0] = OCC_EMPTY
        return OccupancyPrior(labels, self.num)


def fit_occupancy_prior(grids: Iterable[np.ndarray]) -> Optional[OccupancyPrior]:
    """The per-voxel prior of label grids ``(X, Y, Z)`` (ids 0, 1..17, 255); None for no grid."""
    acc = _VoxelClassCounts()
    for g in grids:
        acc.add(g)
    return acc.prior()


def fit_command_mean(futures: Iterable[tuple[np.ndarray, np.ndarray, int]], steps: int = FUTURE_STEPS
                     ) -> Optional[CommandMeanPlanner]:
    """The per-command mean of ``(ego_future (T, 2+), valid (T,), command)`` triples; None for none."""
    total = np.zeros((NUM_COMMANDS, steps, 2))
    num = np.zeros((NUM_COMMANDS, steps))
    counts = np.zeros(NUM_COMMANDS, np.int64)
    for future, valid, command in futures:
        v = np.asarray(valid, bool)[:steps]
        xy = np.asarray(future, np.float64)[:steps, :2]
        total[command, :len(v)][v] += xy[v]
        num[command, :len(v)] += v
        counts[command] += 1
    if counts.sum() == 0:
        return None
    overall = total.sum(0) / np.maximum(num.sum(0), 1)[:, None]
    means = np.where(num[..., None] > 0, total / np.maximum(num, 1)[..., None], overall[None])
    return CommandMeanPlanner(means, counts)


def fit_training_priors(samples: Iterable) -> TrainingPriors:
    """Both priors from one pass over training samples (:class:`shards.sample.ShardSample`, images
    left as JPEG bytes): occupancy from samples with ``occupancy`` labels, plans from those with
    ``planning``."""
    occ = _VoxelClassCounts()
    futures: list[tuple[np.ndarray, np.ndarray, int]] = []
    for s in samples:
        if s.supervision.occupancy and s.occupancy is not None:
            occ.add(s.occupancy.semantics)
        if s.supervision.planning and s.ego is not None:
            futures.append((s.ego.ego_future, s.ego.ego_future_valid, int(s.ego.command)))
    return TrainingPriors(occ.prior(), fit_command_mean(futures))


def constant_velocity_plan(lidar_xy: np.ndarray, history: np.ndarray, history_valid: np.ndarray,
                           velocity: np.ndarray, steps: int = FUTURE_STEPS, dt: float = 0.5) -> np.ndarray:
    """Constant-velocity waypoints from the ego's own past (a baseline that uses ego state).

    Args:
        lidar_xy: ``(2,)`` the LiDAR origin now, ego frame, metres (``ego_from_lidar[:2, 3]``).
        history: ``(H, 2+)`` past LiDAR positions, oldest first, ego frame; the last is 0.5 s ago.
        history_valid: ``(H,)`` bool.
        velocity: ``(2+,)`` ego velocity, m/s, ego frame (used when the last history step is
            invalid; NaN counts as standing still).
        steps, dt: waypoints and their spacing (s).
    Returns:
        ``(steps, 2)`` float64 waypoints ``lidar_xy + k · step``, ``k = 1..steps``.
    """
    now = np.asarray(lidar_xy, np.float64)[:2]
    valid = np.asarray(history_valid, bool)
    if len(valid) and valid[-1]:
        step = now - np.asarray(history, np.float64)[-1, :2]
    else:
        step = np.nan_to_num(np.asarray(velocity, np.float64)[:2]) * dt
    return now[None] + np.arange(1, steps + 1)[:, None] * step[None]
