"""Gaussians lifted from the images: a per-pixel depth distribution places them on the surfaces seen.

The paper starts every Gaussian from a learnable uniform set, so what a camera sees must reach the
scene through the cross-attention and a refinement that starts at zero; on a small budget the
Gaussians then stay where they started. GaussianFormer-2 places Gaussians where a depth estimate puts
them instead. :class:`DepthLifter` does that from one FPN level: per feature cell of every camera,

    depth logits (``bins``) ─softmax─▶ expected depth z        semantic logits (16)
    scale / opacity residuals (3 + 1)                           a query feature (Linear of the cell's)

and one Gaussian at ``ego_from_img · (u z, v z, z, 1)`` (the cell centre's ray at depth ``z``), its
standard deviation half the cell's footprint at that depth (clamped to the model's scale bounds, then
the learned residual), its class the cell's semantic logits. The expected depth keeps the means
differentiable, so the occupancy loss reaches the depth head and the backbone on the first step; the
depth bins can also be supervised directly by LiDAR (:mod:`model.losses.depth_loss`).

With ``ground_prior_width`` the depth logits start from a prior that puts each cell's surface where
its ray meets the ego frame's ground plane (the ego origin is on the road; a ray above the horizon
starts at ``depth_max``, beyond the grid): the head then learns how the scene differs from flat
ground (a car, a facade, a hill) instead of every depth from nothing.

Depth bins are linear-increasing (LID, as BEVDepth / CaDDN): bin ``k`` of ``D`` starts at
``d_min + (d_max - d_min) · k (k + 1) / (D (D + 1))``, so near ranges get fine bins.
Pixel convention: ``(u, v)`` = column, row, pixel centres at integers (``model.data.batch``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.config import LifterConfig
from model.nn.gaussians import NUM_SEMANTIC_CLASSES, GaussianSet
from model.nn.quaternion import full_precision

__all__ = ["DepthLifter", "LiftOutput", "depth_bin_edges", "cell_centres", "ground_prior_logits"]


@dataclass(frozen=True)
class LiftOutput:
    """What the lifter predicted, per camera and feature cell (for the depth losses and pictures).

    Attributes:
        depth_logits: ``(B, C, D, h, w)`` logits over the depth bins.
        semantic_logits: ``(B, C, 16, h, w)`` logits over occupancy ids 1..16.
        depth: ``(B, C, h, w)`` expected depth (m, along the optical axis).
        stride: ``(sy, sx)`` pixels per feature cell of the input image.
    """

    depth_logits: Tensor
    semantic_logits: Tensor
    depth: Tensor
    stride: tuple[float, float]


def depth_bin_edges(cfg: LifterConfig, device: torch.device | str = "cpu") -> Tensor:
    """``(D + 1,)`` float32 linear-increasing bin edges from ``depth_min`` to ``depth_max`` (m)."""
    k = torch.arange(cfg.depth_bins + 1, dtype=torch.float32, device=device)
    return cfg.depth_min + (cfg.depth_max - cfg.depth_min) * k * (k + 1) / (cfg.depth_bins * (cfg.depth_bins + 1))


def cell_centres(h: int, w: int, stride: tuple[float, float], device: torch.device | str = "cpu") -> Tensor:
    """``(h * w, 2)`` float32 pixel coordinates ``(u, v)`` of the feature cells' centres, row-major."""
    sy, sx = stride
    v = (torch.arange(h, dtype=torch.float32, device=device) + 0.5) * sy - 0.5
    u = (torch.arange(w, dtype=torch.float32, device=device) + 0.5) * sx - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu.reshape(-1), vv.reshape(-1)], dim=-1)


