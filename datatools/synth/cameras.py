"""The six surround cameras: nuScenes-like calibration and ray-cast rendering.

Each pixel's ray is cast into the same analytic world the LiDAR sees, at the camera's own timestamp
and ego pose, so images and point clouds are geometrically consistent (a LiDAR point projected with
the stored calibration lands on the pixel showing the same surface). A pixel's colour is its
surface's albedo (road paint included) with Lambert shading under a fixed sun, a deterministic
value-noise texture (so feature detectors and photometric losses have something to hold on to) and a
little haze; rays that meet nothing show a sky gradient.

Camera frame (nuScenes): x right, y down, z along the optical axis.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from datatools.geometry import make_transform
from datatools.synth.materials import LAWN, PAINT_COLOR, ROAD, SKY_HORIZON, SKY_TOP
from datatools.synth.primitives import Primitives
from datatools.synth.raycast import GROUND, NO_HIT, Hits, cast_rays
from datatools.synth.world import SceneWorld, World

__all__ = ["CameraSpec", "CAMERAS", "Render", "render"]

_REF_WIDTH, _REF_HEIGHT = 1600, 900
_MAX_RANGE = 150.0
_NEAR = 0.05
_SUN = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig.

    Attributes:
        channel: nuScenes channel name.
        yaw_deg: heading of the optical axis in the ego frame, degrees (counter-clockwise from +x).
        translation: ``(x, y, z)`` in the ego frame, metres.
        focal: focal length at 1600 x 900, pixels.
        principal: ``(cx, cy)`` at 1600 x 900, pixels.
        time_offset_us: capture time relative to the keyframe's LiDAR timestamp (nuScenes cameras fire
            as the LiDAR sweeps past them, up to ~45 ms earlier).
    """

    channel: str
    yaw_deg: float
    translation: tuple[float, float, float]
    focal: float
    principal: tuple[float, float]
    time_offset_us: int

    def ego_from_cam(self) -> np.ndarray:
        """``(4, 4)`` float64 camera -> ego."""
        a = np.deg2rad(self.yaw_deg)
        forward = np.array([np.cos(a), np.sin(a), 0.0])
        right = np.array([np.sin(a), -np.cos(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        return make_transform(np.stack([right, down, forward], axis=1), self.translation)

    def intrinsic(self, width: int, height: int) -> np.ndarray:
        """``(3, 3)`` float64 pinhole matrix for an image of ``width`` x ``height`` pixels."""
        sx, sy = width / _REF_WIDTH, height / _REF_HEIGHT
        return np.array([[self.focal * sx, 0.0, self.principal[0] * sx],
                         [0.0, self.focal * sy, self.principal[1] * sy],
                         [0.0, 0.0, 1.0]])


CAMERAS: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT", 0.0, (1.70, 0.02, 1.51), 1266.0, (812.0, 480.0), -37_000),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.50), 1260.0, (808.0, 495.0), -29_000),
    CameraSpec("CAM_BACK_RIGHT", -110.0, (1.03, -0.48, 1.56), 1259.0, (808.0, 501.0), -21_000),
    CameraSpec("CAM_BACK", 180.0, (0.03, 0.01, 1.57), 809.0, (829.0, 481.0), -12_000),
    CameraSpec("CAM_BACK_LEFT", 110.0, (1.04, 0.48, 1.57), 1256.0, (818.0, 502.0), -3_000),
    CameraSpec("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 1272.0, (826.0, 479.0), -45_000),
)
"""The rig, in the devkit's order (clockwise from the front)."""


@dataclass(frozen=True)
class Render:
    """One rendered image.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB.
        timestamp: capture time, microseconds.
        global_from_ego: ``(4, 4)`` ego pose at ``timestamp``.
        visible: ``(A,)`` int64 pixels showing each agent of the scene.
        unoccluded: ``(A,)`` int64 pixels each agent would cover if nothing were in front of it.
        depth: ``(H, W)`` float32 camera-frame z of the surface seen at each pixel, metres (inf: sky).
        owner: ``(H, W)`` int32 agent index seen at each pixel, -1 for structure, ground and sky.
    """

    image: np.ndarray
    timestamp: int
    global_from_ego: np.ndarray
    visible: np.ndarray
    unoccluded: np.ndarray
    depth: np.ndarray
    owner: np.ndarray


_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def _candidate_pairs(prims: Primitives, cam_from_global: np.ndarray, k: np.ndarray, width: int,
                     height: int) -> tuple[np.ndarray, np.ndarray]:
    """Conservative (pixel, primitive) candidates: the image rectangle of each primitive's bounding box,
    clipped to the near plane (exact for a convex box, so no pixel that can see it is missed)."""
    corners = prims.corners() @ cam_from_global[:3, :3].T + cam_from_global[:3, 3]  # (P, 8, 3)
    dist = np.linalg.norm(prims.center @ cam_from_global[:3, :3].T + cam_from_global[:3, 3], axis=1)
    keep = (dist - prims.bounding_radius() < _MAX_RANGE) & (corners[..., 2].max(axis=1) > _NEAR)
    a = corners[:, _EDGES[:, 0]]
    b = corners[:, _EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(crosses, (_NEAR - za) / (zb - za), 0.0)
    clip = a + f[..., None] * (b - a)
    pts = np.concatenate([corners, clip], axis=1)  # (P, 20, 3)
    valid = np.concatenate([corners[..., 2] >= _NEAR, crosses], axis=1)
    z = np.where(valid, pts[..., 2], 1.0)
    u = k[0, 0] * pts[..., 0] / z + k[0, 2]
    v = k[1, 1] * pts[..., 1] / z + k[1, 2]
    big = 1e9
    umin = np.where(valid, u, big).min(axis=1)
    umax = np.where(valid, u, -big).max(axis=1)
    vmin = np.where(valid, v, big).min(axis=1)
    vmax = np.where(valid, v, -big).max(axis=1)
    c0 = np.clip(np.floor(umin - 0.5), 0, width).astype(np.int64)
    c1 = np.clip(np.ceil(umax - 0.5), -1, width - 1).astype(np.int64)
    r0 = np.clip(np.floor(vmin - 0.5), 0, height).astype(np.int64)
    r1 = np.clip(np.ceil(vmax - 0.5), -1, height - 1).astype(np.int64)
    ok = keep & (c1 >= c0) & (r1 >= r0)
    idx = np.flatnonzero(ok)
    nc = (c1 - c0 + 1)[idx]
    counts = (r1 - r0 + 1)[idx] * nc
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pid = np.repeat(idx, counts)
    local = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    ncr = np.repeat(nc, counts)
    row = np.repeat(r0[idx], counts) + local // ncr
    col = np.repeat(c0[idx], counts) + local % ncr
    return row * width + col, pid


@functools.lru_cache(maxsize=16)
def _pixel_rays(cam: CameraSpec, width: int, height: int) -> np.ndarray:
    """Unit ray of every pixel centre ``(H * W, 3)`` in the camera frame, row-major. Cached, read-only."""
    k = cam.intrinsic(width, height)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d.setflags(write=False)
    return d


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (iz.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 65536.0


def _value_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Smooth value noise in [0, 1) at points ``(N, 3)`` with lattice spacing ``scale`` metres."""
    q = p / scale
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
    return out


def render(world: World, scene: SceneWorld, cam: CameraSpec, lidar_timestamp_us: int,
           image_size: tuple[int, int]) -> Render:
    """Render ``cam`` for the keyframe whose LiDAR timestamp is ``lidar_timestamp_us``.

    Args:
        world, scene: the world and the scene.
        cam: the camera.
        lidar_timestamp_us: the keyframe's LiDAR timestamp; the camera fires at
            ``lidar_timestamp_us + cam.time_offset_us``.
        image_size: ``(width, height)`` pixels.
    Returns:
        :class:`Render`.
    """
    width, height = image_size
    ts = int(lidar_timestamp_us + cam.time_offset_us)
    global_from_ego = world.global_from_ego(scene, ts)
    global_from_cam = global_from_ego @ cam.ego_from_cam()
    cam_from_global = np.linalg.inv(global_from_cam)
    k = cam.intrinsic(width, height)
    prims = world.primitives(scene, ts)
    dirs = _pixel_rays(cam, width, height) @ global_from_cam[:3, :3].T
    origin = global_from_cam[:3, 3]
    pair_ray, pair_prim = _candidate_pairs(prims, cam_from_global, k, width, height)
    hits = cast_rays(origin, dirs, prims, pair_ray, pair_prim, world.town.road_z, _MAX_RANGE)
    n_agents = len(scene.agents)
    owner = np.where(hits.prim >= 0, prims.owner[np.maximum(hits.prim, 0)], -1)
    visible = np.bincount(owner[owner >= 0], minlength=n_agents).astype(np.int64)
    unoccluded = _unoccluded(origin, dirs, prims, pair_ray, pair_prim, n_agents)
    image = _shade(world, hits, prims, origin, dirs)
    z_cam = (hits.t * _pixel_rays(cam, width, height)[:, 2]).astype(np.float32)
    return Render(image.reshape(height, width, 3), ts, global_from_ego, visible, unoccluded,
                  z_cam.reshape(height, width), owner.astype(np.int32).reshape(height, width))


def _unoccluded(origin: np.ndarray, dirs: np.ndarray, prims: Primitives, pair_ray: np.ndarray,
                pair_prim: np.ndarray, n_agents: int) -> np.ndarray:
    """Pixels each agent covers with everything else removed (the denominator of its visibility)."""
    out = np.zeros(n_agents, np.int64)
    agent_pairs = prims.owner[pair_prim] >= 0
    if not agent_pairs.any() or n_agents == 0:
        return out
    r, p = pair_ray[agent_pairs], pair_prim[agent_pairs]
    # Cast the agents alone (no ground: a box on the ground is never hidden by the ground itself).
    hits = cast_rays(origin, dirs, prims, r, p, -1e9, _MAX_RANGE)
    sub = np.flatnonzero(hits.prim >= 0)
    owners = prims.owner[hits.prim[sub]]
    return np.bincount(owners, minlength=n_agents).astype(np.int64)


def _shade(world: World, hits: Hits, prims: Primitives, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB of each pixel ray."""
    sky = np.asarray(SKY_HORIZON, np.float64)[None] + np.clip(dirs[:, 2:3] * 3, 0, 1) * (
        np.asarray(SKY_TOP, np.float64) - np.asarray(SKY_HORIZON, np.float64))[None]
    color = sky.copy()
    hit = hits.prim != NO_HIT
    idx = np.flatnonzero(hit)
    if len(idx) == 0:
        return color.astype(np.uint8)
    t = hits.t[idx]
    p = origin[None] + t[:, None] * dirs[idx]
    prim = hits.prim[idx]
    ground = prim == GROUND
    albedo = np.zeros((len(idx), 3))
    albedo[~ground] = prims.color[prim[~ground]]
    if ground.any():
        gp = p[ground]
        on_road = world.town.on_road(world.town.to_town(gp[:, :2]))
        g = np.where(on_road[:, None], np.asarray(ROAD.color, np.float64)[None], np.asarray(LAWN.color, np.float64)[None])
        paint = on_road & world.town.paint(world.town.to_town(gp[:, :2]))
        g[paint] = PAINT_COLOR
        albedo[ground] = g
    nrm = hits.normal[idx]
    lambert = np.clip((nrm * _SUN[None]).sum(axis=1), 0, 1)
    shade = 0.45 + 0.55 * lambert
    grain = _hash01(*np.floor(p / 0.12).T)
    tex = 0.82 + 0.12 * _value_noise(p, 0.9) + 0.08 * grain
    c = albedo * (shade * tex)[:, None]
    haze = np.clip(t / _MAX_RANGE, 0, 1)[:, None] ** 1.5
    c = c * (1 - haze) + sky[idx] * haze
    color[idx] = c
    return np.clip(np.round(color), 0, 255).astype(np.uint8)
