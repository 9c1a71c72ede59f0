"""The ray-cast LiDAR: a 32-beam spinning sensor on the roof, like nuScenes' LIDAR_TOP.

A scan is taken at one instant (nuScenes points are motion-compensated to the scan's timestamp; our
world is simply frozen for the 50 ms of a revolution). Rays form a regular grid of beams (rows,
evenly spaced in elevation, ring 0 lowest) by azimuth steps (columns); for every primitive the grid
gives a conservative window of candidate rays, so ray casting costs about (rays x depth complexity)
instead of (rays x primitives). Returns from the ego car's own body are removed, as in nuScenes'
published point clouds.

Sensor frame (nuScenes LIDAR_TOP): x to the right of the car, y forward, z up.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from datatools.geometry import make_transform, yaw_to_matrix
from datatools.synth.config import LidarSpec
from datatools.synth.materials import PAINT_REFLECTIVITY, ROAD
from datatools.synth.primitives import KIND_BOX, Primitives, make_primitives
from datatools.synth.raycast import GROUND, NO_HIT, Hits, cast_rays
from datatools.synth.scenario import EGO_BODY
from datatools.synth.world import SceneWorld, World

__all__ = ["LidarScan", "LIDAR_TRANSLATION", "LIDAR_YAW", "ego_from_lidar", "scan", "EGO_OWNER"]

LIDAR_TRANSLATION = (0.943, 0.0, 1.84)
"""LIDAR_TOP position in the ego frame, metres (nuScenes-like)."""
LIDAR_YAW = -np.pi / 2
"""LIDAR_TOP heading in the ego frame: its x axis points to the car's right, as in nuScenes."""
EGO_OWNER = -2
"""``owner`` of the ego body primitive (its returns are dropped)."""


def ego_from_lidar() -> np.ndarray:
    """``(4, 4)`` float64 LIDAR_TOP -> ego calibration."""
    return make_transform(yaw_to_matrix(LIDAR_YAW), LIDAR_TRANSLATION)


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR scan.

    Attributes:
        points: ``(N, 5)`` float32 ``x, y, z, intensity, ring`` in the sensor frame (the ``.pcd.bin`` rows).
        label: ``(N,)`` uint8 lidarseg index of each point.
        owner: ``(N,)`` int32 agent index in the scene, -1 for structure and ground.
        timestamp: microseconds.
        global_from_lidar: ``(4, 4)`` sensor pose at ``timestamp``.
        hits_per_owner: ``(A,)`` int64 points on each agent.
    """

    points: np.ndarray
    label: np.ndarray
    owner: np.ndarray
    timestamp: int
    global_from_lidar: np.ndarray
    hits_per_owner: np.ndarray


@functools.lru_cache(maxsize=4)
def _ray_grid(spec: LidarSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions ``(W * B, 3)`` in the sensor frame, ordered column-major (azimuth, then ring);
    also the beam elevations and column azimuths, radians. Cached: read-only arrays."""
    elev = np.deg2rad(np.linspace(spec.elevation_min, spec.elevation_max, spec.beams))
    azim = 2 * np.pi * np.arange(spec.azimuth_steps) / spec.azimuth_steps
    e, a = np.meshgrid(elev, azim)  # (W, B)
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    for arr in (dirs, elev, azim):
        arr.setflags(write=False)
    return dirs, elev, azim


def _ego_primitive() -> Primitives:
    """The ego car's body as a box in the ego frame (only used to occlude and drop its own returns)."""
    b = EGO_BODY
    zr = -0.25  # body box from 0.1 m below the road to 1.46 m: its roof 0.38 m under the LiDAR (roof rack)
    return make_primitives([KIND_BOX], [(b.center_x, 0.0, zr + 0.15 + b.height / 2)],
                           [(b.length / 2, b.width / 2, b.height / 2)], [0.0], [31], [(0, 0, 0)], [0.0],
                           owner=EGO_OWNER)


