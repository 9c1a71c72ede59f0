"""The one frozen configuration of the occupancy label generator (``gaussianad-data build-occ``).

Defaults are SurroundOcc's generator settings where it has one (Poisson depth 10, density quantile
0.1, kNN 20 for normals, a ±3 m ego cube, 0.5 m voxels holding SurroundOcc's volume, boxes
enlarged by 10 % and lowered by 0.1 m for the cut-out). The remaining fields are this project's
additions (the fast default mode's downsampling and cell sizes, the semantic distance cap, the crop
margin); each docstring says why. The whole dataclass is recorded in the label store's manifest and
its :meth:`OccConfig.fingerprint` decides whether finished scenes can be reused on a re-run.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace

from datatools.config_io import from_dict, to_dict
from datatools.grid import DEFAULT_GRID, GridSpec
from labels.heights import HeightConfig

__all__ = ["OccConfig", "MODES"]

MODES: tuple[str, ...] = ("default", "faithful")
"""``default``: every scan's ego height is recovered (:mod:`labels.heights`) and the corrected poses
are used throughout; the static map is meshed once per scene and every object once in its own box
frame, then placed per keyframe. ``faithful``: the poses as given (z = 0 in nuScenes) and
SurroundOcc's loop, one Poisson reconstruction of the whole merged cloud per keyframe. Both share
aggregation, voxelization and semantics."""


@dataclass(frozen=True)
class OccConfig:
    """Parameters of occupancy label generation. Lengths in metres.

    Attributes:
        mode: one of :data:`MODES`.
        grid: the output grid, in the keyframe's ego frame.
        ego_half_extent: half-size of the cube around the LiDAR (sensor frame) whose points are
            dropped as the ego vehicle's own returns (SurroundOcc: 3 m).
        box_scale: factor on box sizes for the object cut-out, so that points on an object's
            surface are not left in the static map (SurroundOcc: 1.1).
        box_lower: the enlarged box's bottom is lowered by this much (SurroundOcc: 0.1 m).
        min_points_to_crop_object: an object's accumulated cloud, placed at a keyframe's box, is
            cropped to that (enlarged) box only when it has at least this many points (SurroundOcc: 5).
        extrapolate_unmatched_boxes: at a sweep, an instance annotated in only one of the two
            surrounding keyframes is moved along its velocity instead of being taken as is (the
            devkit returns the next keyframe's box unchanged, metres off for moving objects) or
            dropped (so its points would smear into the static map).
        normals_knn: neighbours for normal estimation (SurroundOcc: 20).
        poisson_depth: octree depth of Poisson reconstruction over one keyframe's crop (SurroundOcc:
            10; the faithful mode uses it as is).
        density_quantile: vertices whose Poisson density is below this quantile are dropped
            (SurroundOcc: 0.1).
        poisson_threads: threads for Poisson. Its output depends on the thread count, so it is
            pinned (1 by default) to make labels independent of the number of workers; the
            parallelism is across scenes.
        crop_margin: the merged cloud is cropped to the grid range grown by this margin before
            meshing (0 reproduces SurroundOcc's crop exactly); the margin keeps Poisson's open
            boundary out of the grid and covers the LiDAR-frame grid of the SurroundOcc export.
        static_downsample: default mode: the static map is averaged on cells of this size before
            normals and meshing (0 keeps every point); 0.2 m keeps several samples per 0.5 m voxel.
        static_cell: default mode: the Poisson depth of the scene-wide static mesh is chosen so its
            finest octree cell is at most this size, whatever the scene's extent (depth 9 for a
            200 m scene). ``poisson_depth`` 10 over a 100 m crop, as in the faithful mode, means
            0.1 m cells; over a whole scene that costs minutes, and the quality benchmark shows no
            gain over 0.5 m cells once the points themselves are kept (``include_points``).
        max_static_depth: upper bound on that depth (memory and time).
        object_downsample: default mode: cell for averaging an object's box-frame cloud.
        object_cell: default mode: finest octree cell of the objects' meshes (all objects of a scene
            are meshed in one reconstruction, laid out side by side).
        min_object_points_to_mesh: default mode: an object with fewer accumulated points is not
            meshed; its points themselves mark its voxels.
        include_points: default mode: the voxels of the aggregated points themselves are occupied
            too (points lie on surfaces; the mesh only adds between them).
        heights: default mode: the ego height recovery (ground registration between scans).
        semantic_max_distance: an occupied voxel takes the class of its nearest labelled point when
            that point is within this distance of the voxel centre, plus ``semantic_reach_per_metre``
            per metre of horizontal range (SurroundOcc has no cap; a fixed 1 m cap left 15 % of the
            occupied voxels without a class, in stripes between far LiDAR rings).
        semantic_reach_per_metre: growth of that reach with range (the gaps between rings grow).
        semantic_propagate: the occupied voxels beyond every reach take the majority class of their
            labelled neighbours, step by step along the surface (:func:`labels.semantics.propagate_labels`);
            off, they are 0 (ignore).
    """

    mode: str = "default"
    grid: GridSpec = field(default_factory=lambda: DEFAULT_GRID)
    ego_half_extent: tuple[float, float, float] = (3.0, 3.0, 3.0)
    box_scale: float = 1.1
    box_lower: float = 0.1
    min_points_to_crop_object: int = 5
    extrapolate_unmatched_boxes: bool = True
    normals_knn: int = 20
    poisson_depth: int = 10
    density_quantile: float = 0.1
    poisson_threads: int = 1
    crop_margin: float = 2.0
    static_downsample: float = 0.2
    static_cell: float = 0.5
    max_static_depth: int = 12
    object_downsample: float = 0.05
    object_cell: float = 0.2
    min_object_points_to_mesh: int = 50
    include_points: bool = True
    semantic_max_distance: float = 1.0
    semantic_reach_per_metre: float = 0.05
    semantic_propagate: bool = True
    heights: HeightConfig = field(default_factory=HeightConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"OccConfig.mode must be one of {MODES}, got {self.mode!r}")
        if isinstance(self.grid, dict):
            object.__setattr__(self, "grid", GridSpec.from_dict(self.grid))
        if isinstance(self.heights, dict):
            object.__setattr__(self, "heights", HeightConfig(**self.heights))
        object.__setattr__(self, "ego_half_extent", tuple(float(v) for v in self.ego_half_extent))
        if len(self.ego_half_extent) != 3:
            raise ValueError(f"OccConfig.ego_half_extent needs 3 values, got {self.ego_half_extent}")
        if self.box_scale < 1.0:
            raise ValueError(f"OccConfig.box_scale must be >= 1 (boxes are enlarged), got {self.box_scale}")
        if not 0.0 <= self.density_quantile < 1.0:
            raise ValueError(f"OccConfig.density_quantile must be in [0, 1), got {self.density_quantile}")
        if self.poisson_depth < 1 or self.max_static_depth < 1:
            raise ValueError("OccConfig Poisson depths must be positive")
        if self.poisson_threads < 1:
            raise ValueError(f"OccConfig.poisson_threads must be >= 1, got {self.poisson_threads}")
        if self.normals_knn < 3:
            raise ValueError(f"OccConfig.normals_knn must be >= 3, got {self.normals_knn}")
        for name in ("static_cell", "object_cell", "semantic_max_distance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"OccConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("crop_margin", "static_downsample", "object_downsample", "box_lower",
                     "semantic_reach_per_metre"):
            if getattr(self, name) < 0:
                raise ValueError(f"OccConfig.{name} must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        """JSON-ready dict of every field by the rules of :mod:`datatools.config_io` (the grid as
        :meth:`GridSpec.to_dict`, which also records its shape)."""
        out = to_dict(self)
        out["grid"] = self.grid.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict) -> OccConfig:
        """Inverse of :meth:`to_dict`, parsed by the rules of :mod:`datatools.config_io`; unknown keys
        are an error (a manifest from another version)."""
        rest = dict(d)
        grid = rest.pop("grid", None)
        config = from_dict(cls, rest, what="label config")
        return config if grid is None else replace(config, grid=GridSpec.from_dict(grid))

    def fingerprint(self) -> str:
        """Short stable hash of the configuration (first 16 hex digits of a SHA-256)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]
