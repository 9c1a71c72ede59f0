"""Vector-map head: map queries -> polylines of ``map_points`` points with a class (MapTR style).

Each map query attends to the sparse-neck tokens; its feature predicts class logits over
``datatools.classes.MAP_CLASSES`` (divider, ped_crossing, boundary; sigmoid / focal) and the
polyline's points as sigmoids over the map patch ``map_range = (xmin, ymin, xmax, ymax)`` (ego frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from datatools.classes import MAP_CLASSES
from datatools.grid import GridSpec
from model.nn.decoder import QueryDecoderLayer
from model.nn.embedding import PointEmbed
from model.nn.tokens import TokenSet

__all__ = ["MapOutput", "MapHead", "NUM_MAP_CLASSES"]

NUM_MAP_CLASSES = len(MAP_CLASSES)


@dataclass(frozen=True)
class MapOutput:
    """Map-query predictions.

    Attributes:
        logits: ``(B, M, 3)`` class logits.
        points: ``(B, M, P, 2)`` metres, ego frame.
        points_unit: ``(B, M, P, 2)`` the same in [0, 1] over the map patch (the loss space).
        features: ``(B, M, D)`` map tokens (inputs of motion and planning).
    """

    logits: Tensor
    points: Tensor
    points_unit: Tensor
    features: Tensor


class MapHead(nn.Module):
    """Map queries -> :class:`MapOutput`."""

    def __init__(self, dim: int, grid: GridSpec, num_queries: int, num_points: int,
                 map_range: tuple[float, float, float, float], num_layers: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.num_points = num_points
        self.register_buffer("lo", torch.tensor(map_range[:2]), persistent=False)
        self.register_buffer("hi", torch.tensor(map_range[2:]), persistent=False)
        self.query = nn.Embedding(num_queries, dim)
        self.query_pos = nn.Embedding(num_queries, dim)
        self.token_pos = PointEmbed(dim, grid)
        self.layers = nn.ModuleList([QueryDecoderLayer(dim, heads, 2, dropout) for _ in range(num_layers)])
        self.cls = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, NUM_MAP_CLASSES))
        self.pts = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, num_points * 2))
        nn.init.constant_(self.cls[-1].bias, -4.6)

    def forward(self, tokens: TokenSet) -> MapOutput:
        b = tokens.features.shape[0]
        q = self.query.weight[None].expand(b, -1, -1)
        qpos = self.query_pos.weight[None].expand(b, -1, -1)
        mpos = self.token_pos(tokens.positions)
        for layer in self.layers:
            q = layer(q, qpos, tokens.features, mpos, tokens.mask)
        unit = torch.sigmoid(self.pts(q).reshape(b, q.shape[1], self.num_points, 2))
        points = self.lo + unit * (self.hi - self.lo)
        return MapOutput(self.cls(q), points, unit, q)
