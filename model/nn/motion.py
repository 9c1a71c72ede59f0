"""Motion head: agent tokens attend to map tokens; multi-modal futures per agent.

``motion tokens = CA(agent tokens, map tokens)`` (the paper's Eq. 5). For each of ``K`` modes a
learned mode embedding is added and an MLP predicts ``F`` per-step displacements (m) whose cumulative
sum is the future relative to the agent's current centre; a linear layer scores the modes.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from datatools.grid import GridSpec
from model.nn.decoder import QueryDecoderLayer
from model.nn.detection import DetectionOutput
from model.nn.embedding import PointEmbed
from model.nn.map_head import MapOutput

__all__ = ["MotionOutput", "MotionHead"]


@dataclass(frozen=True)
class MotionOutput:
    """Agent futures.

    Attributes:
        tokens: ``(B, Q, D)`` motion tokens (inputs of planning).
        mode_logits: ``(B, Q, K)``.
        relative: ``(B, Q, K, F, 2)`` future xy relative to the agent's predicted centre, metres.
        absolute: ``(B, Q, K, F, 2)`` future xy in the ego frame.
    """

    tokens: Tensor
    mode_logits: Tensor
    relative: Tensor
    absolute: Tensor


class MotionHead(nn.Module):
    """(agents, map) -> :class:`MotionOutput`."""

    def __init__(self, dim: int, grid: GridSpec, num_modes: int, future_steps: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.num_modes, self.future_steps = num_modes, future_steps
        self.agent_pos = PointEmbed(dim, grid)
        self.map_pos = nn.Linear(2, dim)
        self.cross = QueryDecoderLayer(dim, heads, 2, dropout, self_attn=True)
        self.mode_embed = nn.Embedding(num_modes, dim)
        self.traj = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, future_steps * 2))
        self.score = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, 1))

    def forward(self, det: DetectionOutput, map_out: MapOutput) -> MotionOutput:
        b, q, d = det.features.shape
        pos = self.agent_pos(det.centers.detach())
        map_pos = self.map_pos(map_out.points_unit.detach().mean(dim=2))
        tokens = self.cross(det.features, pos, map_out.features, map_pos)
        modes = tokens[:, :, None, :] + self.mode_embed.weight[None, None]            # (B, Q, K, D)
        steps = self.traj(modes).reshape(b, q, self.num_modes, self.future_steps, 2)
        relative = steps.cumsum(dim=3)
        absolute = relative + det.centers[:, :, None, None, :2]
        return MotionOutput(tokens, self.score(modes)[..., 0], relative, absolute)
