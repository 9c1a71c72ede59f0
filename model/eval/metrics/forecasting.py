"""4D occupancy forecasting metrics (OccWorld's protocol): mIoU and IoU of the predicted future
occupancy at 1 s, 2 s and 3 s, and their mean.

Future step k (1-based) is 0.5·k s ahead, so 1 s / 2 s / 3 s are steps 2, 4, 6. Both the prediction
and the ground truth live in the CURRENT keyframe's ego frame (the label store resamples future
occupancy into it). The per-horizon numbers follow the occupancy rules of
:mod:`model.eval.metrics.occupancy` (counts summed over the dataset, 0 ignored, 255 geometry only); a
sample counts at a horizon only when its future label at that step is valid. The mean is taken over
the three horizons.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.eval.metrics.occupancy import OccupancyAccumulator

__all__ = ["FORECAST_HORIZONS_S", "ForecastResult", "ForecastAccumulator"]

FORECAST_HORIZONS_S: tuple[int, ...] = (1, 2, 3)
"""Horizons in seconds; horizon N reads future step 2N (1-based), index 2N - 1."""


@dataclass(frozen=True)
class ForecastResult:
    """Forecasting metrics; dict keys ``"1s"``, ``"2s"``, ``"3s"``, ``"mean"``; fractions in [0, 1].

    Attributes:
        miou, iou: per horizon and their mean.
        num_samples: samples with a valid future label per horizon.
    """

    miou: dict[str, float]
    iou: dict[str, float]
    num_samples: dict[str, int]

    def to_dict(self) -> dict:
        return {"miou": self.miou, "iou": self.iou, "num_samples": self.num_samples}


@dataclass
class ForecastAccumulator:
    """One occupancy accumulator per horizon."""

    per_horizon: dict[int, OccupancyAccumulator] = field(
        default_factory=lambda: {h: OccupancyAccumulator() for h in FORECAST_HORIZONS_S})
    counts: dict[int, int] = field(default_factory=lambda: dict.fromkeys(FORECAST_HORIZONS_S, 0))

    def add(self, pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> None:
        """Add one sample.

        Args:
            pred: ``(F, X, Y, Z)`` int predicted labels (0..17) at future steps 1..F, current ego frame.
            gt: ``(F, X, Y, Z)`` int GT labels, same frame.
            valid: ``(F,)`` bool, which future GT steps exist.
        """
        valid = np.asarray(valid, bool)
        for h in FORECAST_HORIZONS_S:
            k = 2 * h - 1
            if k < len(valid) and valid[k]:
                self.per_horizon[h].add(pred[k], gt[k])
                self.counts[h] += 1

    def result(self) -> ForecastResult:
        """Metrics over everything added so far (NaN at horizons without samples)."""
        res = {h: self.per_horizon[h].result() for h in FORECAST_HORIZONS_S}
        miou = {f"{h}s": res[h].miou if self.counts[h] else float("nan") for h in FORECAST_HORIZONS_S}
        iou = {f"{h}s": res[h].iou if self.counts[h] else float("nan") for h in FORECAST_HORIZONS_S}
        miou["mean"] = float(np.mean([miou[f"{h}s"] for h in FORECAST_HORIZONS_S]))
        iou["mean"] = float(np.mean([iou[f"{h}s"] for h in FORECAST_HORIZONS_S]))
        return ForecastResult(miou=miou, iou=iou, num_samples={f"{h}s": self.counts[h] for h in FORECAST_HORIZONS_S})
