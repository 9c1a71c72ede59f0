"""The voxel grid: one source of truth for range, voxel size, shape and index <-> coordinate.

Convention (see docs/design.md "Conventions"): the grid is indexed ``[x, y, z]``; voxel ``i`` along an axis
covers ``[min + i * v, min + (i + 1) * v)``; its centre is ``min + (i + 0.5) * v``. Coordinates are
metres in the frame the labels live in (the keyframe's ego frame unless stated otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GridSpec", "DEFAULT_GRID", "SURROUNDOCC_GRID", "OCC3D_GRID", "NAMED_GRIDS"]


@dataclass(frozen=True)
class GridSpec:
    """An axis-aligned voxel grid.

    Attributes:
        range_min: ``(x, y, z)`` lower corner, metres.
        range_max: ``(x, y, z)`` upper corner, metres (exclusive).
        voxel_size: ``(vx, vy, vz)`` edge lengths, metres.
    """

    range_min: tuple[float, float, float] = (-50.0, -50.0, -3.25)
    range_max: tuple[float, float, float] = (50.0, 50.0, 4.75)
    voxel_size: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def __post_init__(self) -> None:
        for name in ("range_min", "range_max", "voxel_size"):
            value = getattr(self, name)
            if len(value) != 3:
                raise ValueError(f"GridSpec.{name} needs 3 values, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if any(v <= 0 for v in self.voxel_size):
            raise ValueError(f"GridSpec.voxel_size must be positive, got {self.voxel_size}")
        extent = np.subtract(self.range_max, self.range_min)
        if np.any(extent <= 0):
            raise ValueError(f"GridSpec range_max must exceed range_min: {self.range_min} .. {self.range_max}")
        counts = extent / np.asarray(self.voxel_size)
        if np.any(np.abs(counts - np.round(counts)) > 1e-6):
            raise ValueError(f"GridSpec range {extent.tolist()} is not a whole number of voxels {self.voxel_size}")

    @classmethod
    def from_range(cls, point_cloud_range: list[float] | tuple[float, ...], voxel_size: float) -> GridSpec:
        """Build from the usual ``[xmin, ymin, zmin, xmax, ymax, zmax]`` list and a cubic voxel size."""
        r = [float(v) for v in point_cloud_range]
        if len(r) != 6:
            raise ValueError(f"point_cloud_range needs 6 values, got {r}")
        return cls(tuple(r[:3]), tuple(r[3:]), (voxel_size,) * 3)  # type: ignore[arg-type]

    @classmethod
    def named(cls, name: str) -> GridSpec:
        """A grid of :data:`NAMED_GRIDS` by name (``default``, ``occ3d``), so that a setting such as
        ``grid=occ3d`` or ``model.label_grid=occ3d`` names it in one word.

        Raises:
            ValueError: an unknown name (the message lists the known ones).
        """
        if name not in NAMED_GRIDS:
            raise ValueError(f"unknown grid name {name!r} (known: {', '.join(NAMED_GRIDS)})")
        return NAMED_GRIDS[name]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Number of voxels along ``x, y, z``, e.g. ``(200, 200, 16)``."""
        extent = np.subtract(self.range_max, self.range_min) / np.asarray(self.voxel_size)
        return tuple(int(round(v)) for v in extent)  # type: ignore[return-value]

    @property
    def num_voxels(self) -> int:
        sx, sy, sz = self.shape
        return sx * sy * sz

    @property
    def point_cloud_range(self) -> list[float]:
        """``[xmin, ymin, zmin, xmax, ymax, zmax]`` in metres."""
        return [*self.range_min, *self.range_max]

    def to_dict(self) -> dict:
        return {"range_min": list(self.range_min), "range_max": list(self.range_max),
                "voxel_size": list(self.voxel_size), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> GridSpec:
        grid = cls(tuple(d["range_min"]), tuple(d["range_max"]), tuple(d["voxel_size"]))
        if "shape" in d and list(d["shape"]) != list(grid.shape):
            raise ValueError(f"GridSpec shape {d['shape']} disagrees with its range and voxel size {grid.shape}")
        return grid

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Mask of points inside the range.

        Args:
            points: ``(N, 3)`` metres, grid frame.
        Returns:
            ``(N,)`` bool.
        """
        p = np.asarray(points)[:, :3]
        return np.all((p >= np.asarray(self.range_min)) & (p < np.asarray(self.range_max)), axis=1)

    def points_to_index(self, points: np.ndarray) -> np.ndarray:
        """Integer voxel index of each point (may lie outside ``[0, shape)``; use :meth:`contains`).

        Args:
            points: ``(N, 3)`` metres, grid frame.
        Returns:
            ``(N, 3)`` int64 ``[ix, iy, iz]``.
        """
        p = np.asarray(points, dtype=np.float64)[:, :3]
        return np.floor((p - np.asarray(self.range_min)) / np.asarray(self.voxel_size)).astype(np.int64)

    def index_to_center(self, index: np.ndarray) -> np.ndarray:
        """Centre of voxels ``(N, 3)`` int -> ``(N, 3)`` float64 metres, grid frame."""
        idx = np.asarray(index, dtype=np.float64)
        return np.asarray(self.range_min) + (idx + 0.5) * np.asarray(self.voxel_size)

    def valid_index(self, index: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: index inside ``[0, shape)`` on every axis."""
        idx = np.asarray(index)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)

    def flat_index(self, index: np.ndarray) -> np.ndarray:
        """Row-major flat index of ``(N, 3)`` in-range voxel indices -> ``(N,)`` int64."""
        idx = np.asarray(index, dtype=np.int64)
        return np.ravel_multi_index((idx[:, 0], idx[:, 1], idx[:, 2]), self.shape)

    def voxel_centers(self) -> np.ndarray:
        """Centres of all voxels, ``(X, Y, Z, 3)`` float64 metres, indexed ``[x, y, z]``."""
        axes = [self.range_min[a] + (np.arange(self.shape[a]) + 0.5) * self.voxel_size[a] for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def voxelize(self, points: np.ndarray) -> np.ndarray:
        """Unique in-range voxel indices hit by ``points`` ``(N, 3)`` -> ``(M, 3)`` int64, sorted."""
        idx = self.points_to_index(points)
        idx = idx[self.valid_index(idx)]
        return np.unique(idx, axis=0) if len(idx) else idx.reshape(0, 3)


DEFAULT_GRID = GridSpec()
"""The native label grid, keyframe ego frame: ``[-50, -50, -3.25, 50, 50, 4.75]`` m, 0.5 m voxels,
shape ``(200, 200, 16)``. It holds SurroundOcc's physical volume (its ``z`` range ``[-5, 3]`` is in
the LiDAR frame, whose origin is 1.84 m above the ego origin on the ground) with the road, at
``z`` about 0, inside the layer ``[-0.25, 0.25)`` instead of on a boundary; 3 layers lie below
the road and 9 above it (the top at 4.75 m holds bus and truck roofs, canopies and poles)."""

SURROUNDOCC_GRID = GridSpec((-50.0, -50.0, -5.0), (50.0, 50.0, 3.0), (0.5, 0.5, 0.5))
"""SurroundOcc's grid, **in the keyframe's LiDAR frame**: ``[-50, -50, -5, 50, 50, 3]`` m, 0.5 m
voxels, shape ``(200, 200, 16)``; the grid of the SurroundOcc export."""

OCC3D_GRID = GridSpec((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (0.4, 0.4, 0.4))
"""Occ3D-nuScenes' grid: ``[-40, -40, -1, 40, 40, 5.4]`` m, 0.4 m voxels, shape ``(200, 200, 16)``."""

NAMED_GRIDS: dict[str, GridSpec] = {"default": DEFAULT_GRID, "occ3d": OCC3D_GRID}
"""The ego-frame label grids a setting can name (``build-occ --set grid=occ3d``); SurroundOcc's is
LiDAR-frame, an export's grid only, and not among them."""