class DepthLifter(nn.Module):
    """One Gaussian per feature cell and camera, placed by a predicted depth (module docstring).

    Shapes: ``forward(feat (B*C, D_f, h, w), img_from_ego (B, C, 4, 4), image_hw) ->
    (GaussianSet with C*h*w Gaussians per sample, LiftOutput)``.
    """

    def __init__(self, dim: int, cfg: LifterConfig, grid: GridSpec, scale_min: float, scale_max: float) -> None:
        super().__init__()
        self.cfg, self.grid = cfg, grid
        self.scale_min, self.scale_max = scale_min, scale_max
        self.num_out = cfg.depth_bins + NUM_SEMANTIC_CLASSES + 3 + 1
        # Camera-aware (BEVDepth): each cell's ray direction in the ego frame and the camera's height
        # enter the head, so the ground's depth, a function of the ray's elevation, is there to read
        # from the start, and one head serves cameras of any pose and focal length.
        self.ray_embed = nn.Sequential(nn.Linear(4, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.head = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.GroupNorm(min(8, dim), dim),
                                  nn.ReLU(inplace=True), nn.Conv2d(dim, self.num_out, 1))
        # A vertical surface's depth is the ground depth where it stands, some cells further down the
        # same image column: a 3x3 head does not reach there, a column convolution does.
        k = cfg.column_context
        self.column = (nn.Sequential(nn.Conv2d(dim, dim, (k, 1), padding=(k // 2, 0)), nn.GroupNorm(min(8, dim), dim),
                                     nn.ReLU(inplace=True)) if k > 0 else None)
        self.feature_proj = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim))
        edges = depth_bin_edges(cfg)
        self.register_buffer("bin_centres", 0.5 * (edges[1:] + edges[:-1]), persistent=False)

    def forward(self, feat: Tensor, img_from_ego: Tensor, image_hw: tuple[int, int]) -> tuple[GaussianSet, LiftOutput]:
        b, c = img_from_ego.shape[:2]
        _, d_feat, h, w = feat.shape
        stride = (image_hw[0] / h, image_hw[1] / w)
        rays = _cell_rays(img_from_ego, (h, w), stride)
        cond = self.ray_embed(rays.conditioning().to(feat.dtype)).transpose(2, 3).reshape(b * c, d_feat, h, w)
        x = feat + cond
        if self.column is not None:
            x = x + self.column(x)
        out = self.head(x).float().reshape(b, c, self.num_out, h, w)
        nb = self.cfg.depth_bins
        depth_logits = out[:, :, :nb]
        if self.cfg.ground_prior_width > 0:
            prior = ground_prior_logits(rays.ground_depth(), self.bin_centres, self.cfg.depth_max, self.cfg.ground_prior_width)
            depth_logits = depth_logits + prior.permute(0, 1, 3, 2).reshape(b, c, nb, h, w)
        semantic_logits = out[:, :, nb:nb + NUM_SEMANTIC_CLASSES]
        scale_res = out[:, :, nb + NUM_SEMANTIC_CLASSES:nb + NUM_SEMANTIC_CLASSES + 3]
        opacity_res = out[:, :, -1]
        depth = (torch.softmax(depth_logits, dim=2) * self.bin_centres[None, None, :, None, None]).sum(2)
        means = rays.points(depth.reshape(b, c, h * w))                                  # (B, C, hw, 3)
        lo, hi = means.new_tensor(self.grid.range_min), means.new_tensor(self.grid.range_max)
        # A cell whose surface lies outside the grid (the sky, far buildings) draws nothing: its
        # Gaussian is kept (fixed N) but transparent, and its mean is held inside the range so the
        # sparse self-encoding can voxelize it.
        inside = ((means >= lo) & (means < hi)).all(-1).to(means.dtype)
        means = torch.maximum(torch.minimum(means, hi - 1e-3), lo + 1e-3)
        footprint = 0.5 * depth.reshape(b, c, h * w) * rays.per_pixel * max(stride)
        span = self.scale_max - self.scale_min
        u = ((footprint - self.scale_min) / span).clamp(1e-3, 1 - 1e-3)
        res = scale_res.reshape(b, c, 3, h * w).transpose(2, 3)
        scales = self.scale_min + span * torch.sigmoid(torch.logit(u)[..., None] + res)
        init = torch.logit(torch.tensor(self.cfg.init_opacity))
        opacities = torch.sigmoid(init + opacity_res.reshape(b, c, h * w)) * inside
        semantics = semantic_logits.reshape(b, c, NUM_SEMANTIC_CLASSES, h * w).transpose(2, 3)
        cells = feat.reshape(b, c, d_feat, h * w).transpose(2, 3)
        features = self.feature_proj(cells.to(self.feature_proj[0].weight.dtype))
        n = c * h * w
        rotations = means.new_tensor([1.0, 0.0, 0.0, 0.0]).expand(b, n, 4)
        gs = GaussianSet(means.reshape(b, n, 3), scales.reshape(b, n, 3), rotations, opacities.reshape(b, n),
                         semantics.reshape(b, n, NUM_SEMANTIC_CLASSES), features.reshape(b, n, d_feat))
        return gs, LiftOutput(depth_logits, semantic_logits, depth, stride)


@dataclass(frozen=True)
class _CellRays:
    """The feature cells' rays of every camera, ego frame (float32).

    Attributes:
        origin: ``(B, C, 1, 3)`` the camera centres, metres.
        step: ``(B, C, M, 3)`` ego metres per metre of depth along each cell centre's ray (``M = h * w``
            cells, row-major): the cell's point at depth ``z`` is ``origin + z · step``.
        per_pixel: ``(B, C, 1)`` metres one pixel spans at unit depth (1 / focal length).
    """

    origin: Tensor
    step: Tensor
    per_pixel: Tensor

    def conditioning(self) -> Tensor:
        """``(B, C, M, 4)``: unit ray directions and the camera's height, the head's camera input."""
        d = self.step / self.step.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return torch.cat([d, self.origin[..., 2:].expand(*d.shape[:-1], 1)], dim=-1)

    def ground_depth(self) -> Tensor:
        """``(B, C, M)`` depth (m, optical axis) at which each ray meets the ego ground plane z = 0,
        ``inf`` for a ray that does not descend."""
        descent = -self.step[..., 2]
        height = self.origin[..., 2].expand_as(descent)
        return torch.where(descent > 1e-6, height / descent.clamp_min(1e-6), torch.full_like(descent, float("inf")))

    def points(self, depth: Tensor) -> Tensor:
        """``(B, C, M)`` depths (m) -> ``(B, C, M, 3)`` ego-frame points, float32."""
        with full_precision(depth):
            return self.origin + depth.float()[..., None] * self.step


def _cell_rays(img_from_ego: Tensor, hw: tuple[int, int], stride: tuple[float, float]) -> _CellRays:
    """The rays of ``hw`` feature cells at ``stride`` pixels, from ``(B, C, 4, 4)`` pixel-from-ego
    projections (``K`` padded @ ``cam_from_ego``, so ``ego_from_img · (u z, v z, z, 1)`` is the ego point
    at depth ``z``)."""
    with full_precision(img_from_ego):
        ego_from_img = torch.linalg.inv(img_from_ego.float())                           # (B, C, 4, 4)
        uv = cell_centres(hw[0], hw[1], stride, img_from_ego.device)
        pix = torch.cat([uv, torch.ones_like(uv[:, :1])], dim=-1)                      # (M, 3) at unit depth
        step = torch.einsum("bcij,mj->bcmi", ego_from_img[..., :3, :3], pix)
        per_pixel = ego_from_img[..., :3, 0].norm(dim=-1, keepdim=True)
        return _CellRays(ego_from_img[..., None, :3, 3], step, per_pixel)


def ground_prior_logits(ground: Tensor, bin_centres: Tensor, depth_max: float, width: float) -> Tensor:
    """Depth-bin logits that put a cell's surface where its ray meets the ground.

    ``-(log c_k - log g)² / (2 width²)`` for bin centres ``c_k`` and the ground depth ``g`` (clamped to
    ``depth_max``: a ray above the horizon starts at the far end, beyond the grid, i.e. sky).

    Args:
        ground: ``(...)`` metres (``inf`` allowed); bin_centres: ``(D,)`` metres; width: in log depth.
    Returns:
        ``(..., D)`` float32.
    """
    g = ground.clamp(max=depth_max).log()[..., None]
    return -0.5 * ((bin_centres.log() - g) / width) ** 2
