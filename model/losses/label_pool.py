"""Pooling label grids to a coarser prediction grid (the ``tiny`` model predicts at 1 m).

Rule, per block of ``fx × fy × fz`` label voxels, counting only voxels inside the valid mask and not
ignore (0):

1. any occupied voxel (ids 1..16 or 255 unknown-class) -> the block is occupied: its class is the most
   frequent known class among them (ties -> the lower id), or 255 when none has a known class;
2. otherwise any empty voxel (17) -> empty;
3. otherwise ignore (0).

"Occupied wins" keeps thin structures (the ground layer, poles) that a plain majority would erase.
The pooled mask is True where any voxel of the block was valid. A factor of 1 returns the input.
"""

from __future__ import annotations

import torch
from torch import Tensor

from datatools.classes import OCC_EMPTY, OCC_NUM_CLASSES
from datatools.supervision import OCC_UNKNOWN

__all__ = ["pool_labels", "pool_factor"]

_UNKNOWN_BIN = OCC_NUM_CLASSES  # ids 0..17 take bins 0..17, 255 the bin after them


def pool_factor(label_shape: tuple[int, ...], pred_shape: tuple[int, ...]) -> tuple[int, int, int]:
    """Integer pooling factor per axis, or ValueError when the grids do not tile."""
    factors = []
    for lab, pred in zip(label_shape, pred_shape):
        if pred < 1 or lab % pred:
            raise ValueError(f"label grid {tuple(label_shape)} is not an integer multiple of the prediction "
                             f"grid {tuple(pred_shape)}")
        factors.append(lab // pred)
    return tuple(factors)  # type: ignore[return-value]


def pool_labels(labels: Tensor, valid: Tensor, factor: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
    """Pool ``(..., X, Y, Z)`` int64 labels and bool valid masks by ``factor``.

    Returns:
        ``(..., X/fx, Y/fy, Z/fz)`` int64 labels and bool mask, by the module's rule.
    """
    if tuple(factor) == (1, 1, 1):
        return labels, valid
    fx, fy, fz = factor
    *lead, x, y, z = labels.shape
    lab = torch.where(valid, labels, torch.zeros_like(labels))
    blocks = lab.reshape(*lead, x // fx, fx, y // fy, fy, z // fz, fz)
    nd = len(lead)
    perm = list(range(nd)) + [nd, nd + 2, nd + 4, nd + 1, nd + 3, nd + 5]
    blocks = blocks.permute(*perm).reshape(*lead, x // fx, y // fy, z // fz, fx * fy * fz)
    # Histogram of each block over 19 bins: ids 0..17 and 255 -> bin 18.
    bins = torch.where(blocks == OCC_UNKNOWN, torch.full_like(blocks, _UNKNOWN_BIN), blocks.clamp(0, OCC_EMPTY))
    hist = torch.zeros(*blocks.shape[:-1], _UNKNOWN_BIN + 1, dtype=torch.int32, device=labels.device)
    hist.scatter_add_(-1, bins, torch.ones_like(bins, dtype=torch.int32))
    known = hist[..., 1:OCC_EMPTY]
    best_count, best = known.max(dim=-1)          # first maximum: ties go to the lower id
    out = torch.zeros(best.shape, dtype=torch.int64, device=labels.device)
    out = torch.where(hist[..., OCC_EMPTY] > 0, torch.full_like(out, OCC_EMPTY), out)
    out = torch.where(hist[..., _UNKNOWN_BIN] > 0, torch.full_like(out, OCC_UNKNOWN), out)
    out = torch.where(best_count > 0, best.to(torch.int64) + 1, out)
    vblocks = valid.reshape(*lead, x // fx, fx, y // fy, fy, z // fz, fz).permute(*perm)
    pooled_valid = vblocks.reshape(*lead, x // fx, y // fy, z // fz, -1).any(-1)
    return out, pooled_valid
