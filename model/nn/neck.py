"""Sparse perception neck (VoxelNeXt style): sparse 3D CNN over the Gaussians + sparse max-pooling.

The Gaussians are voxelized at ``neck_voxel_size`` (duplicates merged by mean, see
:mod:`model.nn.sparse_voxels`); each input feature is a projection of [Gaussian feature, semantic
probabilities, opacity]. Two stages of (submanifold conv, strided sparse conv) bring the grid to
stride 4, a final submanifold conv follows, and a sparse max-pool over the whole height collapses
each occupied (x, y) column into one BEV token. Detection and map queries attend to these tokens.
"""

from __future__ import annotations

import torch
from torch import nn

from datatools.grid import GridSpec
from model.nn.gaussians import NUM_SEMANTIC_CLASSES, GaussianSet
from model.nn.sparse_voxels import scatter_mean, voxelize_sites
from model.nn.spconv_compat import spconv
from model.nn.tokens import TokenSet, pad_tokens

__all__ = ["SparseNeck"]


class SparseNeck(nn.Module):
    """:class:`GaussianSet` -> BEV :class:`TokenSet` (positions at the stride-4 column centres)."""

    def __init__(self, dim: int, grid: GridSpec, voxel_size: float) -> None:
        super().__init__()
        self.grid, self.voxel_size = grid, voxel_size
        extent = [hi - lo for lo, hi in zip(grid.range_min, grid.range_max)]
        self.spatial_shape = tuple(max(1, int(round(e / voxel_size))) for e in extent)
        self.input_proj = nn.Linear(dim + NUM_SEMANTIC_CLASSES + 1, dim)
        self.net = spconv.SparseSequential(
            spconv.SubMConv3d(dim, dim, 3, padding=1, bias=False, indice_key="s1"), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            spconv.SparseConv3d(dim, dim, 3, stride=2, padding=1, bias=False), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            spconv.SubMConv3d(dim, dim, 3, padding=1, bias=False, indice_key="s2"), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            spconv.SparseConv3d(dim, dim, 3, stride=2, padding=1, bias=False), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            spconv.SubMConv3d(dim, dim, 3, padding=1, bias=False, indice_key="s4"), nn.LayerNorm(dim), nn.ReLU(inplace=True),
        )
        self.z_after = self.spatial_shape[2]
        for _ in range(2):
            self.z_after = (self.z_after + 2 - 3) // 2 + 1
        self.pool = spconv.SparseMaxPool3d((1, 1, self.z_after), (1, 1, self.z_after))

    def forward(self, gs: GaussianSet) -> TokenSet:
        b, n, _ = gs.means.shape
        lo = gs.means.new_tensor(self.grid.range_min)
        coords = torch.floor((gs.means.detach() - lo) / self.voxel_size).to(torch.int64).reshape(b * n, 3)
        batch = torch.arange(b, device=gs.means.device).repeat_interleave(n)
        sites = voxelize_sites(coords, batch, self.spatial_shape, b)
        x = torch.cat([gs.features, gs.semantic_probs(), gs.opacities[..., None]], dim=-1)
        x = self.input_proj(x.reshape(b * n, -1))
        st = spconv.SparseConvTensor(scatter_mean(x, sites), sites.indices, list(self.spatial_shape), b)
        st = self.pool(self.net(st))
        idx = st.indices.to(torch.int64)
        # Output j of the two stride-2 convs (kernel 3, padding 1) is centred on input voxel 4j.
        v = self.voxel_size
        cx = self.grid.range_min[0] + (4 * idx[:, 1].to(x.dtype) + 0.5) * v
        cy = self.grid.range_min[1] + (4 * idx[:, 2].to(x.dtype) + 0.5) * v
        cz = torch.full_like(cx, 0.5 * (self.grid.range_min[2] + self.grid.range_max[2]))
        return pad_tokens(st.features, torch.stack([cx, cy, cz], dim=-1), idx[:, 0], b)

    def extra_repr(self) -> str:
        return f"voxel={self.voxel_size} m, shape={self.spatial_shape}, height after stride 4={self.z_after}"


