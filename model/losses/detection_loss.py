"""Detection loss: Hungarian matching (focal + L1 cost), focal classification and L1 box terms.

Box regression vector (ego frame): ``[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]``;
the matching cost uses its first 8 entries (BEVFormer's choice), the loss all 10 with the velocity
entries weighted by ``det_velocity_weight``. Per sample, both terms are divided by the number of
ground-truth boxes (at least 1); a sample with the detection flag but no box still gets the
classification term (every query is background).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from model.losses.focal import focal_cost, sigmoid_focal_loss
from model.losses.matching import hungarian_match
from model.nn.detection import DetectionOutput

__all__ = ["BoxMatch", "match_boxes", "detection_loss_sample", "box_targets", "token_heatmap_loss_sample"]


@dataclass(frozen=True)
class BoxMatch:
    """Assignment of one sample's agent queries to its valid ground-truth boxes.

    Attributes:
        query: ``(K,)`` int64 query indices.
        target: ``(K,)`` int64 indices into the batch's ``Nmax`` box slots.
        num_targets: valid boxes in the sample.
    """

    query: Tensor
    target: Tensor
    num_targets: int


def box_targets(boxes: Tensor, velocity: Tensor) -> Tensor:
    """``(M, 7)`` boxes and ``(M, 2)`` velocities -> ``(M, 10)`` regression targets."""
    size = boxes[:, 3:6].clamp_min(1e-3).log()
    return torch.cat([boxes[:, :3], size, torch.sin(boxes[:, 6:7]), torch.cos(boxes[:, 6:7]), velocity], dim=1)


def _pred_vector(det: DetectionOutput, b: int) -> Tensor:
    return torch.cat([det.centers[b], det.log_sizes[b], det.yaw_sincos[b], det.velocity[b]], dim=1)


def match_boxes(det: DetectionOutput, b: int, gt_boxes: Tensor, gt_velocity: Tensor, gt_labels: Tensor,
                valid: Tensor, cls_weight: float, box_weight: float, alpha: float, gamma: float) -> BoxMatch:
    """Hungarian assignment for sample ``b`` (``gt_*`` are that sample's ``(Nmax, ...)`` rows)."""
    slots = torch.nonzero(valid, as_tuple=False)[:, 0]
    if slots.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=valid.device)
        return BoxMatch(empty, empty, 0)
    with torch.no_grad():
        target = box_targets(gt_boxes[slots], gt_velocity[slots])
        pred = _pred_vector(det, b)
        cost = cls_weight * focal_cost(det.logits[b], gt_labels[slots], alpha, gamma) + \
            box_weight * torch.cdist(pred[:, :8], target[:, :8], p=1)
    q, t = hungarian_match(cost)
    return BoxMatch(q, slots[t], int(slots.numel()))


def detection_loss_sample(det: DetectionOutput, b: int, match: BoxMatch, gt_boxes: Tensor, gt_velocity: Tensor,
                          gt_labels: Tensor, velocity_weight: float, alpha: float, gamma: float) -> tuple[Tensor, Tensor]:
    """``(focal classification, L1 box)`` of sample ``b``, each divided by ``max(num boxes, 1)``."""
    logits = det.logits[b]
    cls_target = torch.zeros_like(logits)
    if match.query.numel():
        cls_target[match.query, gt_labels[match.target]] = 1.0
    norm = float(max(match.num_targets, 1))
    cls = sigmoid_focal_loss(logits, cls_target, alpha, gamma).sum() / norm
    if match.query.numel() == 0:
        return cls, logits.new_zeros(())
    pred = _pred_vector(det, b)[match.query]
    target = box_targets(gt_boxes[match.target], gt_velocity[match.target])
    code_w = pred.new_ones(10)
    code_w[8:] = velocity_weight
    box = ((pred - target).abs() * code_w).sum() / norm
    return cls, box




def token_heatmap_loss_sample(det: DetectionOutput, b: int, gt_boxes: Tensor, gt_labels: Tensor, valid: Tensor,
                              reach: float, alpha: float, gamma: float) -> Tensor:
    """Focal loss of sample ``b``'s BEV-token class logits, divided by ``max(positives, 1)``.

    The real token nearest (in x, y) to each valid box centre is positive for the box's class, if it
    lies within ``reach`` metres; every other (token, class) pair is negative.

    Args:
        det: a head output with ``token_logits`` (``heads.det_queries_from_tokens``).
        gt_boxes: ``(Nmax, 7)``; gt_labels: ``(Nmax,)`` detection classes; valid: ``(Nmax,)`` bool.
        reach: metres (the token spacing, about).
    """
    if det.token_logits is None:
        raise ValueError("the detection head has no token logits (heads.det_queries_from_tokens is off)")
    mask = det.token_mask[b]
    logits = det.token_logits[b][mask]
    target = torch.zeros_like(logits)
    slots = torch.nonzero(valid & (gt_labels >= 0), as_tuple=False)[:, 0]
    pos = 0
    if slots.numel() and logits.shape[0]:
        dist = torch.cdist(gt_boxes[slots, :2].float(), det.token_positions[b][mask][:, :2].float())   # (K, M)
        near, idx = dist.min(dim=1)
        ok = near <= reach
        target[idx[ok], gt_labels[slots][ok]] = 1.0
        pos = int(target.sum())
    return sigmoid_focal_loss(logits, target, alpha, gamma).sum() / float(max(pos, 1))
