"""A padded set of tokens (sparse-neck outputs) for global cross-attention."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["TokenSet", "pad_tokens"]


@dataclass(frozen=True)
class TokenSet:
    """Tokens of each sample, padded to a common count.

    Attributes:
        features: ``(B, M, D)``.
        positions: ``(B, M, 3)`` metres, ego frame.
        mask: ``(B, M)`` bool, True for real tokens (every sample has at least one).
    """

    features: Tensor
    positions: Tensor
    mask: Tensor


def pad_tokens(features: Tensor, positions: Tensor, batch: Tensor, batch_size: int) -> TokenSet:
    """Flat ``(T, D)`` features, ``(T, 3)`` positions and ``(T,)`` batch ids -> :class:`TokenSet`.

    A sample with no token gets one zero token at the origin so attention stays defined.
    """
    counts = torch.bincount(batch, minlength=batch_size)
    m = max(int(counts.max()) if counts.numel() else 0, 1)
    order = torch.argsort(batch, stable=True)
    batch_sorted = batch[order]
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(batch.shape[0], device=batch.device) - starts[batch_sorted]
    feats = features.new_zeros(batch_size, m, features.shape[1])
    pos = positions.new_zeros(batch_size, m, 3)
    mask = torch.zeros(batch_size, m, dtype=torch.bool, device=batch.device)
    feats = feats.index_put((batch_sorted, slot), features[order])
    pos = pos.index_put((batch_sorted, slot), positions[order])
    mask = mask.index_put((batch_sorted, slot), torch.ones_like(slot, dtype=torch.bool))
    mask[:, 0] |= counts == 0
    return TokenSet(feats, pos, mask)
