"""Planning metrics: L2 displacement and collision rate at 1 s / 2 s / 3 s.

Two conventions coexist in the literature and give different numbers for the same planner; both
are reported, named for what they compute:

- ``prefix_mean`` (ST-P3 / VAD): the value at horizon N s is the mean over the first 2N waypoints
  (waypoints are 0.5 s apart), then averaged over samples.
- ``at_time`` (UniAD's default): the value at horizon N s is the one at waypoint 2N only.

"avg" is the mean of the 1 s, 2 s and 3 s values in either convention.

Collision (VAD's construction): the ego footprint is a 4.084 m x 1.85 m rectangle whose centre lies
0.5 m ahead of the waypoint along +x (the waypoint is the LiDAR origin, which sits behind the car's
centre); it is translated to each waypoint but not rotated. Obstacles are the future ground-truth
vehicle and pedestrian boxes at the same future step, rasterised on a 0.5 m BEV grid (a cell is
occupied when its centre lies inside a box footprint). A step collides when any occupied cell centre
lies inside the ego rectangle. Steps where the ground-truth trajectory itself collides (label noise)
are excluded: they count as non-colliding in the numerator, as in the reference implementations, so
that the published numbers stay comparable. All coordinates are metres in the keyframe's ego frame
(x forward, y left).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from datatools.classes import DETECTION_CLASSES
from datatools.grid import DEFAULT_GRID, GridSpec

__all__ = [
    "EGO_LENGTH", "EGO_WIDTH", "EGO_CENTER_AHEAD", "HORIZONS_S", "OBSTACLE_DETECTION_CLASSES",
    "BevGrid", "rasterise_footprints", "future_obstacles", "ego_collisions", "PlanningResult",
    "PlanningAccumulator",
]

EGO_LENGTH = 4.084
"""Ego footprint length along +x, metres (VAD / ST-P3)."""
EGO_WIDTH = 1.85
"""Ego footprint width along +y, metres."""
EGO_CENTER_AHEAD = 0.5
"""The footprint's centre lies this far ahead (+x) of the waypoint, metres."""
HORIZONS_S: tuple[int, ...] = (1, 2, 3)
"""Reported horizons in seconds; waypoint ``2N`` (1-based) is N seconds ahead."""
OBSTACLE_DETECTION_CLASSES: tuple[int, ...] = tuple(
    DETECTION_CLASSES.index(n) for n in
    ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle", "pedestrian"))
"""Detection labels that count as obstacles: every vehicle class and pedestrians (not barriers or cones)."""


@dataclass(frozen=True)
class BevGrid:
    """The BEV raster the collision check uses.

    Attributes:
        range_min: ``(x, y)`` lower corner, metres, ego frame.
        shape: ``(X, Y)`` cells.
        cell: cell edge, metres.
    """

    range_min: tuple[float, float] = (-50.0, -50.0)
    shape: tuple[int, int] = (200, 200)
    cell: float = 0.5

    @classmethod
    def from_grid(cls, grid: GridSpec = DEFAULT_GRID, cell: float = 0.5) -> BevGrid:
        """The xy extent of a voxel grid, rasterised at ``cell`` metres."""
        extent = np.subtract(grid.range_max[:2], grid.range_min[:2])
        return cls((grid.range_min[0], grid.range_min[1]), tuple(int(round(e / cell)) for e in extent), cell)

    def centers(self, axis: int) -> np.ndarray:
        """Cell centres along ``axis`` (0 = x, 1 = y), ``(shape[axis],)`` float64 metres."""
        return self.range_min[axis] + (np.arange(self.shape[axis]) + 0.5) * self.cell

    def index_range(self, lo: float, hi: float, axis: int) -> tuple[int, int]:
        """Half-open index range of the cells whose centres lie in ``[lo, hi]`` along ``axis``."""
        first = int(np.ceil((lo - self.range_min[axis]) / self.cell - 0.5 - 1e-9))
        last = int(np.floor((hi - self.range_min[axis]) / self.cell - 0.5 + 1e-9))
        return max(first, 0), min(last + 1, self.shape[axis])


def rasterise_footprints(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray,
                         bev: BevGrid = BevGrid()) -> np.ndarray:
    """Rasterise rotated box footprints.

    Args:
        centers: ``(N, 2)`` box centres ``(x, y)``, metres, ego frame.
        sizes: ``(N, 2)`` ``(l, w)`` metres (l along the heading).
        yaws: ``(N,)`` radians, counter-clockwise from +x.
        bev: the raster.
    Returns:
        ``(X, Y)`` bool: cells whose centre lies inside (boundary inclusive) some footprint.
    """
    out = np.zeros(bev.shape, dtype=bool)
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 2)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    xs, ys = bev.centers(0), bev.centers(1)
    for (cx, cy), (length, width), yaw in zip(centers, sizes, yaws):
        # Only the cells inside the footprint's bounding circle need the exact test.
        r = 0.5 * float(np.hypot(length, width))
        i0, i1 = bev.index_range(cx - r, cx + r, 0)
        j0, j1 = bev.index_range(cy - r, cy + r, 1)
        if i0 >= i1 or j0 >= j1:
            continue
        dx = xs[i0:i1, None] - cx
        dy = ys[None, j0:j1] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        along = c * dx + s * dy
        across = -s * dx + c * dy
        inside = (np.abs(along) <= length / 2 + 1e-9) & (np.abs(across) <= width / 2 + 1e-9)
        out[i0:i1, j0:j1] |= inside
    return out


