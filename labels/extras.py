"""The label groups built beside occupancy: visibility masks, flow, future occupancy, ego trajectory,
agents, the vector map and camera depth, with a supervision flag (and a reason when False) for each.

The scene task (:mod:`labels.scene_task`) first builds the semantic occupancy of every keyframe of a
scene, then opens one :class:`SceneExtras` for the scene and asks it for each built keyframe's
:class:`KeyframeExtras` (future occupancy needs the grids of the keyframes that follow). It writes
what comes back: ``label_arrays`` into the keyframe's ``labels.npz`` after ``semantics``, each entry
of ``files`` as ``<name>.npz`` beside it, and ``flags`` / ``reasons`` into the sample's supervision
flags other than :data:`OCCUPANCY_FLAGS`.

A group that cannot be built for a sample is left out (no array, no file) and its flag is False with
a reason; nothing is filled in with made-up values:

==================  ========================================================================
flag                False when (reason)
==================  ========================================================================
mask_lidar          the keyframe's LiDAR scan cannot be read
mask_camera         the sample has no camera; the keyframe has no occupancy
flow                the keyframe has no occupancy; the scene has no annotations; no object
                    voxel has a motion estimate (no next annotation, no velocity)
future_occupancy    last keyframe of the scene; no later keyframe has occupancy
detection           the scene has no annotations (e.g. the test split)
motion              no detection; last keyframe of the scene
planning            last keyframe of the scene (no future waypoint)
map                 no map expansion for the location; the expansion cannot be read
camera_depth        the sample has no camera, or none of its image files exists (a missing
                    image file leaves that camera out, reported); the LiDAR scan cannot be read
==================  ========================================================================
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

import numpy as np

from datatools.classes import OCC_EMPTY
from datatools.config_io import to_dict
from datatools.errors import DataError
from datatools.geometry import transform_points
from datatools.grid import GridSpec
from datatools.horizons import FUTURE_STEPS
from datatools.label_groups import (
    LABEL_GROUPS,
    Agents,
    CameraDepth,
    EgoMotion,
    FutureOccupancy,
    MapElements,
    Occupancy,
)
from datatools.nuscenes_source import NuScenesSource
from datatools.records import Keyframe
from datatools.supervision import SUPERVISION_FLAGS
from labels.agents import agent_labels
from labels.camera_depth import camera_depth, point_semantics
from labels.flow import FlowConfig, box_motion, occupancy_flow
from labels.future import future_labels
from labels.heights import SceneHeights
from labels.problems import Problem
from labels.trajectory import ego_trajectory
from labels.vectormap import MapIndex, VectorMapConfig, vector_map
from labels.visibility import (
    AggregatedRays,
    CameraView,
    VisibilityConfig,
    camera_visibility,
    lidar_visibility,
)

__all__ = ["ExtrasConfig", "ExtrasTiming", "KeyframeExtras", "SceneExtras", "OCCUPANCY_FLAGS", "EXTRA_FLAGS",
           "EXTRA_FILES", "map_index", "extras_config"]

OCCUPANCY_FLAGS: tuple[str, ...] = ("occupancy", "occupancy_semantics")
"""The flags the occupancy builder itself sets; this module owns all the others."""

EXTRA_FLAGS: tuple[str, ...] = tuple(f for f in SUPERVISION_FLAGS if f not in OCCUPANCY_FLAGS)

EXTRA_FILES: tuple[str, ...] = tuple(g.stem for g in LABEL_GROUPS if g is not Occupancy.GROUP)
"""Stems of the files this module may add beside ``labels.npz`` (``<stem>.npz``)."""


@dataclass(frozen=True)
class ExtrasConfig:
    """Parameters of the extra label groups (recorded in the manifest with the occupancy config).

    Attributes:
        visibility: ray spacing and chunking of the masks.
        flow: flow horizon and box margin.
        vector_map: patch size and points per polyline.
        ego_half_extent: LiDAR returns inside this cube around the sensor (sensor frame) are the
            ego vehicle's own and cast no ray (the occupancy pipeline drops the same points).
    """

    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    vector_map: VectorMapConfig = field(default_factory=VectorMapConfig)
    ego_half_extent: tuple[float, float, float] = (3.0, 3.0, 3.0)

    def to_dict(self) -> dict:
        """JSON-ready dict of every field (rules of :mod:`datatools.config_io`) and the horizons."""
        d = to_dict(self)
        d["future_steps"] = FUTURE_STEPS
        d["agent_future_steps"] = FUTURE_STEPS
        return d


@dataclass(frozen=True)
class ExtrasTiming:
    """Seconds spent per group for one keyframe (wall clock, or CPU time of the process)."""

    mask_lidar: float = 0.0
    mask_camera: float = 0.0
    flow: float = 0.0
    future: float = 0.0
    trajectory: float = 0.0
    agents: float = 0.0
    map: float = 0.0
    camera_depth: float = 0.0

    def to_dict(self) -> dict:
        return {k: round(v, 4) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class KeyframeExtras:
    """What the extra label groups produced for one keyframe.

    Attributes:
        label_arrays: arrays added to ``labels.npz`` after ``semantics`` (``mask_lidar``,
            ``mask_camera``, ``flow``; only those built), in write order.
        files: file stem -> arrays of another ``.npz`` in the sample folder (``future``,
            ``trajectory``, ``agents``, ``map``, ``depth``; only those built).
        flags: every flag of :data:`EXTRA_FLAGS` -> present.
        reasons: flag -> why it is False (every False flag has one).
        problems: bad input met on the way (each names the file and the sample).
        timing: wall-clock seconds per group.
        cpu_timing: CPU seconds of the process per group (``time.process_time``).
    """

    label_arrays: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    flags: dict = field(default_factory=dict)
    reasons: dict = field(default_factory=dict)
    problems: tuple = ()
    timing: ExtrasTiming = field(default_factory=ExtrasTiming)
    cpu_timing: ExtrasTiming = field(default_factory=ExtrasTiming)


def extras_config(occ) -> ExtrasConfig:
    """The extras configuration that matches an occupancy configuration (``labels.config.OccConfig``):
    the same ego cube, and flow collecting object voxels within the same enlarged boxes."""
    return ExtrasConfig(flow=FlowConfig(box_scale=float(occ.box_scale)),
                        ego_half_extent=tuple(float(v) for v in occ.ego_half_extent))


_MAP_INDEXES: dict = {}


def map_index(src: NuScenesSource, location: str) -> MapIndex:
    """The :class:`MapIndex` of a location (built once per process and dataset).

    Raises:
        DataError: no map expansion for the location, or it cannot be read.
    """
    key = (str(src.dataroot), location)
    if key not in _MAP_INDEXES:
        try:
            _MAP_INDEXES[key] = MapIndex(src.map_api(location))
        except DataError:
            raise
        except Exception as exc:  # the devkit raises bare Exception / AssertionError / JSON errors
            raise DataError(f"map expansion cannot be read: {type(exc).__name__}: {exc}",
                            src.map_expansion_path(location), kind="bad_map") from None
    return _MAP_INDEXES[key]


@dataclass
class _Outcome:
    """What the extra groups of one keyframe have produced so far (filled group by group, in the
    order of :meth:`SceneExtras.keyframe`; the fields of :class:`KeyframeExtras`)."""

    label_arrays: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    flags: dict = field(default_factory=dict)
    reasons: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)

    def decide(self, flag: str, ok: bool, reason: str = "") -> None:
        """Set ``flag``; a False one keeps ``reason``."""
        self.flags[flag] = bool(ok)
        if not ok:
            self.reasons[flag] = reason


def _camera_views(kf: Keyframe) -> list[CameraView]:
    """The keyframe's cameras as pinhole views in its ego frame (``ego_from_global @ global_from_cam``)."""
    return [CameraView(c.intrinsic, kf.ego_from_global @ c.global_from_cam, c.width, c.height)
            for c in kf.cameras.values()]


