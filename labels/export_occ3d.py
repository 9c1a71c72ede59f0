"""Occ3D-nuScenes export: ``<out>/occ3d/gts/<scene>/<sample_token>/labels.npz`` per keyframe.

Occ3D's loaders read ``gts/<scene name>/<sample token>/labels.npz`` holding ``semantics``,
``mask_lidar`` and ``mask_camera``, each ``(200, 200, 16)`` uint8 indexed ``[x, y, z]`` on the
ego-frame grid ``[-40, -40, -1, 40, 40, 5.4]`` m at 0.4 m (:data:`datatools.grid.OCC3D_GRID`); the
masks are 1 where a LiDAR ray / a camera observed the voxel. Its 18 class ids: 0 others, 1 barrier,
2 bicycle, 3 bus, 4 car, 5 construction_vehicle, 6 motorcycle, 7 pedestrian, 8 traffic_cone,
9 trailer, 10 truck, 11 driveable_surface, 12 other_flat, 13 sidewalk, 14 terrain, 15 manmade,
16 vegetation, 17 free. Ids 1..16 are this project's (SurroundOcc's) classes unchanged and 17 free
is our empty; our 0 (noise / ignore) and 255 (occupied, class unknown: no lidarseg) have no Occ3D
class and become 0 ``others``. The export is written only for labels built on Occ3D's grid
(``build-occ --set grid=occ3d``); a mask the build could not make (no camera, an unreadable scan)
is written as zeros, i.e. nothing observed. ``L/occ3d`` can be used as Occ3D's data folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from datatools.classes import OCC_CLASSES, OCC_EMPTY
from datatools.grid import OCC3D_GRID, GridSpec

__all__ = ["EXPORT_NAME", "OCC3D_CLASSES", "OCC3D_FREE", "OCC3D_OTHERS", "occ3d_path", "occ3d_arrays",
           "grid_problem"]

EXPORT_NAME = "occ3d"
OCC3D_CLASSES: tuple[str, ...] = ("others",) + OCC_CLASSES[1:OCC_EMPTY] + ("free",)
"""Occ3D-nuScenes' class names by id (18: 0 others .. 16 vegetation, 17 free)."""
OCC3D_OTHERS = 0
OCC3D_FREE = 17


def occ3d_path(out: Path | str, scene: str, sample_token: str) -> Path:
    """``<out>/occ3d/gts/<scene>/<sample_token>/labels.npz``."""
    return Path(out) / EXPORT_NAME / "gts" / scene / sample_token / "labels.npz"


def grid_problem(grid: GridSpec) -> Optional[str]:
    """Why labels on ``grid`` cannot be exported in Occ3D's layout, or None when they can."""
    if grid == OCC3D_GRID:
        return None
    return (f"the occ3d export needs labels on Occ3D's grid {OCC3D_GRID.point_cloud_range} m at "
            f"{OCC3D_GRID.voxel_size[0]} m, not {grid.point_cloud_range} m at {grid.voxel_size}: build with "
            "--set grid=occ3d")


def occ3d_arrays(semantics: np.ndarray, mask_lidar: Optional[np.ndarray],
                 mask_camera: Optional[np.ndarray]) -> dict[str, np.ndarray]:
    """One keyframe's Occ3D arrays.

    Args:
        semantics: ``OCC3D_GRID.shape`` uint8, this project's ids (17 empty, 0 ignore, 255 unknown).
        mask_lidar, mask_camera: ``OCC3D_GRID.shape`` 0/1, or None when not built (zeros are written).
    Returns:
        ``semantics`` (Occ3D ids), ``mask_lidar``, ``mask_camera``: ``(200, 200, 16)`` uint8 each.
    Raises:
        ValueError: a grid of another shape.
    """
    shape = OCC3D_GRID.shape
    if semantics.shape != shape:
        raise ValueError(f"Occ3D labels are {shape}, got semantics of shape {semantics.shape}")
    out = semantics.astype(np.uint8, copy=True)
    out[(out > OCC3D_FREE)] = OCC3D_OTHERS  # 255: occupied with its class unknown
    masks = {}
    for name, mask in (("mask_lidar", mask_lidar), ("mask_camera", mask_camera)):
        if mask is not None and mask.shape != shape:
            raise ValueError(f"Occ3D {name} is {shape}, got {mask.shape}")
        masks[name] = np.zeros(shape, np.uint8) if mask is None else (np.asarray(mask) != 0).astype(np.uint8)
    return {"semantics": out, **masks}
