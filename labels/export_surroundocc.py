"""SurroundOcc-format export: one ``(N, 4)`` ``[ix, iy, iz, label]`` file per keyframe.

SurroundOcc's loaders read ``<occ root>/samples/<LiDAR file name>.npy`` (the keyframe's
``.pcd.bin`` name with ``.npy`` appended), holding the occupied voxels' integer indices on the
``[-50, -50, -5, 50, 50, 3]`` / 0.5 m grid *in the keyframe's LiDAR frame*, and the label of each:
1..16 classes, 0 "ignore" (their loader maps it to 255). Our ignore (0) and occupied-unknown (255)
voxels are both written with label 0; empty voxels are not written. ``L/surroundocc`` can be used as
SurroundOcc's ``data/nuscenes_occ`` folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datatools.classes import OCC_EMPTY

__all__ = ["EXPORT_NAME", "surroundocc_path", "surroundocc_array"]

EXPORT_NAME = "surroundocc"


def surroundocc_path(out: Path | str, lidar_path: Path | str) -> Path:
    """``<out>/surroundocc/samples/<lidar file name>.npy`` for a keyframe's LiDAR file."""
    return Path(out) / EXPORT_NAME / "samples" / f"{Path(lidar_path).name}.npy"


def surroundocc_array(semantics_lidar: np.ndarray) -> np.ndarray:
    """A semantics grid on the LiDAR-frame grid -> SurroundOcc's ``(N, 4)`` int64 rows
    ``[ix, iy, iz, label]``, in row-major voxel order, empty voxels left out."""
    occupied = semantics_lidar != OCC_EMPTY
    idx = np.argwhere(occupied).astype(np.int64)
    labels = semantics_lidar[occupied].astype(np.int64)
    labels[(labels < 1) | (labels > 16)] = 0
    return np.concatenate([idx, labels[:, None]], axis=1)
