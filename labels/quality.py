"""Label quality against a truth grid: precision, recall and IoU of occupancy, per-class IoU and mIoU.

Definitions (both grids on the same :class:`~datatools.grid.GridSpec`, ids of
:data:`datatools.classes.OCC_CLASSES`):

- *occupied* means any id other than 17 (empty). A predicted 0 (ignore) or 255 (occupied, unknown
  class) counts as occupied for the geometry scores and as no class for the semantic ones, so a
  label that refuses to guess loses semantic recall but is not rewarded for it.
- precision = TP / (TP + FP), recall = TP / (TP + FN), IoU = TP / (TP + FP + FN) over occupied voxels.
- per-class IoU for classes 1..16: voxels whose predicted id is c versus those whose true id is c;
  mIoU is the mean over the classes present in the truth.
- Scores over several keyframes sum the counts first (:meth:`QualityCounts.__add__`), as occupancy
  benchmarks do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from datatools.classes import OCC_CLASSES, OCC_EMPTY, SEMANTIC_CLASSES
from datatools.iou import class_iou, iou

__all__ = ["QualityCounts", "QualityScore", "count_labels", "score_labels"]

_ID_SLOTS = SEMANTIC_CLASSES[-1] + 1  # per-class counts are indexed by id: 0 unused, 1..16


@dataclass(frozen=True)
class QualityCounts:
    """Confusion counts of one or more keyframes.

    Attributes:
        tp, fp, fn: occupied-voxel counts (geometry).
        class_tp, class_fp, class_fn: ``(17,)`` int64 per class id (index 0 unused).
    """

    tp: int
    fp: int
    fn: int
    class_tp: np.ndarray
    class_fp: np.ndarray
    class_fn: np.ndarray

    def __add__(self, other: QualityCounts) -> QualityCounts:
        return QualityCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn,
                             self.class_tp + other.class_tp, self.class_fp + other.class_fp,
                             self.class_fn + other.class_fn)

    @classmethod
    def zero(cls) -> QualityCounts:
        z = np.zeros(_ID_SLOTS, np.int64)
        return cls(0, 0, 0, z, z.copy(), z.copy())

    def score(self) -> QualityScore:
        """Precision, recall, IoU, per-class IoU and mIoU from the counts."""
        def ratio(a: float, b: float) -> float:
            return float(a / b) if b > 0 else float("nan")

        per_class = class_iou(self.class_tp, self.class_fp, self.class_fn)
        present = [per_class[OCC_CLASSES[c]] for c in SEMANTIC_CLASSES if self.class_tp[c] + self.class_fn[c] > 0]
        miou = float(np.mean(present)) if present else float("nan")
        return QualityScore(ratio(self.tp, self.tp + self.fp), ratio(self.tp, self.tp + self.fn),
                            iou(self.tp, self.fp, self.fn), miou, per_class)


@dataclass(frozen=True)
class QualityScore:
    """Scores of a set of labels against the truth (NaN where undefined).

    Attributes:
        precision, recall, iou: occupancy (geometry) scores.
        miou: mean IoU over the classes present in the truth.
        per_class_iou: class name -> IoU (NaN for a class in neither grid).
    """

    precision: float
    recall: float
    iou: float
    miou: float
    per_class_iou: dict

    def to_dict(self, digits: int = 4) -> dict:
        def r(v: float) -> Optional[float]:
            return None if np.isnan(v) else round(float(v), digits)

        return {"precision": r(self.precision), "recall": r(self.recall), "iou": r(self.iou), "miou": r(self.miou),
                "per_class_iou": {k: r(v) for k, v in self.per_class_iou.items()}}


def count_labels(pred: np.ndarray, truth: np.ndarray, mask: Optional[np.ndarray] = None) -> QualityCounts:
    """Confusion counts of one predicted grid against its truth.

    Args:
        pred: ``(X, Y, Z)`` uint8 labels (0 ignore, 1..16, 17 empty, 255 unknown).
        truth: same shape, uint8 truth.
        mask: optional same-shape bool; only voxels where it is True are counted.
    Returns:
        :class:`QualityCounts`.
    """
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.shape != truth.shape:
        raise ValueError(f"prediction {pred.shape} and truth {truth.shape} grids differ")
    if mask is not None:
        pred, truth = pred[mask], truth[mask]
    po = pred != OCC_EMPTY
    to = truth != OCC_EMPTY
    tp = int(np.count_nonzero(po & to))
    fp = int(np.count_nonzero(po & ~to))
    fn = int(np.count_nonzero(~po & to))
    p = pred.astype(np.int64).ravel()
    t = truth.astype(np.int64).ravel()
    p[(p < 1) | (p >= _ID_SLOTS)] = 0  # only the semantic classes are counted per class
    t[(t < 1) | (t >= _ID_SLOTS)] = 0
    both = np.bincount(p[(p == t) & (p > 0)], minlength=_ID_SLOTS)[:_ID_SLOTS]
    pc = np.bincount(p[p > 0], minlength=_ID_SLOTS)[:_ID_SLOTS]
    tc = np.bincount(t[t > 0], minlength=_ID_SLOTS)[:_ID_SLOTS]
    return QualityCounts(tp, fp, fn, both.astype(np.int64), (pc - both).astype(np.int64), (tc - both).astype(np.int64))


def score_labels(pred: np.ndarray, truth: np.ndarray, mask: Optional[np.ndarray] = None) -> QualityScore:
    """Scores of one predicted grid against its truth (see the module docstring); arguments as
    :func:`count_labels`. For several keyframes, add their :func:`count_labels` and call ``.score()``."""
    return count_labels(pred, truth, mask).score()
