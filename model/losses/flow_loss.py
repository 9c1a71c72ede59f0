"""Optional direct flow supervision (not in the paper; ``loss.flow_weight``, 0 by default).

For each Gaussian whose mean lies in a label voxel of a dynamic class, the target displacement to
step ``k`` is the voxel's flow (m/s, ego frame) times ``(k + 1) · dt`` (constant velocity); the loss
is the L1 to the predicted displacement, mean over those Gaussians, steps and axes.
"""

from __future__ import annotations

import torch
from torch import Tensor

from datatools.classes import OCC_DYNAMIC
from datatools.grid import GridSpec

__all__ = ["flow_loss_sample"]


def flow_loss_sample(means: Tensor, displacements: Tensor, semantics: Tensor, flow: Tensor, grid: GridSpec,
                     dt: float) -> Tensor | None:
    """Args:
        means: ``(N, 3)`` metres; displacements ``(N, F, 3)``.
        semantics: ``(X, Y, Z)`` int64 labels and ``flow`` ``(X, Y, Z, 3)`` of the label grid ``grid``.
    Returns:
        Scalar, or None when no Gaussian lies in a dynamic voxel.
    """
    lo = means.new_tensor(grid.range_min)
    vs = means.new_tensor(grid.voxel_size)
    idx = torch.floor((means.detach() - lo) / vs).to(torch.int64)
    shape = torch.tensor(grid.shape, device=means.device)
    inside = ((idx >= 0) & (idx < shape)).all(dim=1)
    idx = idx.clamp(torch.zeros_like(shape), shape - 1)
    lab = semantics[idx[:, 0], idx[:, 1], idx[:, 2]]
    dyn = torch.zeros(256, dtype=torch.bool, device=means.device)
    dyn[list(OCC_DYNAMIC)] = True
    sel = inside & dyn[lab.clamp(0, 255)]
    if not bool(sel.any()):
        return None
    v = flow[idx[sel, 0], idx[sel, 1], idx[sel, 2]]                                  # (S, 3)
    steps = torch.arange(1, displacements.shape[1] + 1, device=means.device, dtype=means.dtype) * dt
    target = v[:, None, :] * steps[None, :, None]
    return (displacements[sel] - target).abs().mean()
