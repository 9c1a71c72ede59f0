"""Intersection over union from confusion counts: the one definition the label-quality scores and
the model's occupancy metrics both use, so that the two report the same number for the same counts.
"""

from __future__ import annotations

from collections.abc import Sequence

from datatools.classes import OCC_CLASSES, SEMANTIC_CLASSES

__all__ = ["iou", "class_iou"]


def iou(tp: float, fp: float, fn: float) -> float:
    """``TP / (TP + FP + FN)``; NaN when the union is empty."""
    union = tp + fp + fn
    return float(tp / union) if union > 0 else float("nan")


def class_iou(tp: Sequence[float], fp: Sequence[float], fn: Sequence[float]) -> dict[str, float]:
    """IoU per class name of :data:`~datatools.classes.SEMANTIC_CLASSES` (NaN for a class in neither
    grid); ``tp``, ``fp`` and ``fn`` are indexed by occupancy id."""
    return {OCC_CLASSES[c]: iou(tp[c], fp[c], fn[c]) for c in SEMANTIC_CLASSES}
