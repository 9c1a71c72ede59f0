"""The analytic world: town, static structure, and per scene the ego's drive and the agents.

It is the single source of truth that the sensors (:mod:`~datatools.synth.lidar`,
:mod:`~datatools.synth.cameras`), the ground truth (:mod:`~datatools.synth.truth`) and the tests query.
Times inside a scene are seconds after its first keyframe; the public queries take nuScenes
timestamps (microseconds), which identify the scene because scenes never overlap in time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.errors import DataError
from datatools.geometry import make_transform, yaw_to_matrix
from datatools.synth.agents import Agent
from datatools.synth.config import SynthConfig
from datatools.synth.materials import LAWN, ROAD
from datatools.synth.primitives import KIND_BOX, KIND_CYLINDER, Primitives
from datatools.synth.scenario import plan_route, spawn_agents
from datatools.synth.structures import build_structures
from datatools.synth.tokens import make_token
from datatools.synth.town import TownLayout
from datatools.synth.trajectory import EgoPath

__all__ = ["SceneWorld", "World", "Classification", "build_world", "KEYFRAME_INTERVAL_US", "SCENE_SPACING_US"]

KEYFRAME_INTERVAL_US = 500_000
"""2 Hz keyframes."""
SCENE_SPACING_US = 3_600_000_000
"""Scenes start an hour apart, so a timestamp names its scene."""
_FIRST_TIMESTAMP_US = 1_533_000_000_000_000  # an arbitrary 2018 date, like nuScenes' recordings


@dataclass(frozen=True)
class SceneWorld:
    """One scene of the world.

    Attributes:
        index: 0-based position in the dataroot.
        name: scene name (``synth-0000``).
        token: scene token.
        start_us: timestamp of the first keyframe, microseconds.
        samples: number of keyframes.
        sweeps_per_keyframe: LiDAR sweeps between keyframes.
        trailing_sweeps: sweeps after the last keyframe.
        path: the ego's drive, town frame.
        turn: +1 left, -1 right, 0 straight.
        lidarseg: whether the scene is written with lidarseg.
        agents: the annotated objects.
    """

    index: int
    name: str
    token: str
    start_us: int
    samples: int
    sweeps_per_keyframe: int
    path: EgoPath
    turn: int
    lidarseg: bool
    agents: tuple[Agent, ...]
    trailing_sweeps: int = 0

    @property
    def duration(self) -> float:
        return (self.samples - 1) * KEYFRAME_INTERVAL_US * 1e-6

    def keyframe_timestamps(self) -> np.ndarray:
        """``(K,)`` int64 microseconds of the keyframe LiDAR scans (= sample timestamps)."""
        return self.start_us + np.arange(self.samples, dtype=np.int64) * KEYFRAME_INTERVAL_US

    def scan_timestamps(self) -> np.ndarray:
        """``(S,)`` int64 microseconds of every LiDAR scan (keyframes and sweeps), in time order."""
        m = self.sweeps_per_keyframe + 1
        offsets = np.arange(m, dtype=np.int64) * KEYFRAME_INTERVAL_US // m
        keys = self.keyframe_timestamps()
        between = (keys[:-1, None] + offsets[None]).reshape(-1)
        return np.concatenate([between, keys[-1] + offsets[:self.trailing_sweeps + 1]])

    def seconds(self, timestamp_us: int | np.ndarray) -> np.ndarray:
        return (np.asarray(timestamp_us, np.int64) - self.start_us) * 1e-6


@dataclass(frozen=True)
class Classification:
    """What a set of points lies on.

    Attributes:
        label: ``(N,)`` uint8 lidarseg index of the nearest surface.
        instance: ``(N,)`` ``<U32`` instance token of the agent owning that surface, ``""`` for structure.
        distance: ``(N,)`` float64 distance to that surface, metres.
    """

    label: np.ndarray
    instance: np.ndarray
    distance: np.ndarray


@dataclass(frozen=True)
class World:
    """The whole synthetic world of one configuration.

    Attributes:
        config: what was asked for.
        town: the road layout (and its placement in the global frame).
        structures: static primitives, global frame.
        scenes: the scenes, in time order.
    """

    config: SynthConfig
    town: TownLayout
    structures: Primitives
    scenes: tuple[SceneWorld, ...]

    # ------------------------------------------------------------------ time and poses
    def scene_at(self, timestamp_us: int) -> SceneWorld:
        """The scene whose time span (with a second of slack either side) holds ``timestamp_us``."""
        for sc in self.scenes:
            if sc.start_us - 1_000_000 <= timestamp_us <= sc.start_us + int(sc.duration * 1e6) + 1_000_000:
                return sc
        raise DataError(f"timestamp {timestamp_us} is in no scene of this world", kind="bad_timestamp")

    def global_from_ego(self, scene: SceneWorld, timestamp_us: int) -> np.ndarray:
        """``(4, 4)`` ego pose at ``timestamp_us`` in the *level* frame (yaw only, z = 0).

        Sensors, cameras and the truth are computed in this frame: a hilly world is the level world
        tilted as a whole (:meth:`global_from_level`), so every relative geometry is the same. What
        a dataroot records is :meth:`recorded_ego_pose` of it.
        """
        x, y, yaw = scene.path.pose(np.array([scene.seconds(timestamp_us)]))[0]
        xy = self.town.to_global(np.array([[x, y]]))[0]
        return make_transform(yaw_to_matrix(yaw + self.town.yaw), [xy[0], xy[1], 0.0])

    def global_from_level(self) -> np.ndarray:
        """``(4, 4)`` rigid: the level world's frame -> the recorded global frame.

        The world is built level. With ``config.grade_deg`` it is rotated as a whole through the town
        origin so that the ground is the plane ``z = tan(grade) (x + y)`` in town coordinates: every
        road, along either town axis, rises (or falls) at that grade with a cross slope of the same
        angle, so each drive has ego pitch, roll and height changing along it. Identity for a level
        world.
        """
        tilt = np.arctan(np.sqrt(2.0) * np.tan(np.deg2rad(self.config.grade_deg)))
        c, s = np.cos(self.town.yaw), np.sin(self.town.yaw)
        axis = np.array([-c - s, c - s, 0.0]) / np.sqrt(2.0)  # town (-1, 1) / sqrt 2, in the global frame
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        rot = np.eye(3) + np.sin(-tilt) * k + (1.0 - np.cos(-tilt)) * (k @ k)  # Rodrigues: rises along town (1, 1)
        pivot = np.array([self.town.offset[0], self.town.offset[1], 0.0])
        return make_transform(rot, pivot - rot @ pivot)

    def true_ego_pose(self, scene: SceneWorld, timestamp_us: int) -> np.ndarray:
        """``(4, 4)`` the ego's true pose in the recorded global frame (with its real height)."""
        return self.global_from_level() @ self.global_from_ego(scene, timestamp_us)

    def recorded_ego_pose(self, scene: SceneWorld, timestamp_us: int) -> np.ndarray:
        """``(4, 4)`` the ego pose as nuScenes records it: the true rotation (pitch and roll of the road
        included) with translation z = 0, since the localisation has no height."""
        pose = self.true_ego_pose(scene, timestamp_us)
        pose[2, 3] = 0.0
        return pose

    def recorded_box(self, center_level: np.ndarray, yaw_level: float, ego_height: float) -> tuple[np.ndarray, float]:
        """A box as nuScenes annotates it: consistent with the keyframe's z = 0 ego pose.

        Args:
            center_level: ``(3,)`` box centre in the level frame, metres.
            yaw_level: box heading in the level frame, radians.
            ego_height: true z of the keyframe's ego pose in the recorded frame (``true_ego_pose``).
        Returns:
            ``(centre (3,), yaw)`` in the recorded global frame: the true centre lowered by the ego's
            height (so that, seen through the recorded pose, the box sits where the keyframe's points
            are) and the heading of the tilted box projected on the ground plane (yaw only).
        """
        h = self.global_from_level()
        centre = h[:3, :3] @ np.asarray(center_level, np.float64) + h[:3, 3]
        centre[2] -= ego_height
        d = h[:3, :3] @ np.array([np.cos(yaw_level), np.sin(yaw_level), 0.0])
        return centre, float(np.arctan2(d[1], d[0]))

    def recorded_xy(self, xy_level: np.ndarray) -> np.ndarray:
        """``(N, 2)`` level-frame ground positions -> their recorded global ``(N, 2)`` (for the map)."""
        xy = np.asarray(xy_level, np.float64).reshape(-1, 2)
        h = self.global_from_level()
        p = np.concatenate([xy, np.full((len(xy), 1), self.town.road_z)], axis=1)
        return (p @ h[:3, :3].T + h[:3, 3])[:, :2]

    def ego_velocity(self, scene: SceneWorld, timestamp_us: int) -> np.ndarray:
        """``(3,)`` global ego velocity at ``timestamp_us``, m/s."""
        v = scene.path.velocity(np.array([scene.seconds(timestamp_us)]))[0]
        c, s = np.cos(self.town.yaw), np.sin(self.town.yaw)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], 0.0])

    # ------------------------------------------------------------------ geometry
    def primitives(self, scene: SceneWorld, timestamp_us: int) -> Primitives:
        """Static structure plus every agent of ``scene`` placed at ``timestamp_us``, global frame.

        ``owner`` indexes ``scene.agents`` (-1 for structure).
        """
        t = float(scene.seconds(timestamp_us))
        return Primitives.concat([self.structures] + [a.primitives_at(t, i) for i, a in enumerate(scene.agents)])

    def ground_label(self, xy_global: np.ndarray) -> np.ndarray:
        """``(N,)`` uint8 lidarseg class of the ground plane ``z = road_z`` at global ``(N, 2)`` points."""
        on_road = self.town.on_road(self.town.to_town(xy_global))
        return np.where(on_road, ROAD.label, LAWN.label).astype(np.uint8)

    def classify(self, points_global: np.ndarray, timestamp_us: int) -> Classification:
        """Nearest analytic surface of each point: its class, owner and distance.

        Args:
            points_global: ``(N, 3)`` metres, global frame.
            timestamp_us: the instant (it picks the scene and places its agents).
        """
        scene = self.scene_at(timestamp_us)
        prims = self.primitives(scene, timestamp_us)
        p = np.asarray(points_global, np.float64)[:, :3]
        dist, idx = _nearest_surface(p, prims)
        ground = np.abs(p[:, 2] - self.town.road_z)
        use_ground = ground < dist
        label = np.where(use_ground, 0, prims.label[np.maximum(idx, 0)]).astype(np.uint8)
        if use_ground.any():
            label[use_ground] = self.ground_label(p[use_ground, :2])
        owner = np.where(use_ground, -1, prims.owner[np.maximum(idx, 0)])
        tokens = np.array([a.instance_token for a in scene.agents] + [""], dtype="<U32")
        instance = tokens[np.where(owner >= 0, owner, len(scene.agents))]
        return Classification(label, instance, np.minimum(dist, ground))

    def surface_distance(self, points_global: np.ndarray, timestamp_us: int) -> np.ndarray:
        """``(N,)`` float64 distance from each global point to the nearest analytic surface, metres."""
        return self.classify(points_global, timestamp_us).distance


