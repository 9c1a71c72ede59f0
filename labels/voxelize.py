"""Voxelization of surface samples on a :class:`~datatools.grid.GridSpec` (end of step 4)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from datatools.geometry import transform_points
from datatools.grid import GridSpec

__all__ = ["occupied_voxels", "voxel_mask"]


def voxel_mask(samples: np.ndarray, grid: GridSpec, grid_from_frame: Optional[np.ndarray] = None) -> np.ndarray:
    """Which voxels hold at least one sample.

    Args:
        samples: ``(V, 3)`` metres in some frame.
        grid: the grid, defined in its own frame.
        grid_from_frame: ``(4, 4)`` from the samples' frame to the grid's (None: the same frame).
    Returns:
        ``grid.shape`` bool, indexed ``[x, y, z]``.
    """
    p = np.asarray(samples, np.float64)
    if grid_from_frame is not None:
        p = transform_points(grid_from_frame, p)
    idx = grid.points_to_index(p)
    idx = idx[grid.valid_index(idx)]
    mask = np.zeros(grid.num_voxels, bool)
    mask[grid.flat_index(idx)] = True
    return mask.reshape(grid.shape)


def occupied_voxels(samples: np.ndarray, grid: GridSpec, grid_from_frame: Optional[np.ndarray] = None) -> np.ndarray:
    """Indices of the voxels holding at least one sample, ``(M, 3)`` int64 ``[ix, iy, iz]`` in
    row-major (x, then y, then z) order. Arguments as :func:`voxel_mask`."""
    return np.argwhere(voxel_mask(samples, grid, grid_from_frame)).astype(np.int64)
