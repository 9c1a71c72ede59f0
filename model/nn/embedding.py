"""Learned embeddings of positions and of Gaussian properties (inputs to attention and refinement)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.nn.gaussians import NUM_SEMANTIC_CLASSES, GaussianSet

__all__ = ["PointEmbed", "GaussianEmbed", "normalize_points"]


def normalize_points(points: Tensor, grid: GridSpec) -> Tensor:
    """Metres ``(..., 3)`` in the grid frame -> ``(..., 3)`` in [0, 1] over the grid range."""
    lo = points.new_tensor(grid.range_min)
    hi = points.new_tensor(grid.range_max)
    return (points - lo) / (hi - lo)


class PointEmbed(nn.Module):
    """``(..., 3)`` metres -> ``(..., D)``: a two-layer MLP on the grid-normalised coordinates."""

    def __init__(self, dim: int, grid: GridSpec) -> None:
        super().__init__()
        self.grid = grid
        self.mlp = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim), nn.LayerNorm(dim))

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(normalize_points(points, self.grid))


class GaussianEmbed(nn.Module):
    """A Gaussian's properties -> ``(B, N, D)``: MLP over [normalised mean, log scale, rotation,
    opacity, semantic probabilities]."""

    def __init__(self, dim: int, grid: GridSpec) -> None:
        super().__init__()
        self.grid = grid
        width = 3 + 3 + 4 + 1 + NUM_SEMANTIC_CLASSES
        self.mlp = nn.Sequential(nn.Linear(width, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                 nn.LayerNorm(dim))

    def forward(self, gs: GaussianSet) -> Tensor:
        x = torch.cat([normalize_points(gs.means, self.grid), gs.scales.clamp_min(1e-6).log(), gs.rotations,
                       gs.opacities[..., None], gs.semantic_probs()], dim=-1)
        return self.mlp(x)