def _sdf(p: np.ndarray, prims: Primitives) -> np.ndarray:
    """Signed distances ``(N, P)`` of points ``(N, 3)`` to solids (negative inside)."""
    d = p[:, None, :] - prims.center[None]
    c, s = np.cos(prims.yaw)[None], np.sin(prims.yaw)[None]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    h = prims.half[None]
    kind = prims.kind[None]
    # box
    q = np.stack([np.abs(lx), np.abs(ly), np.abs(d[..., 2])], axis=-1) - h
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    # vertical cylinder
    q2 = np.stack([np.hypot(d[..., 0], d[..., 1]) - h[..., 0], np.abs(d[..., 2]) - h[..., 2]], axis=-1)
    cyl = np.linalg.norm(np.maximum(q2, 0), axis=-1) + np.minimum(q2.max(axis=-1), 0)
    sph = np.linalg.norm(d, axis=-1) - h[..., 0]
    return np.where(kind == KIND_BOX, box, np.where(kind == KIND_CYLINDER, cyl, sph))


def _nearest_surface(p: np.ndarray, prims: Primitives, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Distance ``(N,)`` to the nearest primitive surface and its index ``(N,)`` (-1: none near)."""
    dist = np.full(len(p), np.inf)
    idx = np.full(len(p), -1, np.int64)
    if len(prims) == 0 or len(p) == 0:
        return dist, idx
    radius = prims.bounding_radius()
    for start in range(0, len(p), chunk):
        q = p[start:start + chunk]
        lo, hi = q.min(axis=0), q.max(axis=0)
        # Only primitives near the chunk's bounding box can be nearest to its points (within 2 m).
        gap = np.maximum(np.maximum(lo - prims.center, prims.center - hi), 0)
        near = np.flatnonzero(np.linalg.norm(gap, axis=1) - radius < 2.0)
        if len(near) == 0:
            continue
        sd = np.abs(_sdf(q, prims.select(near)))
        k = np.argmin(sd, axis=1)
        dist[start:start + chunk] = sd[np.arange(len(q)), k]
        idx[start:start + chunk] = near[k]
    return dist, idx


def build_world(config: SynthConfig) -> World:
    """The deterministic world of ``config`` (town, structure, routes and agents of every scene)."""
    town = TownLayout()
    rng = np.random.default_rng([config.seed, 0])
    structures = build_structures(town, rng)
    scenes = []
    for i in range(config.scenes):
        srng = np.random.default_rng([config.seed, 1, i])
        name = f"synth-{i:04d}"
        duration = (config.samples - 1) * KEYFRAME_INTERVAL_US * 1e-6
        turn = 0
        if config.is_turn_scene(i):
            turn = 1 if (i // 2) % 2 == 0 else -1
        path = plan_route(town, duration, turn, srng)
        agents = spawn_agents(town, path, duration, config.agent_density, config.lidar.max_range, srng,
                              config.seed, name)
        scenes.append(SceneWorld(index=i, name=name, token=make_token(config.seed, f"scene/{name}"),
                                 start_us=_FIRST_TIMESTAMP_US + i * SCENE_SPACING_US, samples=config.samples,
                                 sweeps_per_keyframe=config.sweeps_per_keyframe, path=path, turn=turn,
                                 lidarseg=config.scene_has_lidarseg(i), agents=agents,
                                 trailing_sweeps=config.trailing_sweeps))
    return World(config, town, structures, tuple(scenes))
