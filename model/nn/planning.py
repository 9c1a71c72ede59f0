"""Planning head: an ego query, conditioned on the driving command, attends to the Gaussians, the
motion tokens and the map tokens and outputs ``F`` waypoints ``[x, y, yaw]`` in the current ego frame;
optionally it then reads the flowed (future) Gaussians and refines them (paper Eq. 8 / Fig. 2).

Two passes (the flow between them is conditioned on the first, paper Eq. 6)::

    q  = ego query + command (+ ego history)  ─decoder over [Gaussians, motion, map]─▶ q, w⁰
    flow = FlowHead(r^T, q, w⁰)                                   (model.nn.flow)
    q' = decoder(q, [Gaussian features + embedding of each Gaussian's flowed means r^{T+1..T+F}])
    w  = decode(raw⁰ + Δ(q'))                                     (``HeadsConfig.plan_from_future``)

The query is a learned embedding plus a command embedding (0 right, 1 left, 2 straight) and, when
``use_ego_history`` is set, an MLP embedding of the past ego waypoints. Its memory is the concatenation
of the Gaussian features (with a position embedding of their means), the motion tokens and the map
tokens, each with a learned type embedding. Positions are cumulative sums of per-step displacements;
yaw comes from a predicted ``(sin, cos)`` per step. The future memory holds one token per Gaussian:
its feature plus an MLP of its ``F`` displacements (metres / ``flow_max_step``, zero for the static
Gaussians the flow does not move), at the position embedding of its current mean. The refinement's
last layer starts near zero, so a fresh model's refined plan equals the first one.

With ``velocity_base`` (it needs the ego history) the decoded displacements are added to the
constant-velocity extrapolation of the LiDAR origin's last 0.5 s (of the ego velocity where that
history step is missing): the network then predicts how the ego will deviate from keeping its speed, instead of
building every metre of the plan out of output weights that AdamW moves by about ``lr`` per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from datatools.grid import GridSpec
from model.nn.decoder import QueryDecoderLayer
from model.nn.embedding import PointEmbed
from model.nn.gaussians import GaussianSet

__all__ = ["PlanOutput", "PlanningHead", "NUM_COMMANDS", "velocity_base"]

NUM_COMMANDS = 3


@dataclass(frozen=True)
class PlanOutput:
    """Planned trajectory.

    Attributes:
        waypoints: ``(B, F, 3)`` float32 ``[x, y, yaw]`` (m, m, rad), current ego frame: the future
            positions of the LiDAR origin and the ego's heading change at 0.5 s steps.
        feature: ``(B, D)`` the ego token.
        raw: ``(B, F, 4)`` float32 per-step ``(dx, dy, sin, cos - 1)`` the waypoints decode from.
        base: ``(B, F, 2)`` float32 metres, ego frame, the positions the raw displacements are added to
            (the constant-velocity extrapolation with ``velocity_base``, else zeros).
    """

    waypoints: Tensor
    feature: Tensor
    raw: Tensor
    base: Tensor


def _decode(raw: Tensor, base: Tensor) -> Tensor:
    xy = base + raw[..., :2].cumsum(dim=1)
    yaw = torch.atan2(raw[..., 2], raw[..., 3] + 1.0)   # +1: a fresh head points straight ahead
    return torch.cat([xy, yaw[..., None]], dim=-1)


def velocity_base(lidar_xy: Tensor, history: Tensor, history_mask: Tensor, velocity: Tensor, steps: int,
                  dt: float = 0.5) -> Tensor:
    """Constant-velocity displacements of the LiDAR origin from its last history step.

    Args:
        lidar_xy: ``(B, 2)`` the LiDAR origin now, ego frame, metres (``ego_from_lidar[:, :2, 3]``).
        history: ``(B, H, 2+)`` past LiDAR positions, oldest first, ego frame; the last is 0.5 s ago.
        history_mask: ``(B, H)`` bool.
        velocity: ``(B, 2)`` the ego velocity, m/s, ego frame, used where the last history step is
            missing (a scene's first keyframe).
        steps, dt: future waypoints ``F`` and their spacing (s).
    Returns:
        ``(B, F, 2)`` float32 ``lidar_xy + k · step`` for ``k = 1..F``, ``step`` the last 0.5 s's
        displacement or ``velocity · dt``: the waypoints of the constant-velocity baseline
        (:func:`model.eval.metrics.baselines.constant_velocity_plan`).
    """
    now = lidar_xy.float()
    last = history_mask[:, -1, None]
    step = torch.where(last, now - history[:, -1, :2].float(), velocity.float() * dt)
    k = torch.arange(1, steps + 1, device=step.device, dtype=step.dtype)
    return now[:, None, :] + k[None, :, None] * step[:, None, :]


class PlanningHead(nn.Module):
    """(Gaussians, motion tokens, map tokens, command) -> :class:`PlanOutput`; :meth:`read_future`
    refines it from the flowed Gaussians."""

    def __init__(self, dim: int, grid: GridSpec, future_steps: int, num_layers: int, heads: int, dropout: float,
                 use_ego_history: bool, flow_max_step: float = 10.0, velocity_base: bool = False) -> None:
        super().__init__()
        if velocity_base and not use_ego_history:
            raise ValueError("the planner's velocity base needs the ego history (use_ego_history)")
        self.future_steps = future_steps
        self.velocity_base = velocity_base
        self.flow_scale = flow_max_step
        self.ego_query = nn.Parameter(torch.zeros(1, 1, dim))
        self.command_embed = nn.Embedding(NUM_COMMANDS, dim)
        self.history = nn.Sequential(nn.Linear(4 * 4, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim)) \
            if use_ego_history else None
        self.gauss_pos = PointEmbed(dim, grid)
        self.type_embed = nn.Embedding(3, dim)
        self.layers = nn.ModuleList([QueryDecoderLayer(dim, heads, 2, dropout, self_attn=False)
                                     for _ in range(num_layers)])
        self.out = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, future_steps * 4))
        self.future_motion = nn.Sequential(nn.Linear(future_steps * 3, dim), nn.ReLU(inplace=True),
                                           nn.Linear(dim, dim))
        self.future_layer = QueryDecoderLayer(dim, heads, 2, dropout, self_attn=False)
        self.future_out = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, future_steps * 4))
        nn.init.zeros_(self.future_out[-1].bias)
        nn.init.normal_(self.future_out[-1].weight, std=1e-3)

    def forward(self, gs: GaussianSet, motion_tokens: Tensor, map_tokens: Tensor, command: Tensor,
                ego_history: Tensor | None = None, ego_history_mask: Tensor | None = None,
                lidar_xy: Tensor | None = None, ego_velocity: Tensor | None = None) -> PlanOutput:
        """``lidar_xy`` ``(B, 2)`` (the LiDAR origin in the ego frame, m) and ``ego_velocity`` ``(B, 2)``
        (m/s) are needed with ``velocity_base``."""
        b = gs.means.shape[0]
        q = self.ego_query.expand(b, -1, -1) + self.command_embed(command.clamp(0, NUM_COMMANDS - 1))[:, None]
        if self.history is not None and ego_history is not None:
            mask = ego_history_mask.to(ego_history.dtype)[..., None] if ego_history_mask is not None \
                else torch.ones_like(ego_history[..., :1])
            q = q + self.history(torch.cat([ego_history * mask, mask], dim=-1).reshape(b, -1))[:, None]
        memory = torch.cat([gs.features, motion_tokens, map_tokens], dim=1)
        pos = torch.cat([
            self.gauss_pos(gs.means.detach()) + self.type_embed.weight[0],
            torch.zeros_like(motion_tokens) + self.type_embed.weight[1],
            torch.zeros_like(map_tokens) + self.type_embed.weight[2],
        ], dim=1)
        zero_pos = torch.zeros_like(q)
        for layer in self.layers:
            q = layer(q, zero_pos, memory, pos)
        raw = self.out(q[:, 0]).float().reshape(b, self.future_steps, 4)     # waypoints: float32 under autocast
        if self.velocity_base and ego_history is not None and ego_history_mask is not None \
                and lidar_xy is not None and ego_velocity is not None:
            base = velocity_base(lidar_xy, ego_history, ego_history_mask, ego_velocity, self.future_steps)
        else:
            base = raw.new_zeros(b, self.future_steps, 2)
        return PlanOutput(_decode(raw, base), q[:, 0], raw, base)

    def read_future(self, plan: PlanOutput, gs: GaussianSet, displacements: Tensor) -> PlanOutput:
        """Refine ``plan`` from the flowed Gaussians.

        Args:
            plan: the first pass (:meth:`forward`).
            gs: the current Gaussians ``r^T``.
            displacements: ``(B, N, F, 3)`` metres, what the flow moves each Gaussian by to reach
                ``r^{T+1..T+F}`` (zero for Gaussians it leaves in place), current ego frame.
        Returns:
            The refined plan (same feature and frame conventions).
        """
        b, n = displacements.shape[:2]
        moves = self.future_motion((displacements / self.flow_scale).reshape(b, n, -1).to(gs.features.dtype))
        memory = gs.features + moves
        pos = self.gauss_pos(gs.means.detach()) + self.type_embed.weight[0]
        q = plan.feature[:, None]
        q = self.future_layer(q, torch.zeros_like(q), memory, pos)
        raw = plan.raw + self.future_out(q[:, 0]).float().reshape(b, self.future_steps, 4)
        return PlanOutput(_decode(raw, plan.base), q[:, 0], raw, plan.base)