def _candidate_pairs(prims: Primitives, global_from_lidar: np.ndarray, spec: LidarSpec,
                     elev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conservative (ray, primitive) candidates: each primitive's azimuth x elevation window."""
    lidar_from_global = np.linalg.inv(global_from_lidar)
    origin = global_from_lidar[:3, 3]
    rot = lidar_from_global[:3, :3]
    c = prims.center @ rot.T + lidar_from_global[:3, 3]
    n = len(prims)
    rxy = prims.xy_radius()
    dxy = np.hypot(c[:, 0], c[:, 1])
    keep = np.linalg.norm(c, axis=1) - prims.bounding_radius() < spec.max_range
    phi_c = np.arctan2(c[:, 1], c[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        half_ang = np.arcsin(np.clip(rxy / np.maximum(dxy, 1e-9), 0, 1))
    rho_min = np.maximum(dxy - rxy, 0.0)
    rho_max = dxy + rxy
    lo = phi_c - half_ang
    hi = phi_c + half_ang
    # Boxes: the exact footprint gives a much tighter window (long kerbs and lawns would otherwise
    # light up half the sky), from its corners and the origin's distance to the rectangle.
    box = np.flatnonzero((prims.kind == KIND_BOX) & keep)
    if len(box):
        corners = prims.select(box).corners()[:, :4, :] @ rot.T + lidar_from_global[:3, 3]
        ang = np.arctan2(corners[..., 1], corners[..., 0])
        delta = (ang - phi_c[box, None] + np.pi) % (2 * np.pi) - np.pi
        lo[box] = phi_c[box] + delta.min(axis=1)
        hi[box] = phi_c[box] + delta.max(axis=1)
        rho_max[box] = np.hypot(corners[..., 0], corners[..., 1]).max(axis=1)
        # The sensor origin relative to each box centre, in the box's own frame.
        o = origin[None] - prims.center[box]
        yaw = prims.yaw[box]
        ox = np.cos(yaw) * o[:, 0] + np.sin(yaw) * o[:, 1]
        oy = -np.sin(yaw) * o[:, 0] + np.cos(yaw) * o[:, 1]
        qx = np.maximum(np.abs(ox) - prims.half[box, 0], 0)
        qy = np.maximum(np.abs(oy) - prims.half[box, 1], 0)
        rho_min[box] = np.hypot(qx, qy)
    full = rho_min < 0.3
    zmax = c[:, 2] + prims.z_half()
    zmin = c[:, 2] - prims.z_half()
    e_hi = np.where(zmax > 0, np.arctan2(zmax, np.maximum(rho_min, 1e-6)), np.arctan2(zmax, rho_max))
    e_lo = np.where(zmin < 0, np.arctan2(zmin, np.maximum(rho_min, 1e-6)), np.arctan2(zmin, rho_max))
    de = elev[1] - elev[0]
    r0 = np.clip(np.floor((e_lo - elev[0]) / de).astype(np.int64), 0, spec.beams)
    r1 = np.clip(np.ceil((e_hi - elev[0]) / de).astype(np.int64), -1, spec.beams - 1)
    w = spec.azimuth_steps
    da = 2 * np.pi / w
    c0 = np.floor(lo / da).astype(np.int64)
    c1 = np.ceil(hi / da).astype(np.int64)
    c0 = np.where(full, 0, c0)
    c1 = np.where(full, w - 1, np.minimum(c1, c0 + w - 1))
    ok = keep & (r1 >= r0) & (c1 >= c0)
    idx = np.flatnonzero(ok)
    nr = (r1 - r0 + 1)[idx]
    nc = (c1 - c0 + 1)[idx]
    counts = nr * nc
    total = int(counts.sum())
    if total == 0 or n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pid = np.repeat(idx, counts)
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(total, dtype=np.int64) - starts
    ncr = np.repeat(nc, counts)
    row = np.repeat(r0[idx], counts) + local // ncr
    col = (np.repeat(c0[idx], counts) + local % ncr) % w
    return col * spec.beams + row, pid


def scan(world: World, scene: SceneWorld, timestamp_us: int, rng: np.random.Generator) -> LidarScan:
    """Ray-cast one LiDAR scan of ``scene`` at ``timestamp_us``.

    Args:
        world: the world.
        scene: one of ``world.scenes``.
        timestamp_us: microseconds.
        rng: the noise generator of this scan (seeded by the caller per scan, so scans are independent).
    Returns:
        :class:`LidarScan`.
    """
    spec = world.config.lidar
    global_from_ego = world.global_from_ego(scene, timestamp_us)
    global_from_lidar = global_from_ego @ ego_from_lidar()
    ego = _ego_primitive()
    ego_g = ego.placed(global_from_ego[:3, 3], float(np.arctan2(global_from_ego[1, 0], global_from_ego[0, 0])),
                       EGO_OWNER)
    prims = Primitives.concat([world.primitives(scene, timestamp_us), ego_g])
    dirs_s, elev, _ = _ray_grid(spec)
    dirs_g = dirs_s @ global_from_lidar[:3, :3].T
    origin = global_from_lidar[:3, 3]
    pair_ray, pair_prim = _candidate_pairs(prims, global_from_lidar, spec, elev)
    hits = cast_rays(origin, dirs_g, prims, pair_ray, pair_prim, world.town.road_z, spec.max_range)
    return _to_scan(world, scene, timestamp_us, prims, hits, dirs_s, dirs_g, origin, global_from_lidar, rng)


def _to_scan(world: World, scene: SceneWorld, timestamp_us: int, prims: Primitives, hits: Hits,
             dirs_s: np.ndarray, dirs_g: np.ndarray, origin: np.ndarray, global_from_lidar: np.ndarray,
             rng: np.random.Generator) -> LidarScan:
    spec = world.config.lidar
    owner_all = np.where(hits.prim >= 0, prims.owner[np.maximum(hits.prim, 0)], -1)
    valid = (hits.prim != NO_HIT) & (owner_all != EGO_OWNER)
    ray = np.flatnonzero(valid)
    t = hits.t[ray]
    prim = hits.prim[ray]
    ground = prim == GROUND
    hit_g = origin[None] + t[:, None] * dirs_g[ray]
    label = np.where(ground, 0, prims.label[np.maximum(prim, 0)]).astype(np.uint8)
    refl = np.where(ground, ROAD.reflectivity, prims.reflectivity[np.maximum(prim, 0)]).astype(np.float64)
    if ground.any():
        label[ground] = world.ground_label(hit_g[ground, :2])
    # Paint lies on the road plane and on nothing else.
    on_road = ground & (label == ROAD.label)
    if on_road.any():
        paint = world.town.paint(world.town.to_town(hit_g[on_road, :2]))
        r = refl[on_road]
        r[paint] = PAINT_REFLECTIVITY
        refl[on_road] = r
    cos_inc = np.abs((hits.normal[ray] * dirs_g[ray]).sum(axis=1))
    intensity = 255.0 * refl * (0.3 + 0.7 * cos_inc) + rng.normal(0.0, 1.0, len(ray))
    intensity = np.clip(np.round(intensity), 0, 255)
    noise = np.clip(rng.normal(0.0, spec.range_noise, len(ray)), -3 * spec.range_noise, 3 * spec.range_noise)
    xyz = (t + noise)[:, None] * dirs_s[ray]
    ring = ray % spec.beams
    points = np.concatenate([xyz, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)
    owner = np.where(ground, -1, prims.owner[np.maximum(prim, 0)]).astype(np.int32)
    counts = np.bincount(owner[owner >= 0], minlength=len(scene.agents)).astype(np.int64)
    return LidarScan(points, label, owner, int(timestamp_us), global_from_lidar, counts)
