"""Voxelizing point-like sets (Gaussian means) into spconv sites, with a fixed duplicate rule.

Duplicate rule: points of one sample that fall into the same voxel share one sparse site whose input
feature is the **mean** of their features; after the sparse convolutions every point reads back its
site's output feature. Points outside the spatial shape are dropped (``inverse = -1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SparseSites", "voxelize_sites", "scatter_mean", "gather_sites"]


@dataclass(frozen=True)
class SparseSites:
    """Unique sparse sites of a batch of points.

    Attributes:
        indices: ``(M, 1 + ndim)`` int32 ``[batch, c_0, ..., c_ndim-1]`` (spconv's layout).
        inverse: ``(P,)`` int64 site of each input point, -1 when dropped.
        counts: ``(M,)`` points per site.
        spatial_shape: grid shape of the ``ndim`` coordinates.
        batch_size: samples.
    """

    indices: Tensor
    inverse: Tensor
    counts: Tensor
    spatial_shape: tuple[int, ...]
    batch_size: int


def voxelize_sites(coords: Tensor, batch: Tensor, spatial_shape: tuple[int, ...], batch_size: int) -> SparseSites:
    """Integer coordinates ``(P, ndim)`` and batch ids ``(P,)`` -> unique sites.

    Coordinates outside ``[0, spatial_shape)`` are dropped.
    """
    shape = torch.tensor(spatial_shape, device=coords.device, dtype=torch.int64)
    keep = ((coords >= 0) & (coords < shape)).all(dim=1)
    key = batch.to(torch.int64)
    for a in range(coords.shape[1]):
        key = key * int(spatial_shape[a]) + coords[:, a].clamp(0, int(spatial_shape[a]) - 1)
    key = torch.where(keep, key, torch.full_like(key, -1))
    uniq, inv = torch.unique(key, return_inverse=True)
    has_dropped = bool((uniq[:1] < 0).any()) if uniq.numel() else False
    if has_dropped:
        uniq = uniq[1:]
        inv = inv - 1
    inv = torch.where(keep, inv, torch.full_like(inv, -1))
    rem = uniq.clone()
    cols = []
    for a in range(coords.shape[1] - 1, -1, -1):
        cols.append(rem % int(spatial_shape[a]))
        rem = rem // int(spatial_shape[a])
    cols.append(rem)
    indices = torch.stack(cols[::-1], dim=1).to(torch.int32)
    counts = torch.bincount(inv[keep], minlength=uniq.shape[0])
    return SparseSites(indices.contiguous(), inv, counts, tuple(int(s) for s in spatial_shape), batch_size)


def scatter_mean(features: Tensor, sites: SparseSites) -> Tensor:
    """``(P, D)`` point features -> ``(M, D)`` per-site mean (the duplicate rule)."""
    keep = sites.inverse >= 0
    out = features.new_zeros(sites.indices.shape[0], features.shape[1])
    out.index_add_(0, sites.inverse[keep], features[keep])
    return out / sites.counts.clamp_min(1).to(features.dtype)[:, None]


def gather_sites(site_features: Tensor, sites: SparseSites) -> Tensor:
    """``(M, D)`` site features -> ``(P, D)`` per point (zeros for dropped points)."""
    keep = (sites.inverse >= 0).to(site_features.dtype)[:, None]
    return site_features[sites.inverse.clamp_min(0)] * keep
