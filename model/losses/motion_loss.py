"""Motion loss: winner-takes-all over modes for the agents matched to ground-truth boxes.

For each matched box with at least one valid future step, the target is its future xy relative to
its current centre; the winning mode has the smallest average L2 displacement over valid steps; the
regression loss is the L1 of the winner (mean over valid steps and both coordinates) and the mode
classification a cross-entropy towards the winner. Per sample, both are means over those agents.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from model.losses.detection_loss import BoxMatch
from model.nn.motion import MotionOutput

__all__ = ["motion_loss_sample"]


def motion_loss_sample(motion: MotionOutput, b: int, match: BoxMatch, gt_boxes: Tensor, gt_future: Tensor,
                       gt_future_mask: Tensor) -> tuple[Tensor, Tensor] | None:
    """``(regression, mode classification)`` of sample ``b``, or None when no matched agent has a future."""
    if match.query.numel() == 0:
        return None
    mask = gt_future_mask[match.target]                                              # (K, F)
    has = mask.any(dim=1)
    if not bool(has.any()):
        return None
    q, t, mask = match.query[has], match.target[has], mask[has].to(gt_future.dtype)
    target = gt_future[t] - gt_boxes[t, None, :2]                                    # (A, F, 2)
    pred = motion.relative[b, q]                                                     # (A, K, F, 2)
    steps = mask.sum(dim=1).clamp_min(1)
    ade = ((pred - target[:, None]).norm(dim=-1) * mask[:, None]).sum(-1) / steps[:, None]
    best = ade.argmin(dim=1)
    win = pred[torch.arange(pred.shape[0], device=pred.device), best]                 # (A, F, 2)
    reg = ((win - target).abs().sum(-1) * mask).sum(-1) / (2 * steps)
    cls = F.cross_entropy(motion.mode_logits[b, q], best)
    return reg.mean(), cls
