"""The supervision flags: which label groups a sample has. One table for the label store, the
shards and the trainer, so that a flag means the same thing everywhere.
"""

from __future__ import annotations

__all__ = ["SUPERVISION_FLAGS", "OCC_UNKNOWN"]

SUPERVISION_FLAGS: tuple[str, ...] = (
    "occupancy",            # semantics grid present (geometry at least)
    "occupancy_semantics",  # every occupied voxel has a class (False: lidarseg missing, partial)
    "mask_lidar",           # LiDAR visibility mask present
    "mask_camera",          # camera visibility mask present
    "flow",                 # per-voxel occupancy flow present
    "future_occupancy",     # at least one valid future occupancy step
    "detection",            # 3D boxes present
    "motion",               # agent future trajectories present
    "planning",             # ego future waypoints present (at least one valid)
    "map",                  # vector map polylines present
    "camera_depth",         # keyframe LiDAR points projected into the cameras present
)
"""Flag names, in a fixed order (manifests and shards list them in this order). New flags are appended,
so that a stored flag list is always a prefix of this one."""

OCC_UNKNOWN = 255
"""Value in a ``semantics`` grid for a voxel known to be occupied whose class is unknown (samples
without lidarseg): it supervises geometry only. 0 is noise/ignore, 17 is empty."""
