"""Vector-map loss (MapTR style): Hungarian matching with a permutation-invariant point cost.

A ground-truth polyline is *closed* (a polygon such as a pedestrian crossing) when its first and last
points coincide within 1 cm; its equivalent point orders are the cyclic shifts of its ``P - 1``
distinct points in both directions (closed again by repeating the first). An open polyline has two
orders: forward and reversed. The point cost/loss of a (prediction, target) pair is the smallest,
over the target's orders, mean L1 distance in map-patch-normalised coordinates. Classification is
focal over the three map classes. Per sample, both terms are divided by the number of targets.
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.losses.focal import focal_cost, sigmoid_focal_loss
from model.losses.matching import hungarian_match
from model.nn.map_head import MapOutput

__all__ = ["polyline_orders", "map_loss_sample"]


def polyline_orders(points: Tensor, closed_tol: float = 0.01) -> Tensor:
    """``(M, P, 2)`` polylines (m) -> ``(M, 2 (P - 1), P, 2)`` equivalent point orders.

    Open polylines fill the slots with their two orders repeated, so a min over the slots is exact.
    """
    m, p, _ = points.shape
    k = 2 * (p - 1)
    closed = (points[:, 0] - points[:, -1]).norm(dim=-1) <= closed_tol
    ring = points[:, :-1]                                                             # (M, P-1, 2)
    shifts = torch.arange(p - 1, device=points.device)
    idx = (shifts[:, None] + torch.arange(p - 1, device=points.device)[None]) % (p - 1)  # (P-1, P-1)
    fwd = ring[:, idx]                                                                # (M, P-1, P-1, 2)
    fwd = torch.cat([fwd, fwd[:, :, :1]], dim=2)                                      # close the ring
    rev = fwd.flip(2)
    closed_orders = torch.cat([fwd, rev], dim=1)                                      # (M, 2(P-1), P, 2)
    open_orders = torch.stack([points, points.flip(1)], dim=1).repeat(1, p - 1, 1, 1)  # (M, 2(P-1), P, 2)
    return torch.where(closed[:, None, None, None], closed_orders, open_orders)[:, :k]


def _point_cost(pred: Tensor, orders: Tensor) -> Tensor:
    """``(Q, P, 2)`` and ``(M, K, P, 2)`` -> ``(Q, M)`` min over orders of mean L1, and argmin."""
    diff = (pred[:, None, None] - orders[None]).abs().mean(dim=(-1, -2))              # (Q, M, K)
    return diff.min(dim=-1)


def map_loss_sample(out: MapOutput, b: int, polylines: Tensor, labels: Tensor, valid: Tensor,
                    map_range: tuple[float, float, float, float], cls_weight: float, pts_weight: float,
                    alpha: float, gamma: float) -> tuple[Tensor, Tensor, int]:
    """``(focal classification, point loss, number of targets)`` of sample ``b``.

    Args:
        polylines: ``(Mmax, P, 2)`` metres; labels ``(Mmax,)``; valid ``(Mmax,)`` bool.
    """
    slots = torch.nonzero(valid & (labels >= 0), as_tuple=False)[:, 0]
    logits = out.logits[b]
    cls_target = torch.zeros_like(logits)
    if slots.numel() == 0:
        return sigmoid_focal_loss(logits, cls_target, alpha, gamma).sum(), logits.new_zeros(()), 0
    lo = polylines.new_tensor(map_range[:2])
    hi = polylines.new_tensor(map_range[2:])
    orders = polyline_orders(polylines[slots])
    orders_unit = (orders - lo) / (hi - lo)
    pred = out.points_unit[b]
    with torch.no_grad():
        cost_pts, _ = _point_cost(pred, orders_unit)
        cost = cls_weight * focal_cost(logits, labels[slots], alpha, gamma) + pts_weight * cost_pts
    q, t = hungarian_match(cost)
    cls_target[q, labels[slots][t]] = 1.0
    norm = float(slots.numel())
    cls = sigmoid_focal_loss(logits, cls_target, alpha, gamma).sum() / norm
    matched_cost, _ = _point_cost(pred[q], orders_unit[t])
    pts = matched_cost.diagonal().sum() / norm
    return cls, pts, int(slots.numel())
