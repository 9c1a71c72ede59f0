"""Occupancy loss: class-weighted cross-entropy + Lovász-softmax, per sample, inside a valid mask.

Labels (occupancy ids): 0 ignore, 1..16 semantic classes, 17 empty, 255 occupied of unknown class.

- Voxels with a known class (1..17) inside the mask: weighted negative log-likelihood of their class
  and the Lovász-softmax over the 17 predicted classes (classes present in the sample's labels).
- Voxels of unknown class (255) supervise geometry only: ``-log P(occupied)`` with weight 1, no
  Lovász term.
- Everything else (0, outside the mask) is ignored.

The per-sample cross-entropy is ``Σ w·nll / Σ w`` over the supervised voxels (PyTorch's convention
for weighted means). A sample without supervised voxels gets 0 and ``has = False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from datatools.classes import OCC_EMPTY
from datatools.supervision import OCC_UNKNOWN
from model.nn.occupancy import EMPTY_CHANNEL, NUM_OCC_CHANNELS

__all__ = ["OccupancyLossValues", "occupancy_loss", "lovasz_softmax", "lovasz_softmax_reference",
           "class_weights_from_counts"]


@dataclass(frozen=True)
class OccupancyLossValues:
    """Per-sample occupancy losses.

    Attributes:
        ce: ``(B,)`` weighted cross-entropy.
        lovasz: ``(B,)`` Lovász-softmax (0 when ``lovasz`` was not requested).
        has: ``(B,)`` bool, the sample had at least one supervised voxel.
    """

    ce: Tensor
    lovasz: Tensor
    has: Tensor


def occupancy_loss(log_probs: Tensor, labels: Tensor, valid: Tensor, class_weights: Tensor | None = None,
                   with_lovasz: bool = True) -> OccupancyLossValues:
    """Per-sample occupancy losses.

    Args:
        log_probs: ``(B, X, Y, Z, 17)`` log class probabilities (ids 1..16, empty).
        labels: ``(B, X, Y, Z)`` int64 occupancy ids (0, 1..17, 255), same grid.
        valid: ``(B, X, Y, Z)`` bool, voxels that may be supervised.
        class_weights: ``(17,)`` cross-entropy weights or None (all 1).
        with_lovasz: compute the Lovász term.
    """
    b = log_probs.shape[0]
    lp = log_probs.reshape(b, -1, NUM_OCC_CHANNELS)
    lab = labels.reshape(b, -1)
    val = valid.reshape(b, -1)
    if class_weights is None:
        class_weights = torch.ones(NUM_OCC_CHANNELS, dtype=lp.dtype, device=lp.device)
    class_weights = class_weights.to(lp.dtype)
    ces, lovs, has = [], [], []
    for i in range(b):
        known = val[i] & (lab[i] >= 1) & (lab[i] <= OCC_EMPTY)
        geom = val[i] & (lab[i] == OCC_UNKNOWN)
        target = lab[i][known] - 1
        lp_known = lp[i][known]
        nll = -lp_known.gather(1, target[:, None])[:, 0]
        w = class_weights[target]
        log_occ = torch.logsumexp(lp[i][geom][:, :EMPTY_CHANNEL], dim=-1)
        num = (w * nll).sum() - log_occ.sum()
        den = w.sum() + geom.sum().to(lp.dtype)
        ces.append(num / den.clamp_min(1e-6))
        has.append(bool(known.any() or geom.any()))
        if with_lovasz and known.any():
            lovs.append(lovasz_softmax(lp_known.exp(), target))
        else:
            lovs.append(lp.new_zeros(()))
    return OccupancyLossValues(torch.stack(ces), torch.stack(lovs),
                               torch.tensor(has, dtype=torch.bool, device=lp.device))


def lovasz_softmax(probs: Tensor, target: Tensor) -> Tensor:
    """Lovász-softmax loss (Berman et al. 2018) averaged over the classes present in ``target``.

    Args:
        probs: ``(V, C)`` class probabilities.
        target: ``(V,)`` int64 class indices in ``[0, C)``.
    Returns:
        Scalar; 0 when ``V == 0``.
    """
    if probs.shape[0] == 0:
        return probs.sum() * 0.0
    present = torch.unique(target)
    # Only present classes enter the mean, so only their columns are sorted.
    fg = (target[:, None] == present[None]).to(probs.dtype)                          # (V, Cp)
    errors = (fg - probs[:, present]).abs()
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True)
    fg_sorted = fg.gather(0, perm)
    gts = fg_sorted.sum(0)
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)
    return (errors_sorted * jaccard).sum(0).mean()


def lovasz_softmax_reference(probs: Tensor, target: Tensor) -> Tensor:
    """Loop-per-class Lovász-softmax, written from the paper's definition (for tests)."""
    losses = []
    for c in range(probs.shape[1]):
        fg = (target == c).to(probs.dtype)
        if fg.sum() == 0:
            continue
        err = (fg - probs[:, c]).abs()
        order = torch.argsort(err, descending=True)
        e, g = err[order], fg[order]
        p = g.sum()
        jac = []
        for k in range(1, len(g) + 1):
            inter = p - g[:k].sum()
            union = p + (1 - g[:k]).sum()
            jac.append(1 - inter / union)
        jac_t = torch.stack(jac)
        grad = torch.cat([jac_t[:1], jac_t[1:] - jac_t[:-1]])
        losses.append((e * grad).sum())
    return torch.stack(losses).mean()


def class_weights_from_counts(counts: list[int] | tuple[int, ...], c: float = 1.02) -> tuple[float, ...]:
    """Cross-entropy weights for ``loss.occ_class_weights`` from label voxel counts.

    ENet's rule ``w = 1 / ln(c + f)`` with ``f`` the class frequency, rescaled to mean 1 (frequent
    classes get weights near 1/ln(c + 1), rare ones up to 1/ln(c)).

    Args:
        counts: 17 voxel counts in the order of the predicted channels (ids 1..16, then empty 17),
            e.g. summed over a label store's training split.
    Returns:
        17 weights.
    """
    if len(counts) != NUM_OCC_CHANNELS:
        raise ValueError(f"need {NUM_OCC_CHANNELS} counts (classes 1..16, empty), got {len(counts)}")
    total = float(sum(counts))
    if total <= 0:
        raise ValueError("counts sum to zero")
    raw = [1.0 / math.log(c + n / total) for n in counts]
    mean = sum(raw) / len(raw)
    return tuple(w / mean for w in raw)