def future_obstacles(boxes: np.ndarray, labels: np.ndarray, future_xy: np.ndarray, future_mask: np.ndarray,
                     bev: BevGrid = BevGrid()) -> np.ndarray:
    """BEV occupancy of ground-truth vehicles and pedestrians at each future step.

    Each box keeps its current size and heading and is moved to its future centre (the labels carry
    future positions, not future headings).

    Args:
        boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` current boxes, ego frame.
        labels: ``(N,)`` detection class index (``-1`` ignored).
        future_xy: ``(N, T, 2)`` absolute future centres ``(x, y)``, current ego frame.
        future_mask: ``(N, T)`` bool, which future positions are known.
        bev: the raster.
    Returns:
        ``(T, X, Y)`` bool.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    future_xy = np.asarray(future_xy, np.float64).reshape(len(boxes), -1, 2)
    future_mask = np.asarray(future_mask, bool).reshape(len(boxes), -1)
    keep = np.isin(np.asarray(labels).reshape(-1), OBSTACLE_DETECTION_CLASSES)
    steps = future_xy.shape[1]
    out = np.zeros((steps, *bev.shape), dtype=bool)
    for t in range(steps):
        sel = keep & future_mask[:, t]
        if sel.any():
            out[t] = rasterise_footprints(future_xy[sel, t], boxes[sel, 3:5], boxes[sel, 6], bev)
    return out


def ego_collisions(trajectory: np.ndarray, obstacles: np.ndarray, bev: BevGrid = BevGrid()) -> np.ndarray:
    """Whether the ego footprint at each waypoint overlaps an obstacle cell.

    Args:
        trajectory: ``(T, 2+)`` waypoints ``(x, y, ...)``, metres, ego frame.
        obstacles: ``(T, X, Y)`` bool BEV occupancy at the same steps.
        bev: the raster ``obstacles`` lives on.
    Returns:
        ``(T,)`` bool.
    """
    traj = np.asarray(trajectory, np.float64)
    out = np.zeros(len(traj), dtype=bool)
    for t, (x, y) in enumerate(traj[:, :2]):
        cx = x + EGO_CENTER_AHEAD
        i0, i1 = bev.index_range(cx - EGO_LENGTH / 2, cx + EGO_LENGTH / 2, 0)
        j0, j1 = bev.index_range(y - EGO_WIDTH / 2, y + EGO_WIDTH / 2, 1)
        if i0 < i1 and j0 < j1:
            out[t] = bool(obstacles[t, i0:i1, j0:j1].any())
    return out


@dataclass(frozen=True)
class PlanningResult:
    """Planning metrics. Keys of the dicts are ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``.

    Attributes:
        l2_prefix_mean / l2_at_time: metres.
        collision_prefix_mean / collision_at_time: fractions in ``[0, 1]`` (tables show percent).
        num_samples: samples counted at each horizon (those whose first 2N GT waypoints are valid).
        num_collision_samples: of those, the ones with agent futures (collision needs them).
        gt_collision_steps: waypoints excluded because the GT trajectory itself collides.
    """

    l2_prefix_mean: dict[str, float]
    l2_at_time: dict[str, float]
    collision_prefix_mean: dict[str, float]
    collision_at_time: dict[str, float]
    num_samples: dict[str, int]
    num_collision_samples: dict[str, int]
    gt_collision_steps: int

    def to_dict(self) -> dict:
        return {"l2": {"prefix_mean": self.l2_prefix_mean, "at_time": self.l2_at_time},
                "collision_rate": {"prefix_mean": self.collision_prefix_mean, "at_time": self.collision_at_time},
                "num_samples": self.num_samples, "num_collision_samples": self.num_collision_samples,
                "gt_collision_steps": self.gt_collision_steps}


@dataclass
class PlanningAccumulator:
    """Accumulates planning errors sample by sample; :meth:`result` gives the dataset metrics."""

    bev: BevGrid = field(default_factory=BevGrid)
    _l2: dict = field(default_factory=lambda: {h: {"prefix_mean": [], "at_time": []} for h in HORIZONS_S})
    _col: dict = field(default_factory=lambda: {h: {"prefix_mean": [], "at_time": []} for h in HORIZONS_S})
    _gt_collision_steps: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, gt_mask: np.ndarray, obstacles: Optional[np.ndarray]) -> None:
        """Add one sample.

        Args:
            pred: ``(T, 2+)`` planned waypoints (x, y, ...), metres, ego frame, 0.5 s apart (T >= 6).
            gt: ``(T, 2+)`` ground-truth waypoints, same frame.
            gt_mask: ``(T,)`` bool validity of the GT waypoints.
            obstacles: ``(T, X, Y)`` bool, see :func:`future_obstacles`; None when the sample has no
                agent futures (it then counts for L2 only).
        """
        pred = np.asarray(pred, np.float64)[:, :2]
        gt = np.asarray(gt, np.float64)[:, :2]
        gt_mask = np.asarray(gt_mask, bool)
        dist = np.linalg.norm(pred - gt, axis=1)
        pred_col = None
        if obstacles is not None:
            gt_col = ego_collisions(gt, obstacles, self.bev)
            pred_col = ego_collisions(pred, obstacles, self.bev) & ~gt_col
            self._gt_collision_steps += int((gt_col & gt_mask).sum())
        for h in HORIZONS_S:
            n = 2 * h
            if len(gt_mask) < n or not gt_mask[:n].all():
                continue
            self._l2[h]["prefix_mean"].append(dist[:n].mean())
            self._l2[h]["at_time"].append(dist[n - 1])
            if pred_col is not None:
                self._col[h]["prefix_mean"].append(pred_col[:n].mean())
                self._col[h]["at_time"].append(float(pred_col[n - 1]))

    def result(self) -> PlanningResult:
        """The metrics over every sample added so far (NaN where no sample was valid)."""
        def table(store: dict, conv: str) -> dict[str, float]:
            vals = {f"{h}s": float(np.mean(store[h][conv])) if store[h][conv] else float("nan")
                    for h in HORIZONS_S}
            vals["avg"] = float(np.mean([vals[f"{h}s"] for h in HORIZONS_S]))
            return vals

        return PlanningResult(
            l2_prefix_mean=table(self._l2, "prefix_mean"), l2_at_time=table(self._l2, "at_time"),
            collision_prefix_mean=table(self._col, "prefix_mean"),
            collision_at_time=table(self._col, "at_time"),
            num_samples={f"{h}s": len(self._l2[h]["at_time"]) for h in HORIZONS_S},
            num_collision_samples={f"{h}s": len(self._col[h]["at_time"]) for h in HORIZONS_S},
            gt_collision_steps=self._gt_collision_steps)
