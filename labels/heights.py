"""Consistent ego heights: nuScenes ego poses have translation z = 0 while their rotation carries the
road's pitch and roll, so scans aggregated with the poses as given put one road patch at several
heights on a hill. The default mode recovers each scan's height and uses the corrected poses
everywhere (static map, boxes, future warps, trajectories, flow); ``faithful`` keeps them as given.

Recovery, scan by scan in time order (the first keyframe keeps its height, so the scene frame is
unchanged):

1. *ground registration*: the static points of each scan near its ego's ground plane (``|z| <
   ground_band`` in its ego frame, horizontal range ``ground_reach``) are averaged on ``cell`` cells
   of the global ``(x, y)`` plane; the height step to the previous scan is the median, over the cells
   both scans see, of the previous cell heights minus this scan's, each moved along the local ground
   slope (from the pose's rotation) to the same ``(x, y)``. The ground is what is registered, so a
   body pitch from braking or accelerating (in the rotation, not in the road) is not read as grade.
2. *pitch integration*, when fewer than ``min_cells`` cells are shared (a gap, an unreadable scan):
   the step is the horizontal displacement times the slope of the ground plane of the two poses
   (mean of their rotations' up axes).

Boxes are annotated consistently with each keyframe's z = 0 pose (their annotated z changes by the
same amount as the scans), so they take the same correction as the scan at their time.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

import numpy as np

from datatools.boxes import Boxes3D
from datatools.records import Annotations, Keyframe, LidarSweep

__all__ = ["GroundCells", "HeightConfig", "SceneHeights", "ground_cells", "register_step", "pitch_step",
           "recover_heights"]


@dataclass(frozen=True)
class HeightConfig:
    """Parameters of the height recovery (metres).

    Attributes:
        recover: recover the heights (default mode); False keeps the poses as given, as the faithful
            mode always does.
        cell: ground cell size in the global ``(x, y)`` plane.
        ground_band: a point is a ground candidate when its ego-frame height is within this.
        ground_reach: ... and its horizontal distance to the ego origin is below this.
        min_cells: cells both scans must share for a registration step.
    """

    recover: bool = True
    cell: float = 0.5
    ground_band: float = 0.4
    ground_reach: float = 25.0
    min_cells: int = 30

    def __post_init__(self) -> None:
        for name in ("cell", "ground_band", "ground_reach"):
            if getattr(self, name) <= 0:
                raise ValueError(f"HeightConfig.{name} must be positive, got {getattr(self, name)}")
        if self.min_cells < 1:
            raise ValueError(f"HeightConfig.min_cells must be >= 1, got {self.min_cells}")


@dataclass(frozen=True)
class GroundCells:
    """Ground heights of one scan on global ``(x, y)`` cells.

    Attributes:
        keys: ``(M,)`` int64 cell ids (sorted).
        xyz: ``(M, 3)`` float64 mean position of the ground points of each cell, global frame as
            recorded (before correction).
    """

    keys: np.ndarray
    xyz: np.ndarray

    @classmethod
    def empty(cls) -> GroundCells:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)))


def ground_cells(points_global: np.ndarray, global_from_ego: np.ndarray, config: HeightConfig) -> GroundCells:
    """The ground cells of one scan.

    Args:
        points_global: ``(N, 3)`` static points of the scan, global frame (recorded pose), metres.
        global_from_ego: ``(4, 4)`` the scan's recorded ego pose.
        config: band, reach and cell size.
    """
    p = np.asarray(points_global, np.float64)
    ego_from_global = np.linalg.inv(global_from_ego)
    local = p @ ego_from_global[:3, :3].T + ego_from_global[:3, 3]
    keep = (np.abs(local[:, 2]) < config.ground_band) & (np.hypot(local[:, 0], local[:, 1]) < config.ground_reach)
    p = p[keep]
    if len(p) == 0:
        return GroundCells.empty()
    ij = np.floor(p[:, :2] / config.cell).astype(np.int64)
    keys = (ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF)
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    xyz = np.stack([np.bincount(inv, p[:, a], len(uniq)) for a in range(3)], axis=1) / counts[:, None]
    return GroundCells(uniq, xyz)


def _slope(global_from_ego: np.ndarray) -> np.ndarray:
    """``(2,)`` dz/dx, dz/dy of the ground plane of a pose (the plane normal is its up axis)."""
    up = global_from_ego[:3, 2]
    return -up[:2] / up[2]


def register_step(previous: GroundCells, current: GroundCells, slope: np.ndarray,
                  config: HeightConfig) -> Optional[float]:
    """Height to add to the current scan's pose so its ground meets the previous scan's, or None.

    Args:
        previous, current: ground cells, each as recorded (the previous one's correction is added
            by the caller).
        slope: ``(2,)`` ground slope used to move cell heights to a common ``(x, y)``.
        config: ``min_cells``.
    """
    shared, ia, ib = np.intersect1d(previous.keys, current.keys, assume_unique=True, return_indices=True)
    if len(shared) < config.min_cells:
        return None
    a, b = previous.xyz[ia], current.xyz[ib]
    # the previous cell's height moved along the ground to the current cell's mean (x, y)
    za = a[:, 2] + (b[:, :2] - a[:, :2]) @ slope
    return float(np.median(za - b[:, 2]))


def pitch_step(previous_pose: np.ndarray, current_pose: np.ndarray) -> float:
    """Height gained from one pose to the next along the ground plane their rotations give, metres."""
    d = current_pose[:2, 3] - previous_pose[:2, 3]
    return float(d @ (0.5 * (_slope(previous_pose) + _slope(current_pose))))


@dataclass(frozen=True)
class SceneHeights:
    """Height corrections of a scene's ego poses, per LiDAR scan.

    Attributes:
        timestamps: ``(S,)`` int64 microseconds of every scan, in time order.
        dz: ``(S,)`` float64 metres added to each recorded pose's translation z (0 at the first scan).
        registered: ``(S,)`` bool: the step into this scan came from ground registration (False: pitch
            integration, or the first scan).
    """

    timestamps: np.ndarray
    dz: np.ndarray
    registered: np.ndarray

    @classmethod
    def identity(cls, timestamps: np.ndarray) -> SceneHeights:
        """No correction (the poses as given: the faithful mode)."""
        t = np.asarray(timestamps, np.int64)
        return cls(t, np.zeros(len(t)), np.zeros(len(t), bool))

    def at(self, timestamp_us: int) -> float:
        """Correction at any time (linear between scans, held beyond the ends), metres."""
        if len(self.timestamps) == 0:
            return 0.0
        return float(np.interp(float(timestamp_us), self.timestamps.astype(np.float64), self.dz))

    def pose(self, global_from_ego: np.ndarray, timestamp_us: int) -> np.ndarray:
        """``(4, 4)`` the ego pose at ``timestamp_us`` with its height corrected."""
        out = np.array(global_from_ego, np.float64, copy=True)
        out[2, 3] += self.at(timestamp_us)
        return out

    def sweep(self, sweep: LidarSweep) -> LidarSweep:
        return dataclasses.replace(sweep, global_from_ego=self.pose(sweep.global_from_ego, sweep.timestamp))

    def keyframe(self, keyframe: Keyframe) -> Keyframe:
        """The keyframe with its LiDAR and camera poses corrected."""
        cams = {ch: dataclasses.replace(c, global_from_ego=self.pose(c.global_from_ego, c.timestamp))
                for ch, c in keyframe.cameras.items()}
        return dataclasses.replace(keyframe, lidar=self.sweep(keyframe.lidar), cameras=cams)

    def boxes(self, boxes: Boxes3D, timestamp_us: int) -> Boxes3D:
        """Global boxes annotated against the recorded poses, moved with the scan at their time."""
        center = boxes.center.copy()
        center[:, 2] += self.at(timestamp_us)
        return Boxes3D(center, boxes.size, boxes.yaw, boxes.velocity, boxes.label, boxes.instance)

    def annotations(self, annotations: Annotations, timestamp_us: int) -> Annotations:
        """As :meth:`boxes`, for global-frame :class:`Annotations`."""
        if annotations.frame != "global":
            raise ValueError(f"height correction applies to global annotations, got frame {annotations.frame!r}")
        return dataclasses.replace(annotations, boxes=self.boxes(annotations.boxes, timestamp_us))


def recover_heights(poses: np.ndarray, timestamps: np.ndarray, cells: list, config: HeightConfig) -> SceneHeights:
    """Recover the height of every scan (see the module docstring).

    Args:
        poses: ``(S, 4, 4)`` recorded ``global_from_ego`` of every scan, in time order.
        timestamps: ``(S,)`` int64 microseconds.
        cells: per scan its :class:`GroundCells`, or None for a scan that could not be read.
        config: registration parameters.
    Returns:
        :class:`SceneHeights`.
    """
    n = len(timestamps)
    dz = np.zeros(n)
    registered = np.zeros(n, bool)
    last = 0 if n and cells[0] is not None else None  # index of the last scan with ground cells
    for j in range(1, n):
        step = None
        if cells[j] is not None and last is not None:
            prev = cells[last]
            moved = GroundCells(prev.keys, prev.xyz + np.array([0.0, 0.0, dz[last]]))
            step = register_step(moved, cells[j], _slope(poses[j]), config)
        if step is not None:
            dz[j] = step
            registered[j] = True
        else:  # the recorded z (0 in nuScenes) is subtracted: dz is what the recorded pose lacks
            dz[j] = dz[j - 1] + pitch_step(poses[j - 1], poses[j]) - (poses[j][2, 3] - poses[j - 1][2, 3])
        if cells[j] is not None:
            last = j
    return SceneHeights(np.asarray(timestamps, np.int64), dz, registered)
