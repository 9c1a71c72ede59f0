"""3D detection head: agent queries with global cross-attention to the sparse-neck tokens.

Each agent query carries a learnable reference point (grid-normalised); the last decoder layer's
feature predicts class logits (10 nuScenes detection classes, sigmoid / focal) and a box: centre as a
residual on the reference in inverse-sigmoid space over the grid range, log size ``(l, w, h)``, yaw as
``(sin, cos)``, velocity ``(vx, vy)`` m/s. Decoded boxes are ``[x, y, z, l, w, h, yaw]`` in the ego
frame (the project's box convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from datatools.classes import DETECTION_CLASSES
from datatools.grid import GridSpec
from model.nn.decoder import QueryDecoderLayer
from model.nn.embedding import PointEmbed
from model.nn.tokens import TokenSet

__all__ = ["DetectionOutput", "DetectionHead", "NUM_DET_CLASSES"]

NUM_DET_CLASSES = len(DETECTION_CLASSES)


@dataclass(frozen=True)
class DetectionOutput:
    """Agent-query predictions.

    Attributes:
        logits: ``(B, Q, 10)`` class logits (sigmoid scores).
        centers: ``(B, Q, 3)`` metres, ego frame.
        log_sizes: ``(B, Q, 3)`` log of ``(l, w, h)`` in metres.
        yaw_sincos: ``(B, Q, 2)`` ``(sin, cos)`` of yaw (not normalised).
        velocity: ``(B, Q, 2)`` m/s, ego frame.
        features: ``(B, Q, D)`` agent tokens (input of the motion head).
    """

    logits: Tensor
    centers: Tensor
    log_sizes: Tensor
    yaw_sincos: Tensor
    velocity: Tensor
    features: Tensor

    def boxes(self) -> Tensor:
        """``(B, Q, 7)`` ``[x, y, z, l, w, h, yaw]``."""
        yaw = torch.atan2(self.yaw_sincos[..., 0], self.yaw_sincos[..., 1])
        return torch.cat([self.centers, self.log_sizes.exp(), yaw[..., None]], dim=-1)

    def scores_labels(self) -> tuple[Tensor, Tensor]:
        """``(B, Q)`` best sigmoid score and its class index."""
        return torch.sigmoid(self.logits).max(dim=-1)


class DetectionHead(nn.Module):
    """Agent queries -> :class:`DetectionOutput`."""

    def __init__(self, dim: int, grid: GridSpec, num_queries: int, num_layers: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.grid = grid
        self.query = nn.Embedding(num_queries, dim)
        self.reference = nn.Parameter(torch.rand(num_queries, 3) * 0.9 + 0.05)
        self.pos_embed = PointEmbed(dim, grid)
        self.token_pos = PointEmbed(dim, grid)
        self.layers = nn.ModuleList([QueryDecoderLayer(dim, heads, 2, dropout) for _ in range(num_layers)])
        self.cls = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, NUM_DET_CLASSES))
        self.reg = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, 10))
        nn.init.constant_(self.cls[-1].bias, -4.6)   # prior 1 % foreground, the focal-loss convention

    def _reference_points(self) -> Tensor:
        lo = self.reference.new_tensor(self.grid.range_min)
        hi = self.reference.new_tensor(self.grid.range_max)
        return lo + self.reference.clamp(1e-3, 1 - 1e-3) * (hi - lo)

    def forward(self, tokens: TokenSet) -> DetectionOutput:
        b = tokens.features.shape[0]
        ref = self._reference_points()[None].expand(b, -1, -1)
        q = self.query.weight[None].expand(b, -1, -1)
        qpos = self.pos_embed(ref)
        mpos = self.token_pos(tokens.positions)
        for layer in self.layers:
            q = layer(q, qpos, tokens.features, mpos, tokens.mask)
        reg = self.reg(q)
        lo = q.new_tensor(self.grid.range_min)
        hi = q.new_tensor(self.grid.range_max)
        unit = torch.sigmoid(torch.logit(self.reference.clamp(1e-3, 1 - 1e-3))[None] + reg[..., 0:3])
        centers = lo + unit * (hi - lo)
        return DetectionOutput(self.cls(q), centers, reg[..., 3:6], reg[..., 6:8], reg[..., 8:10], q)