class SceneExtras:
    """The extra label groups of one scene's keyframes.

    Args:
        src: the dataset.
        keyframes: every keyframe of the scene, in time order (also those not built: their poses
            and boxes give the earlier keyframes' futures).
        semantics: per keyframe, its occupancy grid (uint8, its own ego frame), or None where it
            was not built.
        grid: the label grid.
        config: parameters.
        heights: the scene's ego height correction (:class:`labels.heights.SceneHeights`, as the
            occupancy used it); applied to the scans' poses and the boxes, so that trajectories,
            agents, flow and future warps share the occupancy's frames. ``keyframes`` are expected
            with it applied already (``SceneAggregate.keyframes``). None: the poses as given.
        lidar_rays: the scene's static returns with their scan origins, so that ``mask_lidar`` is
            Occ3D's mask of the aggregated cloud; None: the keyframe's own scan only.
    """

    def __init__(self, src: NuScenesSource, keyframes: Sequence[Keyframe],
                 semantics: Sequence[Optional[np.ndarray]], grid: GridSpec,
                 config: ExtrasConfig = ExtrasConfig(), heights: Optional[SceneHeights] = None,
                 lidar_rays: Optional[AggregatedRays] = None) -> None:
        if len(semantics) != len(keyframes):
            raise ValueError(f"{len(semantics)} occupancy grids for {len(keyframes)} keyframes")
        self.src = src
        self.keyframes = list(keyframes)
        self.semantics = list(semantics)
        self.grid = grid
        self.config = config
        self.problems: list[Problem] = []
        self.lidar_rays = lidar_rays
        self.annotations = [src.annotations(kf.lidar, "global") for kf in self.keyframes]
        self.annotated = any(len(a) for a in self.annotations)
        scene_name = self.keyframes[0].scene_name if self.keyframes else ""
        scans = src.sweeps(scene_name) if self.keyframes else []
        if heights is not None:
            self.annotations = [heights.annotations(a, kf.lidar.timestamp)
                                for a, kf in zip(self.annotations, self.keyframes)]
            scans = [heights.sweep(s) for s in scans]
        self._scan_times = np.array([s.timestamp for s in scans], np.int64)
        self._scan_poses = np.array([s.global_from_ego for s in scans]).reshape(-1, 4, 4)
        self._can_bus = src.can_bus_dir()
        self.map: Optional[MapIndex] = None
        self.map_reason = ""
        location = self.keyframes[0].location if self.keyframes else ""
        if not src.has_map_expansion(location):
            self.map_reason = f"no map expansion for location {location!r}"
        else:
            try:
                self.map = map_index(src, location)
            except DataError as err:
                self.map_reason = f"map expansion unreadable: {err.message}"
                self.problems.append(Problem.from_error(err, "degraded", scene_name))

    def keyframe(self, index: int) -> KeyframeExtras:
        """Every extra group of keyframe ``index`` (see the module docstring for the flags)."""
        out = _Outcome()
        groups = {"mask_lidar": self._add_mask_lidar, "mask_camera": self._add_mask_camera,
                  "flow": self._add_flow, "future": self._add_future, "trajectory": self._add_trajectory,
                  "agents": self._add_agents, "map": self._add_map,
                  "camera_depth": self._add_camera_depth}  # in ExtrasTiming's names
        times: dict = {}
        cpu: dict = {}
        for name, add in groups.items():
            t, c = time.perf_counter(), time.process_time()
            add(index, out)
            times[name] = time.perf_counter() - t
            cpu[name] = time.process_time() - c
        missing = [f for f in EXTRA_FLAGS if f not in out.flags]
        if missing:  # every flag must be decided, with a reason when False
            token = self.keyframes[index].token
            raise RuntimeError(f"extra supervision flags not set for sample {token}: {missing}")
        return KeyframeExtras(out.label_arrays, out.files, out.flags, out.reasons, tuple(out.problems),
                              ExtrasTiming(**times), ExtrasTiming(**cpu))

    def _is_last(self, index: int) -> bool:
        """Whether keyframe ``index`` is the last of the scene (it has no future)."""
        return index == len(self.keyframes) - 1

    def _add_mask_lidar(self, index: int, out: _Outcome) -> None:
        """``mask_lidar``: ``grid.shape`` uint8, 1 where a LiDAR ray (of the keyframe's scan, and of the
        scene's aggregated static returns when given) observed the voxel, keyframe ego frame."""
        kf = self.keyframes[index]
        try:
            out.label_arrays["mask_lidar"] = self._mask_lidar(kf)
            out.decide("mask_lidar", True)
        except DataError as err:
            out.decide("mask_lidar", False, f"LiDAR scan unreadable: {err.message}")
            out.problems.append(Problem.from_error(err, "degraded", kf.token))

    def _add_mask_camera(self, index: int, out: _Outcome) -> None:
        """``mask_camera``: ``grid.shape`` uint8, 1 where some camera sees the voxel before an occupied
        one blocks its view, keyframe ego frame."""
        kf = self.keyframes[index]
        sem = self.semantics[index]
        if sem is None:
            out.decide("mask_camera", False, "no occupancy for this keyframe")
        elif not kf.cameras:
            out.decide("mask_camera", False, "the sample has no camera")
        else:
            occupied = sem != OCC_EMPTY
            out.label_arrays["mask_camera"] = camera_visibility(occupied, _camera_views(kf), self.grid,
                                                                self.config.visibility)
            out.decide("mask_camera", True)

    def _add_flow(self, index: int, out: _Outcome) -> None:
        """``flow``: ``(*grid.shape, 3)`` float16 object voxel motion, metres per flow horizon, keyframe
        ego frame (see :func:`labels.flow.occupancy_flow`)."""
        sem = self.semantics[index]
        if sem is None:
            out.decide("flow", False, "no occupancy for this keyframe")
        elif not self.annotated:
            out.decide("flow", False, "the scene has no annotations: object motion is unknown")
        else:
            flow, why = self._flow(index, sem)
            if flow is not None:
                out.label_arrays["flow"] = flow
            out.decide("flow", flow is not None, why)

    def _add_future(self, index: int, out: _Outcome) -> None:
        """The ``future`` file: the occupancy of the next ``FUTURE_STEPS`` keyframes in this keyframe's
        ego frame, ``(F, X, Y, Z)`` uint8 with per-step validity and poses
        (:class:`labels.future.FutureLabels`)."""
        fut = future_labels(self.keyframes, index, self.semantics, self.grid, FUTURE_STEPS)
        if fut.valid.any():
            out.files[FutureOccupancy.GROUP.stem] = fut.arrays()
            out.decide("future_occupancy", True)
        else:
            why = "; ".join(sorted(set(r for r in fut.reasons if r)))
            out.decide("future_occupancy", False, "last keyframe of the scene" if self._is_last(index) else
                       f"no later keyframe has occupancy ({why})")

    def _add_trajectory(self, index: int, out: _Outcome) -> None:
        """The ``trajectory`` file: the ego vehicle's ``(6, 3)`` future and ``(4, 3)`` past float32
        ``[x, y, yaw]`` waypoints, its motion and command (:class:`labels.trajectory.EgoTrajectory`);
        always written, ``planning`` needs a future waypoint."""
        traj = ego_trajectory(self.keyframes, index, self._scan_times, self._scan_poses, self._can_bus)
        out.files[EgoMotion.GROUP.stem] = traj.arrays()
        out.decide("planning", bool(traj.future_valid.any()),
                   "last keyframe of the scene: no future waypoint")

    def _add_agents(self, index: int, out: _Outcome) -> None:
        """The ``agents`` file: the keyframe's N annotated boxes and their T future steps in its ego
        frame (:class:`labels.agents.AgentLabels`); flags ``detection`` and ``motion``."""
        if not self.annotated:
            out.decide("detection", False, "the scene has no annotations (unannotated split)")
            out.decide("motion", False, "the scene has no annotations (unannotated split)")
        else:
            kf = self.keyframes[index]
            out.files[Agents.GROUP.stem] = agent_labels(self.annotations, index, kf.ego_from_global).arrays()
            out.decide("detection", True)
            out.decide("motion", not self._is_last(index), "last keyframe of the scene: no future")

    def _add_map(self, index: int, out: _Outcome) -> None:
        """The ``map`` file: ``(M, K, 2)`` float32 map polylines around the ego vehicle, metres,
        keyframe ego frame, with their classes (:class:`labels.vectormap.VectorMap`)."""
        if self.map is None:
            out.decide("map", False, self.map_reason)
        else:
            kf = self.keyframes[index]
            elements = vector_map(self.map, kf.global_from_ego, self.config.vector_map)
            out.files[MapElements.GROUP.stem] = elements.arrays()
            out.decide("map", True)

    def _add_camera_depth(self, index: int, out: _Outcome) -> None:
        """The ``depth`` file: the keyframe scan's points in each camera image, ``(N, 3)`` float32
        ``[u px, v px, depth m]`` with camera index and occupancy id (:func:`labels.camera_depth.camera_depth`).

        The projection uses the poses as recorded (the devkit's chain), not the height-corrected
        ones: both sensors' poses would move by nearly the same height, and the label is in pixels."""
        kf = self.keyframes[index]
        if not kf.cameras:
            out.decide("camera_depth", False, "the sample has no camera")
            return
        recorded = self.src.keyframe(kf.token)
        cameras = {}
        for channel, cam in recorded.cameras.items():
            if cam.image_path.is_file():
                cameras[channel] = cam
            else:
                out.problems.append(Problem("missing_image", f"{channel} image is missing: no depth points for it",
                                            str(cam.image_path), kf.token, "degraded"))
        if not cameras:
            out.decide("camera_depth", False, "none of the sample's camera image files exists")
            return
        try:
            points = self.src.load_points(recorded.lidar, "lidar")[:, :3]
        except DataError as err:  # the scan's own problem is reported by mask_lidar and the aggregation
            out.decide("camera_depth", False, f"LiDAR scan unreadable: {err.message}")
            return
        try:
            seg = self.src.lidarseg(recorded, len(points))
        except DataError:  # reported by the aggregation; its points are "class unknown" there too
            seg = None
        depth = camera_depth(points, point_semantics(seg, len(points)), recorded.lidar, cameras)
        out.files[CameraDepth.GROUP.stem] = depth.arrays()
        out.decide("camera_depth", True)

    def _mask_lidar(self, kf: Keyframe) -> np.ndarray:
        """``mask_lidar`` of a keyframe, ``grid.shape`` uint8 in its ego frame: 1 where its own scan's
        rays cross or end (the ego's own returns cast none), or'ed with the scene's aggregated rays."""
        pts = self.src.load_points(kf.lidar, "lidar")[:, :3]
        own = np.all(np.abs(pts) <= np.asarray(self.config.ego_half_extent), axis=1)
        pts_ego = transform_points(kf.ego_from_lidar, pts[~own])
        mask = lidar_visibility(pts_ego, kf.ego_from_lidar[:3, 3], self.grid, self.config.visibility)
        if self.lidar_rays is not None and len(self.lidar_rays.points):
            ego_from_scene = kf.ego_from_global @ np.linalg.inv(self.lidar_rays.scene_from_global)
            p = transform_points(ego_from_scene, self.lidar_rays.points)
            o = transform_points(ego_from_scene, self.lidar_rays.origins)
            seen = self.grid.contains(p) | self.grid.contains(o)  # rays with an end in the grid
            mask |= lidar_visibility(p[seen], o[seen], self.grid, self.config.visibility)
        return mask

    def _flow(self, index: int, sem: np.ndarray) -> tuple[Optional[np.ndarray], str]:
        """Per-voxel flow of keyframe ``index`` (``(X, Y, Z, 3)`` metres per ``flow.horizon``, ego frame)
        from its boxes' motion to the next keyframe (or their velocity), and "" as the reason;
        ``(None, reason)`` when no object voxel has a motion estimate."""
        kf = self.keyframes[index]
        now = self.annotations[index].transformed(kf.ego_from_global, "ego").boxes
        nxt, dt = None, None
        if index + 1 < len(self.keyframes):
            nxt = self.annotations[index + 1].transformed(kf.ego_from_global, "custom").boxes
            dt = (self.keyframes[index + 1].lidar.timestamp - kf.lidar.timestamp) / 1e6
        motion = box_motion(now, nxt, dt, self.config.flow.horizon)
        flow, owner = occupancy_flow(sem, self.grid, now, motion, self.config.flow)
        used = np.unique(owner[owner >= 0])
        if len(used) and not motion.known[used].any():
            return None, (f"no object voxel has a motion estimate ({len(used)} boxes with voxels, none with a "
                          "next annotation or a velocity)")
        return flow, ""

