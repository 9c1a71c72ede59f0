"""Planning trajectory loss (GenAD's planning regression): L1 on waypoints over valid steps.

``J_tra = mean_k |xy_k - xŷ_k|_1 / 2 + plan_yaw_weight · mean_k |wrap(yaw_k - yaŵ_k)|`` over the steps
the sample's ``ego_future_mask`` marks valid. (GenAD's generative KL term belongs to its VAE planner,
which GaussianAD does not use.)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["planning_loss_sample", "wrap_angle"]


def wrap_angle(a: Tensor) -> Tensor:
    """Angles -> [-π, π)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def planning_loss_sample(pred: Tensor, target: Tensor, mask: Tensor, yaw_weight: float) -> Tensor:
    """Args: ``pred``, ``target`` ``(F, 3)`` ``[x, y, yaw]``; ``mask`` ``(F,)`` bool with a True entry."""
    m = mask.to(pred.dtype)
    n = m.sum().clamp_min(1)
    xy = ((pred[:, :2] - target[:, :2]).abs().sum(-1) * m).sum() / (2 * n)
    yaw = (wrap_angle(pred[:, 2] - target[:, 2]).abs() * m).sum() / n
    return xy + yaw_weight * yaw
