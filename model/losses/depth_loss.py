"""Camera-depth losses: the lifter's depth bins and classes against the keyframe's LiDAR points.

The ``camera_depth`` label group gives, per sample, LiDAR points projected into the cameras (pixel
``u, v`` after the batch's image transform, depth along the optical axis, lidarseg class). Each point
falls in one feature cell of the lifter's level; a cell's target is its **nearest** point (the surface
the camera sees first, which is where the lifter's Gaussian should sit):

- depth: cross-entropy of the cell's depth logits against the bin holding that depth (points outside
  ``[depth_min, depth_max)`` are not targets);
- semantics: cross-entropy of the cell's class logits against that point's class, where it is a
  semantic class (ids 1..16; 0 ignore and 255 unknown give no class target).

Both are means over a sample's target cells (a sample without any gets no term), so every sample
weighs the same whatever its point count. BEVDepth's lesson: these dense 2D targets make the camera
geometry learnable from little data, long before the 3D losses alone would.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

from datatools.classes import SEMANTIC_CLASSES

__all__ = ["CellTargets", "CellPoints", "nearest_cell_points", "cell_targets", "depth_losses"]


@dataclass(frozen=True)
class CellTargets:
    """Per-cell targets of one sample.

    Attributes:
        cell: ``(K,)`` int64 flat index ``(camera * h + row) * w + column`` of the cells with a target.
        depth_bin: ``(K,)`` int64 bin of the nearest point's depth, -1 outside the bins' range.
        semantics: ``(K,)`` int64 class channel (occupancy id - 1) of the nearest point, -1 for none.
    """

    cell: Tensor
    depth_bin: Tensor
    semantics: Tensor


@dataclass(frozen=True)
class CellPoints:
    """The nearest LiDAR point of every feature cell that holds one (one sample).

    Attributes:
        cell: ``(K,)`` int64 flat index ``(camera * h + row) * w + column``, increasing.
        depth: ``(K,)`` float32 the nearest point's depth along the optical axis, metres.
        semantics: ``(K,)`` int64 class channel (occupancy id - 1) of that point, -1 for none.
    """

    cell: Tensor
    depth: Tensor
    semantics: Tensor


def nearest_cell_points(points: Tensor, camera: Tensor, semantics: Tensor, cells_hw: tuple[int, int],
                        stride: tuple[float, float], num_cameras: int) -> CellPoints:
    """The nearest point of every feature cell that holds one.

    Args:
        points: ``(P, 3)`` float ``u, v, depth`` (pixels of the batch's images, metres).
        camera: ``(P,)`` int64 camera index, -1 for padding.
        semantics: ``(P,)`` int64 occupancy ids (0 ignore, 1..16, 255 unknown).
        cells_hw: ``(h, w)`` feature cells per camera; stride: ``(sy, sx)`` pixels per cell.
        num_cameras: cameras per sample.
    """
    h, w = cells_hw
    row = torch.floor((points[:, 1] + 0.5) / stride[0]).to(torch.int64)
    col = torch.floor((points[:, 0] + 0.5) / stride[1]).to(torch.int64)
    depth = points[:, 2].float()
    keep = (camera >= 0) & (camera < num_cameras) & (row >= 0) & (row < h) & (col >= 0) & (col < w) & (depth > 0)
    flat = ((camera * h + row) * w + col)[keep]
    depth, sem = depth[keep], semantics[keep]
    cells, inverse = torch.unique(flat, return_inverse=True)
    nearest = torch.full((cells.numel(),), float("inf"), device=depth.device).scatter_reduce(
        0, inverse, depth, reduce="amin")
    is_nearest = depth == nearest[inverse]
    # Among the points at a cell's nearest depth (ties are rare), the largest class id: deterministic.
    cls = torch.where(is_nearest, sem, torch.zeros_like(sem))
    cell_cls = torch.zeros(cells.numel(), dtype=torch.int64, device=depth.device).scatter_reduce(
        0, inverse, cls.to(torch.int64), reduce="amax")
    num_classes = len(SEMANTIC_CLASSES)
    channel = torch.where((cell_cls >= 1) & (cell_cls <= num_classes), cell_cls - 1, torch.full_like(cell_cls, -1))
    return CellPoints(cells, nearest, channel)


def cell_targets(points: Tensor, camera: Tensor, semantics: Tensor, cells_hw: tuple[int, int],
                 stride: tuple[float, float], num_cameras: int, edges: Tensor) -> CellTargets:
    """The depth bin and class of every cell's nearest point (:func:`nearest_cell_points`).

    Args:
        points, camera, semantics, cells_hw, stride, num_cameras: as :func:`nearest_cell_points`.
        edges: ``(D + 1,)`` increasing depth-bin edges, metres.
    Returns:
        :class:`CellTargets`, cells in increasing order.
    """
    near = nearest_cell_points(points, camera, semantics, cells_hw, stride, num_cameras)
    edges = edges.to(near.depth.device)
    b = torch.bucketize(near.depth, edges, right=True) - 1
    b = torch.where((near.depth >= edges[0]) & (near.depth < edges[-1]), b, torch.full_like(b, -1))
    return CellTargets(near.cell, b, near.semantics)


def depth_losses(depth_logits: Tensor, semantic_logits: Tensor, targets: CellTargets,
                 class_balanced: bool = False) -> tuple[Tensor | None, Tensor | None]:
    """Depth-bin and class cross-entropy of one sample.

    Args:
        depth_logits: ``(C, D, h, w)``; semantic_logits: ``(C, 16, h, w)``.
        targets: the sample's :func:`cell_targets`.
        class_balanced: average each term within every class of the cells' nearest points first (cells
            without a class form one group), then over those groups, so the road's thousand cells and a
            car's forty weigh the same; else one mean over the cells.
    Returns:
        ``(depth, semantics)`` scalar means over the target cells, None where the sample has none.
    """
    c, d, h, w = depth_logits.shape
    dl = depth_logits.permute(0, 2, 3, 1).reshape(c * h * w, d)[targets.cell]
    sl = semantic_logits.permute(0, 2, 3, 1).reshape(c * h * w, -1)[targets.cell]
    has_d, has_s = targets.depth_bin >= 0, targets.semantics >= 0
    depth = sem = None
    if bool(has_d.any()):
        ce = F.cross_entropy(dl[has_d].float(), targets.depth_bin[has_d], reduction="none")
        depth = _group_mean(ce, targets.semantics[has_d]) if class_balanced else ce.mean()
    if bool(has_s.any()):
        ce = F.cross_entropy(sl[has_s].float(), targets.semantics[has_s], reduction="none")
        sem = _group_mean(ce, targets.semantics[has_s]) if class_balanced else ce.mean()
    return depth, sem


def _group_mean(values: Tensor, groups: Tensor) -> Tensor:
    """The mean over groups of each group's mean: ``(K,)`` values, ``(K,)`` int group ids (any, -1 too)."""
    ids, inverse = torch.unique(groups, return_inverse=True)
    sums = values.new_zeros(ids.numel()).index_add(0, inverse, values)
    counts = values.new_zeros(ids.numel()).index_add(0, inverse, torch.ones_like(values))
    return (sums / counts).mean()
