"""The Gaussian encoder block: sparse-conv self-encoding, deformable image cross-attention, refinement.

One block (repeated ``encoder.num_blocks`` times)::

    f = norm(f + SelfEncoding(f + e))          # spconv over voxelized means
    f = norm(f + CrossAttention(f, e, G, images))
    f = norm(f + FFN(f))
    G = Refinement(G, f + e)                    # bounded mean delta, residual property updates

with ``e = GaussianEmbed(G)`` recomputed from the current Gaussians ``G`` at every block.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.config import EncoderConfig
from model.nn.gaussians import NUM_SEMANTIC_CLASSES, GaussianSet
from model.nn.quaternion import full_precision, normalize_quaternion
from model.nn.sparse_voxels import gather_sites, scatter_mean, voxelize_sites
from model.nn.spconv_compat import spconv

__all__ = ["SparseSelfEncoding", "project_points", "DeformableCrossAttention", "GaussianRefinement", "EncoderBlock", "FFN"]


class FFN(nn.Module):
    """Two-layer MLP with ReLU and dropout: ``(..., D) -> (..., D)``."""

    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(hidden, dim), nn.Dropout(dropout))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class SparseSelfEncoding(nn.Module):
    """Interactions between nearby Gaussians by submanifold 3D sparse convolutions.

    Means are voxelized at ``voxel_size`` over the grid range; Gaussians sharing a voxel are merged by
    the mean of their features (:mod:`model.nn.sparse_voxels`), each reads its voxel's output back.
    Shapes: ``(B, N, D)`` features and ``(B, N, 3)`` means (m) -> ``(B, N, D)``.
    """

    def __init__(self, dim: int, grid: GridSpec, voxel_size: float, num_layers: int) -> None:
        super().__init__()
        self.grid = grid
        self.voxel_size = voxel_size
        extent = [hi - lo for lo, hi in zip(grid.range_min, grid.range_max)]
        self.spatial_shape = tuple(max(1, int(round(e / voxel_size))) for e in extent)
        self.convs = nn.ModuleList([spconv.SubMConv3d(dim, dim, 3, padding=1, bias=False) for _ in range(num_layers)])
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(num_layers)])

    def forward(self, features: Tensor, means: Tensor) -> Tensor:
        b, n, d = features.shape
        lo = means.new_tensor(self.grid.range_min)
        coords = torch.floor((means.detach() - lo) / self.voxel_size).to(torch.int64).reshape(b * n, 3)
        batch = torch.arange(b, device=means.device).repeat_interleave(n)
        sites = voxelize_sites(coords, batch, self.spatial_shape, b)
        x = scatter_mean(features.reshape(b * n, d), sites)
        st = spconv.SparseConvTensor(x, sites.indices, list(self.spatial_shape), b)
        for conv, norm in zip(self.convs, self.norms):
            st = conv(st)
            st = st.replace_feature(torch.relu(norm(st.features)))
        return gather_sites(st.features, sites).reshape(b, n, d)


def project_points(points: Tensor, img_from_ego: Tensor) -> tuple[Tensor, Tensor]:
    """Ego-frame points into every camera, in float32 whatever the autocast state.

    Args:
        points: ``(B, M, 3)`` metres, ego frame.
        img_from_ego: ``(B, C, 4, 4)`` pixel-from-ego projections.
    Returns:
        ``uv`` ``(B, C, M, 2)`` pixels (column, row; meaningful where ``depth > 0``) and ``depth``
        ``(B, C, M)`` metres along the optical axis, both float32.
    """
    with full_precision(points):
        pts = points.float()
        homog = torch.cat([pts, torch.ones_like(pts[..., :1])], dim=-1)
        cam = torch.einsum("bcij,bpj->bcpi", img_from_ego.float(), homog)              # (B, C, M, 4)
        depth = cam[..., 2]
        return cam[..., :2] / depth.clamp_min(1e-5)[..., None], depth


class DeformableCrossAttention(nn.Module):
    """Deformable image cross-attention from Gaussians to multi-camera, multi-level image features.

    Key points per Gaussian: the mean, six fixed points at ``±fixed_scale · σ`` on its local axes,
    and ``num_learnable`` points at ``tanh(Linear(q)) · range · σ`` in its local frame, all rotated by
    the Gaussian's rotation. Each point is projected into every camera with ``img_from_ego``; a
    projection is valid when in front of the camera (depth > 0.1 m) and inside the image. Every
    FPN level is sampled bilinearly at valid projections. Attention weights are a softmax over
    camera × level × point, per channel group, with invalid projections masked out (a Gaussian seen by
    no camera gets a zero update). Only valid projections are sampled: per image, the valid ones are
    packed, sampled with one ``grid_sample`` per level and scattered back with ``index_add``.
    """

    def __init__(self, dim: int, cfg: EncoderConfig, num_cameras: int, num_levels: int) -> None:
        super().__init__()
        self.dim, self.groups = dim, cfg.num_groups
        self.num_cameras, self.num_levels = num_cameras, num_levels
        fixed = torch.zeros(7, 3)
        for a in range(3):
            fixed[1 + 2 * a, a] = cfg.fixed_point_scale
            fixed[2 + 2 * a, a] = -cfg.fixed_point_scale
        self.register_buffer("fixed_offsets", fixed, persistent=False)
        self.num_learnable = cfg.num_learnable_points
        self.learn_range = cfg.learnable_point_range
        self.num_points = 7 + self.num_learnable
        self.offset_proj = nn.Linear(dim, 3 * self.num_learnable) if self.num_learnable else None
        self.weight_proj = nn.Linear(dim, self.groups * num_cameras * num_levels * self.num_points)
        self.output_proj = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(cfg.dropout)
        if self.offset_proj is not None:
            nn.init.zeros_(self.offset_proj.weight)
            nn.init.uniform_(self.offset_proj.bias, -0.5, 0.5)
        nn.init.zeros_(self.weight_proj.weight)
        nn.init.zeros_(self.weight_proj.bias)

    def key_points(self, q: Tensor, gs: GaussianSet) -> Tensor:
        """``(B, N, P, 3)`` float32 key points (m, ego frame) of each Gaussian."""
        b, n, _ = q.shape
        learned = None
        if self.offset_proj is not None:
            learned = torch.tanh(self.offset_proj(q).float()).reshape(b, n, self.num_learnable, 3) * self.learn_range
        with full_precision(q):
            local = self.fixed_offsets.float()[None, None].expand(b, n, 7, 3)
            if learned is not None:
                local = torch.cat([local, learned], dim=2)
            local = local * gs.scales.float()[:, :, None, :]
            return gs.means.float()[:, :, None, :] + torch.einsum("bnij,bnpj->bnpi", gs.rotation_matrices(), local)

    def forward(self, features: Tensor, embed: Tensor, gs: GaussianSet, mlvl_feats: list[Tensor],
                img_from_ego: Tensor, image_hw: tuple[int, int]) -> Tensor:
        """Args:
            features, embed: ``(B, N, D)``.
            gs: current Gaussians (ego frame).
            mlvl_feats: per level ``(B * C, D, h_l, w_l)``, camera-major within a sample.
            img_from_ego: ``(B, C, 4, 4)``.
            image_hw: ``(H, W)`` pixels of the input images.
        Returns:
            ``(B, N, D)`` update (before the residual).
        """
        b, n, d = features.shape
        cams, levels, p, g = self.num_cameras, self.num_levels, self.num_points, self.groups
        h_img, w_img = image_hw
        q = features + embed
        pts = self.key_points(q, gs)                                                   # (B, N, P, 3)
        uv, depth = project_points(pts.reshape(b, n * p, 3), img_from_ego)              # (B, C, NP, 2), (B, C, NP)
        valid = (depth > 0.1) & (uv[..., 0] >= -0.5) & (uv[..., 0] < w_img - 0.5) & \
                (uv[..., 1] >= -0.5) & (uv[..., 1] < h_img - 0.5)                         # (B, C, NP)
        logits = self.weight_proj(q).reshape(b, n, g, cams, levels, p)
        vmask = valid.reshape(b, cams, n, p).permute(0, 2, 1, 3)[:, :, None, :, None, :]
        # Finite fill instead of -inf: a Gaussian no camera sees then gets uniform weights times a
        # zero mask, with finite gradients (an all -inf softmax would give NaN).
        logits = logits.masked_fill(~vmask, -1e4)
        weights = torch.softmax(logits.reshape(b, n, g, -1), dim=-1).reshape(logits.shape) * vmask
        # Pack each image's valid projections first.
        bc = b * cams
        flat_valid = valid.reshape(bc, n * p)
        counts = flat_valid.sum(dim=1)
        nmax = int(counts.max()) if counts.numel() else 0
        if nmax == 0:
            return self.output_proj(features.new_zeros(b, n, d)) + 0.0 * weights.sum()
        order = torch.argsort((~flat_valid).to(torch.int8), dim=1, stable=True)[:, :nmax]   # (BC, nmax)
        pad = torch.arange(nmax, device=q.device)[None] >= counts[:, None]
        uv_sel = uv.reshape(bc, n * p, 2).gather(1, order[..., None].expand(-1, -1, 2))
        grid = torch.stack([(2 * uv_sel[..., 0] + 1) / w_img - 1, (2 * uv_sel[..., 1] + 1) / h_img - 1], dim=-1)
        grid = torch.where(pad[..., None], torch.full_like(grid, -2.0), grid)[:, :, None, :]   # (BC, nmax, 1, 2)
        w_img_order = weights.permute(0, 3, 1, 5, 4, 2).reshape(bc, n * p, levels, g)
        w_sel = w_img_order.gather(1, order[..., None, None].expand(-1, -1, levels, g))     # (BC, nmax, L, G)
        acc = None
        for lvl, feat in enumerate(mlvl_feats):
            s = torch.nn.functional.grid_sample(feat.to(q.dtype), grid, mode="bilinear", padding_mode="zeros",
                                                align_corners=False)[..., 0]            # (BC, D, nmax)
            s = s.reshape(bc, g, d // g, nmax) * w_sel[:, :, lvl, :].permute(0, 2, 1)[:, :, None, :]
            acc = s if acc is None else acc + s
        acc = acc.reshape(bc, d, nmax).transpose(1, 2)                                 # (BC, nmax, D)
        sample_b = torch.arange(b, device=q.device).repeat_interleave(cams)[:, None]
        target = sample_b * n + torch.div(order, p, rounding_mode="floor")
        out = acc.new_zeros(b * n, d).index_add_(0, target.reshape(-1), acc.reshape(-1, d))
        return self.dropout(self.output_proj(out.reshape(b, n, d).to(features.dtype)))


class GaussianRefinement(nn.Module):
    """MLP refinement of the Gaussian properties from ``f + e``.

    Updates (the last layer starts near zero, so a fresh block nearly passes the Gaussians through):
    mean ``+= max_delta · tanh(Δμ)`` then clamped inside the grid range; scale and opacity residual
    in logit space of their bounded ranges; rotation ``normalize(q + Δq)``; semantic logits ``+= Δs``.
    """

    def __init__(self, dim: int, grid: GridSpec, scale_min: float, scale_max: float, max_delta: float) -> None:
        super().__init__()
        self.grid = grid
        self.scale_min, self.scale_max, self.max_delta = scale_min, scale_max, max_delta
        out = 3 + 3 + 4 + 1 + NUM_SEMANTIC_CLASSES
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                 nn.ReLU(inplace=True), nn.Linear(dim, out))
        # Near zero, not zero: a fresh block almost passes the Gaussians through, yet the loss
        # reaches the cross-attention and the images behind it from the first step (with exact zeros
        # the property updates hide everything upstream until this layer has moved).
        nn.init.normal_(self.mlp[-1].weight, std=1e-3)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, gs: GaussianSet, q: Tensor, features: Tensor) -> GaussianSet:
        out = self.mlp(q).float()               # the property updates are geometry: float32 under autocast
        lo = gs.means.new_tensor(self.grid.range_min)
        hi = gs.means.new_tensor(self.grid.range_max)
        margin = 1e-3
        means = gs.means + self.max_delta * torch.tanh(out[..., 0:3])
        means = torch.maximum(torch.minimum(means, hi - margin), lo + margin)
        span = self.scale_max - self.scale_min
        u = ((gs.scales - self.scale_min) / span).clamp(1e-4, 1 - 1e-4)
        scales = self.scale_min + span * torch.sigmoid(torch.logit(u) + out[..., 3:6])
        rotations = normalize_quaternion(gs.rotations + out[..., 6:10])
        opac = gs.opacities.clamp(1e-4, 1 - 1e-4)
        opacities = torch.sigmoid(torch.logit(opac) + out[..., 10])
        semantics = gs.semantics + out[..., 11:]
        return replace(gs, means=means, scales=scales, rotations=rotations, opacities=opacities,
                       semantics=semantics, features=features)


class EncoderBlock(nn.Module):
    """One encoder block (see the module docstring)."""

    def __init__(self, dim: int, cfg: EncoderConfig, grid: GridSpec, num_cameras: int, num_levels: int,
                 scale_min: float, scale_max: float) -> None:
        super().__init__()
        self.self_encoding = SparseSelfEncoding(dim, grid, cfg.self_voxel_size, cfg.self_conv_layers)
        self.cross_attention = DeformableCrossAttention(dim, cfg, num_cameras, num_levels)
        self.ffn = FFN(dim, dim * cfg.ffn_ratio, cfg.dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.refine = GaussianRefinement(dim, grid, scale_min, scale_max, cfg.max_mean_delta)

    def forward(self, gs: GaussianSet, embed_fn: nn.Module, mlvl_feats: list[Tensor], img_from_ego: Tensor,
                image_hw: tuple[int, int]) -> GaussianSet:
        f = gs.features
        e = embed_fn(gs)
        f = self.norm1(f + self.self_encoding(f + e, gs.means))
        f = self.norm2(f + self.cross_attention(f, e, gs, mlvl_feats, img_from_ego, image_hw))
        f = self.norm3(f + self.ffn(f))
        return self.refine(gs, f + e, f)
