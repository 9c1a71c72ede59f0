"""One pass of a model over the evaluated samples: its metric accumulators and their results.

The evaluation runs the checkpoint once on the real samples and, for the camera ablation
(:mod:`model.eval.ablation`), once more on each ablated copy of them; every pass is scored by one
:class:`PassScores`, so the model row and the ablation rows come from the same code.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from datatools.grid import GridSpec
from model.data.packed import PackedBatch
from model.eval.metrics.detection import (
    DetectionPrediction,
    DetectionResult,
    evaluate_detection_from_arrays,
    evaluate_detection_with_dataroot,
)
from model.eval.metrics.forecasting import ForecastAccumulator, ForecastResult
from model.eval.metrics.lifter_depth import LifterDepthAccumulator, LifterDepthResult
from model.eval.metrics.map_ap import MapAPAccumulator, MapAPResult
from model.eval.metrics.occupancy import OccupancyAccumulator, OccupancyResult
from model.eval.metrics.planning import BevGrid, PlanningAccumulator, PlanningResult
from model.losses.depth_loss import nearest_cell_points
from model.losses.label_pool import pool_factor
from model.nn.lifter import LiftOutput
from model.nn.output import ModelOutput
from shards.sample import ShardSample

__all__ = ["PassMetrics", "PassScores", "upsample_labels"]


def upsample_labels(pred: np.ndarray, label_shape: tuple[int, int, int]) -> np.ndarray:
    """Predicted ids on a coarse grid ``(..., X', Y', Z')`` -> the label grid ``(..., X, Y, Z)`` by block repeat."""
    f = pool_factor(tuple(label_shape), tuple(pred.shape[-3:]))
    out = pred
    for axis, k in zip((-3, -2, -1), f):
        if k > 1:
            out = np.repeat(out, k, axis=axis)
    return out


@dataclass(frozen=True)
class PassMetrics:
    """Every metric of one pass (None where no sample had the labels).

    Attributes:
        planning, occupancy_all, occupancy_camera, forecasting, detection, map: the results.
        counts: samples that had each metric's labels.
        lifter_depth: the lifter's depth and class against LiDAR (a model with a lifter, on samples
            with ``camera_depth``; :mod:`model.eval.metrics.lifter_depth`).
    """

    planning: Optional[PlanningResult]
    occupancy_all: Optional[OccupancyResult]
    occupancy_camera: Optional[OccupancyResult]
    forecasting: Optional[ForecastResult]
    detection: Optional[DetectionResult]
    map: Optional[MapAPResult]
    counts: dict[str, int]
    lifter_depth: Optional[LifterDepthResult] = None

    def to_dict(self) -> dict:
        def d(x):
            return None if x is None else x.to_dict()

        return {"counts": self.counts, "planning": d(self.planning),
                "occupancy": {"all": d(self.occupancy_all), "camera_mask": d(self.occupancy_camera)},
                "forecasting": d(self.forecasting), "detection": d(self.detection), "map": d(self.map),
                "lifter_depth": d(self.lifter_depth)}


class PassScores:
    """One pass's metric accumulators over the evaluated samples, each fed the samples that have
    its labels, and the counts of those samples."""

    def __init__(self, label_grid: GridSpec) -> None:
        self.grid = label_grid
        self.planning = PlanningAccumulator(bev=BevGrid.from_grid(label_grid))
        self.occ_all, self.occ_cam = OccupancyAccumulator(), OccupancyAccumulator()
        self.forecast, self.map = ForecastAccumulator(), MapAPAccumulator()
        self.det_pred: dict[str, DetectionPrediction] = {}
        self.det_gt: dict[str, DetectionPrediction] = {}
        self.det_pts: dict[str, np.ndarray] = {}
        self.lifter = LifterDepthAccumulator()
        self.counts = dict.fromkeys(("planning", "collision", "occupancy", "camera_mask", "future_occupancy",
                                     "detection", "map", "camera_depth"), 0)

    def add(self, sample: ShardSample, packed: PackedBatch, out: ModelOutput, obstacles: Optional[np.ndarray]) -> None:
        """One sample (batch of one): its packed labels and the model's output on it."""
        sup, counts, token = sample.supervision, self.counts, sample.meta.token
        if sup.planning:
            counts["planning"] += 1
            counts["collision"] += obstacles is not None
            self.planning.add(out.waypoints[0].cpu().numpy(), packed.ego_future[0].numpy(),
                              packed.ego_future_mask[0].numpy(), obstacles)
        if sup.occupancy:
            counts["occupancy"] += 1
            pred = upsample_labels(out.occupancy[0].cpu().numpy(), self.grid.shape)
            gt = packed.occ_semantics[0].numpy()
            self.occ_all.add(pred, gt)
            if sup.mask_camera:
                counts["camera_mask"] += 1
                self.occ_cam.add(pred, gt, packed.mask_camera[0].numpy())
        if sup.future_occupancy and out.future_occupancy is not None:
            counts["future_occupancy"] += 1
            fut = upsample_labels(out.future_occupancy[0].cpu().numpy(), self.grid.shape)
            self.forecast.add(fut, packed.future_semantics[0].numpy(), packed.future_valid[0].numpy())
        if sup.detection:
            counts["detection"] += 1
            b, ag = out.boxes, sample.agents
            self.det_pred[token] = DetectionPrediction(b.boxes[0].cpu().numpy(), b.velocity[0].cpu().numpy(),
                                                       b.labels[0].cpu().numpy(), b.scores[0].cpu().numpy())
            self.det_gt[token] = DetectionPrediction(ag.boxes, np.nan_to_num(ag.velocity), ag.det_label,
                                                     np.ones(len(ag.det_label)))
            self.det_pts[token] = ag.num_lidar_pts
        if sup.map and sample.map is not None:
            counts["map"] += 1
            m = out.map_elements
            self.map.add(m.polylines[0].cpu().numpy(), m.labels[0].cpu().numpy(), m.scores[0].cpu().numpy(),
                         sample.map.polylines, sample.map.labels)
        if sup.camera_depth and out.lift is not None:
            counts["camera_depth"] += 1
            self.add_lifter(packed, out.lift)

    def add_lifter(self, packed: PackedBatch, lift: LiftOutput) -> None:
        """The lifter's expected depth and class at each of the sample's cells that hold a LiDAR point."""
        cams, _, h, w = lift.semantic_logits.shape[1:]
        near = nearest_cell_points(packed.depth_points[0], packed.depth_camera[0], packed.depth_semantics[0],
                                   (h, w), lift.stride, cams)
        cell = near.cell.to(lift.depth.device)
        depth = lift.depth[0].reshape(-1)[cell]
        channel = lift.semantic_logits[0].permute(0, 2, 3, 1).reshape(cams * h * w, -1)[cell].argmax(-1)
        self.lifter.add(depth.cpu().numpy(), near.depth.numpy(), channel.cpu().numpy(), near.semantics.numpy())

    def _detection(self, dataroot: Optional[Path], version: Optional[str]) -> Optional[DetectionResult]:
        """The devkit's detection metrics: against the dataroot's annotations when there is one, else
        against the shards' boxes."""
        if not self.det_pred:
            return None
        if dataroot is None:
            return evaluate_detection_from_arrays(self.det_pred, self.det_gt, self.det_pts)
        # The devkit prints and draws progress bars while it loads; keep the report clean.
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            return evaluate_detection_with_dataroot(self.det_pred, dataroot, version)

    def result(self, dataroot: Optional[Path] = None, version: Optional[str] = None) -> PassMetrics:
        """Every metric over the samples added (detection through ``dataroot`` / ``version`` when given)."""
        counts = self.counts
        return PassMetrics(
            planning=self.planning.result() if counts["planning"] else None,
            occupancy_all=self.occ_all.result() if counts["occupancy"] else None,
            occupancy_camera=self.occ_cam.result() if counts["camera_mask"] else None,
            forecasting=self.forecast.result() if counts["future_occupancy"] else None,
            detection=self._detection(dataroot, version), map=self.map.result() if counts["map"] else None,
            counts=dict(counts), lifter_depth=self.lifter.result() if counts["camera_depth"] else None)
