"""From a splatted semantic field to per-voxel class probabilities: the empty-class rule.

The splatted field ``f`` has 16 channels (occupancy ids 1..16); its channel sum is the density
``ρ = Σ_i α_i g_i(x)`` because each Gaussian's semantic values are a softmax. The rule:

    P(occupied) = 1 - exp(-ρ),        P(empty) = exp(-ρ),
    P(class c)  = P(occupied) · f_c / ρ,

i.e. density acts like an optical depth: a voxel no Gaussian reaches is empty with probability 1,
a voxel covered by several opaque Gaussians is occupied with probability near 1, and the class is the
opacity-weighted mix of the covering Gaussians' semantics. ``ρ`` is floored at ``eps`` so the
logarithms stay finite (a voxel below the floor gets no gradient; nothing reaches it anyway). The
17 output channels are ids ``1..16, 17 (empty)``; the predicted id is ``argmax + 1``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from datatools.classes import OCC_EMPTY, SEMANTIC_CLASSES

__all__ = ["occupancy_log_probs", "occupancy_classes", "EMPTY_CHANNEL", "NUM_OCC_CHANNELS"]

EMPTY_CHANNEL = OCC_EMPTY - 1
"""Channel of the empty class (id 17) in the 17-channel outputs."""

NUM_OCC_CHANNELS = len(SEMANTIC_CLASSES) + 1
"""Output channels: the semantic classes, then empty."""


def occupancy_log_probs(field: Tensor, eps: float = 1e-4) -> Tensor:
    """Semantic field ``(..., 16)`` -> log class probabilities ``(..., 17)`` (ids 1..16, empty)."""
    pos = field.clamp_min(0)
    total = pos.sum(-1, keepdim=True)
    rho = total.clamp_min(eps)
    log_empty = -rho
    log_occupied = torch.log(-torch.expm1(-rho))
    sem = (pos + eps / field.shape[-1]) / (total + eps)      # sums to 1; uniform where nothing reaches
    return torch.cat([log_occupied + torch.log(sem), log_empty], dim=-1)


def occupancy_classes(log_probs: Tensor) -> Tensor:
    """``(..., 17)`` log-probabilities -> ``(...)`` int64 occupancy ids in 1..17."""
    return log_probs.argmax(dim=-1) + 1
