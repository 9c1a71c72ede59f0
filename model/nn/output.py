"""What the model returns: raw head outputs for the losses and decoded predictions for evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from torch import Tensor

from datatools.grid import GridSpec
from model.nn.detection import DetectionOutput
from model.nn.flow import FlowOutput
from model.nn.gaussians import GaussianSet
from model.nn.lifter import LiftOutput
from model.nn.map_head import MapOutput
from model.nn.motion import MotionOutput
from model.nn.planning import PlanOutput
from model.nn.temporal import TemporalState

__all__ = ["DecodedBoxes", "DecodedMap", "ModelOutput"]


@dataclass(frozen=True)
class DecodedBoxes:
    """Detections of every agent query (rank or threshold by ``scores``).

    Attributes:
        boxes: ``(B, Q, 7)`` ``[x, y, z, l, w, h, yaw]``, ego frame.
        velocity: ``(B, Q, 2)`` m/s.
        scores: ``(B, Q)`` best class probability; labels ``(B, Q)`` int64 index into DETECTION_CLASSES.
        futures: ``(B, Q, K, F, 2)`` absolute future xy per mode; future_probs ``(B, Q, K)``.
    """

    boxes: Tensor
    velocity: Tensor
    scores: Tensor
    labels: Tensor
    futures: Tensor
    future_probs: Tensor


@dataclass(frozen=True)
class DecodedMap:
    """Map elements of every map query.

    Attributes:
        polylines: ``(B, M, 20, 2)`` metres, ego frame; scores ``(B, M)``; labels ``(B, M)`` index into
            MAP_CLASSES.
    """

    polylines: Tensor
    scores: Tensor
    labels: Tensor


@dataclass(frozen=True)
class ModelOutput:
    """One forward pass.

    Attributes:
        gaussians: the final Gaussians (current ego frame; pruned in eval mode when configured).
        occ_log_probs: ``(B, X, Y, Z, 17)`` log class probabilities on ``grid`` (ids 1..16, empty).
        occupancy: ``(B, X, Y, Z)`` int64 predicted occupancy ids 1..17 on ``grid``.
        detection, map, motion, plan, flow: raw head outputs (``plan``: after reading the flowed
            Gaussians when ``heads.plan_from_future`` is on; ``flow``: conditioned on the first-pass
            plan when ``heads.flow_from_plan`` is on).
        boxes, map_elements: decoded detections (with agent futures) and map elements.
        waypoints: ``(B, F, 3)`` planned ``[x, y, yaw]``, current ego frame.
        future_current: ``F`` predicted future Gaussian sets ``r^{T+k}`` in the current ego frame.
        future_planned: the same moved into the planned future ego frames (what the future-scene
            loss splats).
        future_occupancy: ``(B, F, X, Y, Z)`` int64 predicted future occupancy ids in the current ego
            frame (4D forecasting); computed in eval mode only, None while training.
        state: temporal state to pass as ``prev_state`` for the next keyframe of the same scenes.
        grid: the prediction grid.
        lift: the lifter's per-cell depth and class predictions (None without a lifter).
        intermediate: while training with ``loss.occ_aux_weight``, the Gaussians before the first
            encoder block and after every block but the last (what the auxiliary occupancy loss
            splats); empty otherwise.
    """

    gaussians: GaussianSet
    occ_log_probs: Tensor
    occupancy: Tensor
    detection: DetectionOutput
    map: MapOutput
    motion: MotionOutput
    plan: PlanOutput
    flow: FlowOutput
    boxes: DecodedBoxes
    map_elements: DecodedMap
    waypoints: Tensor
    future_current: tuple[GaussianSet, ...]
    future_planned: tuple[GaussianSet, ...]
    future_occupancy: Optional[Tensor]
    state: TemporalState
    grid: GridSpec
    lift: Optional[LiftOutput] = None
    intermediate: tuple[GaussianSet, ...] = ()
