"""3D detection head: agent queries with global cross-attention to the sparse-neck tokens.

Each agent query carries a reference point (grid-normalised); the last decoder layer's
feature predicts class logits (10 nuScenes detection classes, sigmoid / focal) and a box: centre as a
residual on the reference in inverse-sigmoid space over the grid range, log size ``(l, w, h)``, yaw as
``(sin, cos)``, velocity ``(vx, vy)`` m/s. Decoded boxes are ``[x, y, z, l, w, h, yaw]`` in the ego
frame (the project's box convention).

With ``from_tokens`` (two-stage, as Deformable DETR's and VoxelNeXt's heads) every BEV token also
gets class logits (``token_logits``, trained as a heatmap: the token nearest each box centre is
positive for its class), and the queries start at the ``Q`` highest-scoring tokens: reference at the
token's (x, y) with a learnable height, content the learnable query plus a projection of the token's
feature. Queries then begin where objects are instead of having to find them from a fixed set of
learnable references, which DETR-style heads need many epochs for. Without it every query has a
learnable reference point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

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
        token_logits: ``(B, M, 10)`` class logits of the BEV tokens (``from_tokens`` only, else None);
        token_positions: ``(B, M, 3)`` metres; token_mask: ``(B, M)`` bool, real tokens.
    """

    logits: Tensor
    centers: Tensor
    log_sizes: Tensor
    yaw_sincos: Tensor
    velocity: Tensor
    features: Tensor
    token_logits: Optional[Tensor] = None
    token_positions: Optional[Tensor] = None
    token_mask: Optional[Tensor] = None

    def boxes(self) -> Tensor:
        """``(B, Q, 7)`` ``[x, y, z, l, w, h, yaw]``."""
        yaw = torch.atan2(self.yaw_sincos[..., 0], self.yaw_sincos[..., 1])
        return torch.cat([self.centers, self.log_sizes.exp(), yaw[..., None]], dim=-1)

    def scores_labels(self) -> tuple[Tensor, Tensor]:
        """``(B, Q)`` best sigmoid score and its class index."""
        return torch.sigmoid(self.logits).max(dim=-1)


class DetectionHead(nn.Module):
    """Agent queries -> :class:`DetectionOutput` (see the module docstring for ``from_tokens``)."""

    def __init__(self, dim: int, grid: GridSpec, num_queries: int, num_layers: int, heads: int, dropout: float,
                 from_tokens: bool = False) -> None:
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
        self.token_cls = self.token_query = None
        if from_tokens:
            self.token_cls = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, NUM_DET_CLASSES))
            nn.init.constant_(self.token_cls[-1].bias, -4.6)
            self.token_query = nn.Linear(dim, dim)

    def _queries(self, tokens: TokenSet) -> tuple[Tensor, Tensor, Optional[Tensor]]:
        """Initial queries ``(B, Q, D)``, their references ``(B, Q, 3)`` in grid units (0..1) and the
        tokens' class logits (None without ``from_tokens``)."""
        b = tokens.features.shape[0]
        unit = self.reference.clamp(1e-3, 1 - 1e-3)[None].expand(b, -1, -1)
        q = self.query.weight[None].expand(b, -1, -1)
        if self.token_cls is None:
            return q, unit, None
        logits = self.token_cls(tokens.features)
        score = torch.sigmoid(logits.detach()).amax(-1).masked_fill(~tokens.mask, -1.0)
        k = min(q.shape[1], score.shape[1])
        top = torch.topk(score, k, dim=1).indices                                      # (B, k)
        real = tokens.mask.gather(1, top)[..., None]
        pos = tokens.positions.gather(1, top[..., None].expand(-1, -1, 3))
        feat = tokens.features.gather(1, top[..., None].expand(-1, -1, tokens.features.shape[-1]))
        lo, hi = pos.new_tensor(self.grid.range_min), pos.new_tensor(self.grid.range_max)
        xy = ((pos - lo) / (hi - lo))[..., :2].clamp(1e-3, 1 - 1e-3)
        chosen = torch.cat([xy, unit[:, :k, 2:]], dim=-1)
        # A sample with fewer real tokens than queries keeps the learnable references for the rest.
        unit = torch.cat([torch.where(real, chosen, unit[:, :k]), unit[:, k:]], dim=1)
        q = torch.cat([q[:, :k] + self.token_query(feat) * real, q[:, k:]], dim=1)
        return q, unit, logits

    def forward(self, tokens: TokenSet) -> DetectionOutput:
        q, unit_ref, token_logits = self._queries(tokens)
        lo = q.new_tensor(self.grid.range_min)
        hi = q.new_tensor(self.grid.range_max)
        qpos = self.pos_embed(lo + unit_ref * (hi - lo))
        mpos = self.token_pos(tokens.positions)
        for layer in self.layers:
            q = layer(q, qpos, tokens.features, mpos, tokens.mask)
        reg = self.reg(q)
        unit = torch.sigmoid(torch.logit(unit_ref) + reg[..., 0:3])
        centers = lo + unit * (hi - lo)
        extra = {} if token_logits is None else {"token_logits": token_logits, "token_positions": tokens.positions,
                                                 "token_mask": tokens.mask}
        return DetectionOutput(self.cls(q), centers, reg[..., 3:6], reg[..., 6:8], reg[..., 8:10], q, **extra)
