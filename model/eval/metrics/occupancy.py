"""Semantic occupancy metrics: per-class IoU over classes 1-16, their mean (mIoU), and geometry IoU.

Label convention (docs/design.md): 0 noise/ignore, 1..16 classes, 17 empty, 255 occupied with an unknown
class. Over a dataset the counts are summed first and the ratios taken last (the SurroundOcc /
Occ3D convention), so large scenes weigh more than small ones.

- Voxels whose ground truth is 0 are ignored by both metrics, and so are voxels outside the
  optional visibility mask (``mask_camera``: Occ3D's camera-visible evaluation).
- Semantic IoU of class c: TP / (TP + FP + FN) over voxels with a known GT class (1..17); a voxel
  with GT 255 counts only for geometry. mIoU is the mean over classes 1..16 that appear in the GT
  or the prediction of the evaluated set (a class absent from both has no IoU and is left out).
- Geometry IoU: occupied = any label other than 17 (empty) and 0; predictions of 0 count as empty.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from datatools.classes import OCC_EMPTY, OCC_NOISE, OCC_NUM_CLASSES
from datatools.iou import class_iou, iou
from datatools.supervision import OCC_UNKNOWN

__all__ = ["OccupancyResult", "OccupancyAccumulator", "occupancy_metrics"]


@dataclass(frozen=True)
class OccupancyResult:
    """Occupancy metrics (fractions in ``[0, 1]``; tables show percent).

    Attributes:
        miou: mean IoU over classes 1..16 that appear (NaN when none does).
        iou: geometry IoU, occupied vs empty (NaN when nothing is occupied in GT or prediction).
        per_class: IoU per class name (NaN for classes absent from both GT and prediction).
        num_voxels: voxels evaluated (after the ignore rule and the mask).
    """

    miou: float
    iou: float
    per_class: dict[str, float]
    num_voxels: int

    def to_dict(self) -> dict:
        return {"miou": self.miou, "iou": self.iou, "per_class": self.per_class, "num_voxels": self.num_voxels}


@dataclass
class OccupancyAccumulator:
    """Sums the confusion counts of many grids; :meth:`result` gives the dataset metrics."""

    confusion: np.ndarray = field(default_factory=lambda: np.zeros((OCC_NUM_CLASSES, OCC_NUM_CLASSES), np.int64))
    geometry: np.ndarray = field(default_factory=lambda: np.zeros(3, np.int64))  # tp, fp, fn
    num_voxels: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> None:
        """Add one grid (or a batch of grids of the same shape).

        Args:
            pred: ``(..., X, Y, Z)`` int predicted labels in ``0..17``.
            gt: same shape, int GT labels (0, 1..17, 255).
            mask: same shape bool, voxels to evaluate (``None``: all).
        """
        pred = np.asarray(pred).astype(np.int64).ravel()
        gt = np.asarray(gt).astype(np.int64).ravel()
        if pred.shape != gt.shape:
            raise ValueError(f"prediction has {pred.size} voxels, ground truth {gt.size}")
        valid = gt != OCC_NOISE
        if mask is not None:
            valid &= np.asarray(mask, bool).ravel()
        pred, gt = pred[valid], gt[valid]
        if pred.size and (pred.min() < 0 or pred.max() >= OCC_NUM_CLASSES):
            raise ValueError(f"predicted labels must lie in 0..{OCC_NUM_CLASSES - 1}, got {pred.min()}..{pred.max()}")
        self.num_voxels += int(gt.size)
        known = gt != OCC_UNKNOWN
        self.confusion += np.bincount(gt[known] * OCC_NUM_CLASSES + pred[known],
                                      minlength=OCC_NUM_CLASSES * OCC_NUM_CLASSES).reshape(OCC_NUM_CLASSES, OCC_NUM_CLASSES)
        gt_occ = gt != OCC_EMPTY
        pred_occ = (pred != OCC_EMPTY) & (pred != OCC_NOISE)
        self.geometry += np.array([(gt_occ & pred_occ).sum(), (~gt_occ & pred_occ).sum(),
                                   (gt_occ & ~pred_occ).sum()], np.int64)

    def merge(self, other: OccupancyAccumulator) -> None:
        """Add another accumulator's counts (e.g. from another rank)."""
        self.confusion += other.confusion
        self.geometry += other.geometry
        self.num_voxels += other.num_voxels

    def result(self) -> OccupancyResult:
        """Metrics over everything added so far."""
        tp = np.diag(self.confusion)
        per_class = class_iou(tp, self.confusion.sum(0) - tp, self.confusion.sum(1) - tp)
        present = [v for v in per_class.values() if not np.isnan(v)]
        g_tp, g_fp, g_fn = (int(v) for v in self.geometry)
        return OccupancyResult(miou=float(np.mean(present)) if present else float("nan"),
                               iou=iou(g_tp, g_fp, g_fn), per_class=per_class, num_voxels=self.num_voxels)


def occupancy_metrics(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> OccupancyResult:
    """mIoU / IoU of one grid or a stack of grids; see the module docstring for the rules."""
    acc = OccupancyAccumulator()
    acc.add(pred, gt, mask)
    return acc.result()
