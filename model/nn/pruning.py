"""Inference-time Gaussian pruning by semantic confidence (the paper's pruning table).

A Gaussian's confidence is its largest semantic probability (softmax of its logits). Pruning a ratio
``r`` keeps the ``N - floor(r · N)`` most confident Gaussians of each sample, in their original order.
"""

from __future__ import annotations

import torch

from model.nn.gaussians import GaussianSet

__all__ = ["prune_gaussians", "semantic_confidence"]


def semantic_confidence(gs: GaussianSet) -> torch.Tensor:
    """``(B, N)`` the largest softmax probability of each Gaussian."""
    return gs.semantic_probs().max(dim=-1).values


def prune_gaussians(gs: GaussianSet, ratio: float) -> GaussianSet:
    """Drop the ``floor(ratio · N)`` least confident Gaussians per sample (``ratio`` in [0, 1))."""
    if not 0 <= ratio < 1:
        raise ValueError(f"prune ratio must lie in [0, 1), got {ratio}")
    n = gs.num
    keep = n - int(ratio * n)
    if keep == n:
        return gs
    idx = torch.topk(semantic_confidence(gs), keep, dim=1).indices.sort(dim=1).values
    return gs.select(idx)
