"""Sigmoid focal loss (Lin et al. 2017) and its matching cost."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = ["sigmoid_focal_loss", "focal_cost"]


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise focal loss; ``logits`` and ``targets`` (0/1 floats) of the same shape."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * (1 - p_t).pow(gamma) * ce


def focal_cost(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """``(Q, C)`` logits, ``(M,)`` labels -> ``(Q, M)`` classification cost (DETR-style focal cost)."""
    p = torch.sigmoid(logits[:, labels])
    pos = alpha * (1 - p).pow(gamma) * (-(p + 1e-8).log())
    neg = (1 - alpha) * p.pow(gamma) * (-(1 - p + 1e-8).log())
    return pos - neg
