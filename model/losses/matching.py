"""Hungarian matching (scipy) of predictions to ground truth, one sample at a time."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

__all__ = ["hungarian_match"]


def hungarian_match(cost: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum-cost one-to-one assignment.

    Args:
        cost: ``(Q, M)`` cost of matching prediction ``q`` to target ``m`` (any device; no gradient
            is needed).
    Returns:
        ``(pred_idx, target_idx)`` int64 ``(min(Q, M),)`` on ``cost``'s device; empty when either side is.
    """
    if cost.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=cost.device)
        return empty, empty
    c = cost.detach().to(torch.float64).cpu().numpy()
    c = np.nan_to_num(c, nan=1e6, posinf=1e6, neginf=-1e6)
    rows, cols = linear_sum_assignment(c)
    return (torch.as_tensor(rows, dtype=torch.int64, device=cost.device),
            torch.as_tensor(cols, dtype=torch.int64, device=cost.device))
