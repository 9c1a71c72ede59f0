"""How well the lifter's cameras see: its per-cell depth and class against the keyframe's LiDAR.

The lifter (:mod:`model.nn.lifter`) places one Gaussian per feature cell at the cell's expected
depth with the cell's class. Where the shards carry the ``camera_depth`` label group, every cell that
holds a LiDAR point has a target: the nearest point's depth and class
(:func:`model.losses.depth_loss.nearest_cell_points`, the same targets the depth losses train on).
Per class of that point this reports the cells, the lifter's class accuracy on them and the median
absolute depth error, so that "the cameras see cars but put them 4 m too far" reads off the table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datatools.classes import OCC_CLASSES

__all__ = ["ClassDepth", "LifterDepthResult", "LifterDepthAccumulator"]


@dataclass(frozen=True)
class ClassDepth:
    """One class's cells (the class of each cell's nearest LiDAR point).

    Attributes:
        cells: cells with a point of this class.
        class_accuracy: fraction of them the lifter gives this class (argmax of its logits).
        median_error_m: median of ``|expected depth - point depth|``, metres.
        median_relative_error: median of that error over the point's depth.
    """

    cells: int
    class_accuracy: float
    median_error_m: float
    median_relative_error: float

    def to_dict(self) -> dict:
        return {"cells": self.cells, "class_accuracy": self.class_accuracy, "median_error_m": self.median_error_m,
                "median_relative_error": self.median_relative_error}


@dataclass(frozen=True)
class LifterDepthResult:
    """The lifter against LiDAR over the evaluated samples.

    Attributes:
        cells: target cells in all (a cell with an ignored or unknown class counts for depth only).
        median_error_m: median absolute depth error over every target cell, metres.
        per_class: class name -> :class:`ClassDepth`, for the classes that had cells.
    """

    cells: int
    median_error_m: float
    per_class: dict[str, ClassDepth]

    def to_dict(self) -> dict:
        return {"cells": self.cells, "median_error_m": self.median_error_m,
                "per_class": {k: v.to_dict() for k, v in self.per_class.items()}}


@dataclass
class LifterDepthAccumulator:
    """Collects every target cell's error and class hit; :meth:`result` takes the medians."""

    _errors: list[np.ndarray] = field(default_factory=list)
    _relative: list[np.ndarray] = field(default_factory=list)
    _truth: list[np.ndarray] = field(default_factory=list)
    _hit: list[np.ndarray] = field(default_factory=list)

    def add(self, depth: np.ndarray, true_depth: np.ndarray, channel: np.ndarray, true_channel: np.ndarray) -> None:
        """One sample's target cells.

        Args:
            depth: ``(K,)`` float the lifter's expected depth (m); true_depth: ``(K,)`` the nearest point's.
            channel: ``(K,)`` int the lifter's class channel (occupancy id - 1, argmax of its logits).
            true_channel: ``(K,)`` int the point's class channel, -1 for none.
        """
        err = np.abs(np.asarray(depth, np.float64) - np.asarray(true_depth, np.float64))
        self._errors.append(err)
        self._relative.append(err / np.maximum(np.asarray(true_depth, np.float64), 1e-6))
        self._truth.append(np.asarray(true_channel, np.int64))
        self._hit.append(np.asarray(channel, np.int64) == np.asarray(true_channel, np.int64))

    def result(self) -> LifterDepthResult:
        """Medians over the cells added (NaN when none was)."""
        if not self._errors:
            return LifterDepthResult(0, float("nan"), {})
        err, rel = np.concatenate(self._errors), np.concatenate(self._relative)
        truth, hit = np.concatenate(self._truth), np.concatenate(self._hit)
        per_class = {}
        for ch in np.unique(truth[truth >= 0]):
            sel = truth == ch
            per_class[OCC_CLASSES[int(ch) + 1]] = ClassDepth(int(sel.sum()), float(hit[sel].mean()),
                                                             float(np.median(err[sel])), float(np.median(rel[sel])))
        return LifterDepthResult(int(err.size), float(np.median(err)) if err.size else float("nan"), per_class)
