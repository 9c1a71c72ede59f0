"""Gaussian flow: a 3D displacement per Gaussian and future step, and the future representations.

The flow head predicts, for each Gaussian, per-step displacements bounded by ``flow_max_step``
(``tanh``) whose cumulative sum is the displacement from now to each future keyframe (current ego
frame, metres). Following the paper's Eq. 6, ``r^{T+k} = f_r(r^T, w^{T+k})``, step ``k``'s increment is
conditioned on the ego token and the planned waypoint ``w_k`` (``HeadsConfig.flow_from_plan``; the
planner's first pass, see :mod:`model.nn.planning`): ``h_k = ReLU(W₁(f + e) + C(ego, w_k))``,
``Δ_k = max_step · tanh(W₂ h_k)``, so step ``k`` depends on the plan up to ``k`` only. It is applied to
the Gaussians whose most probable class is dynamic (``datatools.classes.OCC_DYNAMIC``: vehicles,
cyclists, pedestrians); the others stay where they are (the scene is static in the world, the ego's
own motion is the separate affine transform of :mod:`model.nn.future`). Future representation
``r^{T+k}``: the current Gaussians with moved means.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from datatools.classes import OCC_DYNAMIC
from model.nn.gaussians import NUM_SEMANTIC_CLASSES, GaussianSet

__all__ = ["FlowOutput", "FlowHead", "dynamic_mask", "future_representations"]


@dataclass(frozen=True)
class FlowOutput:
    """Per-Gaussian flow.

    Attributes:
        displacements: ``(B, N, F, 3)`` metres from now to step ``k + 1``, current ego frame.
        dynamic: ``(B, N)`` bool, the flow applies (most probable class dynamic).
    """

    displacements: Tensor
    dynamic: Tensor


def dynamic_mask(gs: GaussianSet) -> Tensor:
    """``(B, N)`` bool: the Gaussian's most probable class (id = channel + 1) is dynamic."""
    ids = gs.semantics.argmax(dim=-1) + 1
    dyn = torch.zeros(NUM_SEMANTIC_CLASSES + 1, dtype=torch.bool, device=ids.device)  # ids 0..16
    dyn[list(OCC_DYNAMIC)] = True
    return dyn[ids]


class FlowHead(nn.Module):
    """``(B, N, D)`` Gaussian feature + embedding (+ the plan) -> :class:`FlowOutput`."""

    def __init__(self, dim: int, future_steps: int, max_step: float) -> None:
        super().__init__()
        self.future_steps, self.max_step = future_steps, max_step
        self.hidden = nn.Linear(dim, dim)
        self.plan_cond = nn.Linear(dim + 3, dim)
        self.step_embed = nn.Parameter(torch.zeros(future_steps, dim))
        self.out = nn.Linear(dim, 3)
        nn.init.zeros_(self.out.bias)
        nn.init.normal_(self.out.weight, std=1e-3)

    def forward(self, gs: GaussianSet, embed: Tensor, ego: Tensor | None = None,
                waypoints: Tensor | None = None) -> FlowOutput:
        """Args:
            gs, embed: the Gaussians and their embedding ``(B, N, D)``.
            ego: ``(B, D)`` the planner's ego token, or None (no conditioning on the plan).
            waypoints: ``(B, F, 3)`` ``[x, y, yaw]`` of the plan ``ego`` produced (with ``ego``).
        """
        b, n, d = gs.features.shape
        h = self.hidden(gs.features + embed)[:, :, None, :] + self.step_embed.to(gs.features.dtype)   # (B, N, F, D)
        if ego is not None:
            w = torch.cat([waypoints[..., :2] / self.max_step, waypoints[..., 2:]], dim=-1)
            cond = self.plan_cond(torch.cat([ego[:, None].expand(-1, self.future_steps, -1), w.to(ego.dtype)], -1))
            h = h + cond[:, None].to(h.dtype)
        # Displacements are geometry: float32 under autocast.
        steps = self.max_step * torch.tanh(self.out(torch.relu(h)).float())              # (B, N, F, 3)
        return FlowOutput(steps.cumsum(dim=2), dynamic_mask(gs))


def future_representations(gs: GaussianSet, flow: FlowOutput) -> tuple[GaussianSet, ...]:
    """The predicted future Gaussians ``r^{T+1..T+F}`` in the current ego frame."""
    gate = flow.dynamic.to(gs.means.dtype)[..., None]
    return tuple(replace(gs, means=gs.means + gate * flow.displacements[:, :, k])
                 for k in range(flow.displacements.shape[2]))
