"""Visibility masks: which voxels the keyframe's LiDAR observed and which the cameras can see.

Both masks come from exact ray traversal of the voxel grid (the 3D DDA of Amanatides & Woo),
vectorised over rays. Instead of stepping every ray voxel by voxel in a Python loop, a ray's
traversal is written as the set of voxel-plane crossings it makes: on axis ``a`` the ray crosses
the planes between ``floor(p_a(t0))`` and ``floor(p_a(t1))``; at each crossing it enters the voxel
whose index on ``a`` is the plane's (or the one below it when going down) and whose other two
indices are the floors of the ray's other coordinates there. Together with the voxel the ray starts
in, these are exactly the voxels the DDA visits (a ray passing exactly through an edge or corner
skips the voxels it only touches there, as the DDA does up to rounding). Every crossing of every ray
is computed at once with ``np.repeat``; no per-ray loop.

Definitions (all in the keyframe's ego frame, on the label grid ``[x, y, z]``):

- ``mask_lidar``: 1 where a voxel is traversed by a LiDAR ray from its sensor origin to a return
  (observed free) or holds a return (observed occupied) — the Occ3D definition, over the
  *aggregated* cloud: the keyframe's own scan, and the scene's static points of every scan, each
  ray from the origin of the scan that saw it (:class:`AggregatedRays`, thinned to one ray per
  ``aggregate_cell``). Rays are clipped to the grid; a return outside the grid still marks the
  voxels its ray crosses inside it. :func:`lidar_visibility` with one origin and one scan is the
  keyframe-only mask.
- ``mask_camera``: 1 where a voxel is crossed by a camera ray before or at the first occupied voxel
  on that ray, for at least one camera. Rays go from the camera centre through a lattice of image
  points (see :func:`camera_pixel_stride` for the density that guarantees every unoccluded voxel of
  a frustum is hit) until the grid's far side. A ray only crosses voxels that intersect its camera's
  frustum, so a voxel entirely outside every frustum is never camera-visible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.grid import GridSpec

__all__ = ["RayVoxels", "traverse_rays", "lidar_visibility", "AggregatedRays", "CameraView", "camera_pixel_stride", "frustum_max_range",
           "camera_rays", "camera_visibility", "VisibilityConfig"]


@dataclass(frozen=True)
class VisibilityConfig:
    """Parameters of the masks.

    Attributes:
        ray_chunk: rays traversed together (bounds memory: about 150 bytes per crossing; 16k rays keep
            the arrays of a chunk near the CPU caches, 15 % less CPU for the camera mask than 60k).
        camera_bands: distances (metres) at which camera rays are cut into segments; after each
            segment the rays that already hit an occupied voxel stop, which keeps the work close to
            the visible part of each ray (the result does not depend on the bands).
        camera_stride_px: pixel spacing of camera rays; None derives it per camera from
            :func:`camera_pixel_stride` (the spacing that hits every unoccluded voxel).
        aggregate_cell: the scene's static points are averaged on cells of this size (metres) for
            ``mask_lidar``, one ray per cell from the origin of its first point's scan.
    """

    ray_chunk: int = 16_000
    aggregate_cell: float = 0.5
    camera_bands: tuple[float, ...] = (6.0, 15.0, 30.0)
    camera_stride_px: float | None = None


@dataclass(frozen=True)
class RayVoxels:
    """Voxels crossed by a set of rays, one entry per (ray, voxel) crossing (unordered).

    Attributes:
        ray: ``(E,)`` int64 index of the ray.
        t: ``(E,)`` float64 ray parameter where the ray enters the voxel (metres when the directions
            are unit vectors).
        voxel: ``(E,)`` int64 row-major flat index into the grid.
    """

    ray: np.ndarray
    t: np.ndarray
    voxel: np.ndarray


@dataclass(frozen=True)
class _Block:
    """Crossings of one kind (start voxels, or x / y / z plane crossings) for a set of rays.

    ``count[i]`` consecutive entries of ``voxel`` and ``j`` belong to the i-th ray. The ``j``-th
    crossing of ray ``i`` happens at ``t = t_first[i] + j * t_step[i]``: within a block a ray's
    crossings are evenly spaced in t, so t is only computed for the few crossings that need it.
    """

    count: np.ndarray
    voxel: np.ndarray
    j: np.ndarray
    t_first: np.ndarray
    t_step: np.ndarray

    def t(self, entries: np.ndarray, owners: np.ndarray) -> np.ndarray:
        """Ray parameter of crossings ``entries`` (indices into this block) of rays ``owners``."""
        return self.t_first[owners] + self.j[entries] * self.t_step[owners]

    def owners(self, entries: np.ndarray) -> np.ndarray:
        """The ray (index into the block's rays) of each of ``entries`` (sorted indices)."""
        return np.searchsorted(np.cumsum(self.count), entries, side="right")


def traverse_rays(origins: np.ndarray, directions: np.ndarray, t_start: np.ndarray | float,
                  t_end: np.ndarray | float, grid: GridSpec) -> RayVoxels:
    """Every voxel each ray ``o + t d``, ``t_start <= t <= t_end``, passes through.

    Args:
        origins: ``(N, 3)`` metres, grid frame.
        directions: ``(N, 3)`` (any length; ``t`` is in units of it).
        t_start, t_end: ``(N,)`` ray parameter bounds (scalars broadcast).
        grid: the voxel grid; the segment is clipped to its range.
    Returns:
        :class:`RayVoxels`: the voxel holding the clipped segment's start, with ``t`` = the clipped
        start, and each further voxel with the ``t`` of the plane crossing that enters it. A voxel
        may be listed twice for one ray (only at the segment's start). Coordinates are resolved in
        float32 voxel units (about 1e-5 of a voxel).
    """
    rays = _Rays.build(origins, directions, grid)
    keep, blocks = _crossing_blocks(rays, np.arange(rays.n), t_start, t_end, grid)
    ray = np.concatenate([np.repeat(keep, b.count) for b in blocks])
    t = np.concatenate([np.repeat(b.t_first, b.count) + b.j * np.repeat(b.t_step, b.count) for b in blocks])
    voxel = np.concatenate([b.voxel for b in blocks]).astype(np.int64)
    return RayVoxels(ray, t, voxel)


@dataclass(frozen=True)
class _Rays:
    """Rays in voxel units (the grid is ``[0, shape)`` per axis, planes at the integers), with the
    parameters where each enters and leaves the grid's box. Columns are stored separately because
    every operation below works on one axis at a time."""

    p0: tuple[np.ndarray, np.ndarray, np.ndarray]
    dv: tuple[np.ndarray, np.ndarray, np.ndarray]
    enter: np.ndarray
    leave: np.ndarray

    @property
    def n(self) -> int:
        return len(self.enter)

    @classmethod
    def build(cls, origins: np.ndarray, directions: np.ndarray, grid: GridSpec) -> _Rays:
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), d.shape)
        shape = grid.shape
        p0, dv = [], []
        enter = np.full(len(d), -np.inf)
        leave = np.full(len(d), np.inf)
        for a in range(3):
            pa = (o[:, a] - grid.range_min[a]) / grid.voxel_size[a]
            da = d[:, a] / grid.voxel_size[a]
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (0.0 - pa) / da
                tb = (shape[a] - pa) / da
            # A ray parallel to a slab is inside it for all t or for none (then it enters at +inf).
            flat = da == 0
            if flat.any():
                inside = (pa >= 0) & (pa < shape[a])
                ta[flat] = np.where(inside[flat], -np.inf, np.inf)
                tb[flat] = np.inf
            np.maximum(enter, np.minimum(ta, tb), out=enter)
            np.minimum(leave, np.maximum(ta, tb), out=leave)
            p0.append(np.ascontiguousarray(pa))
            dv.append(np.ascontiguousarray(da))
        return cls(tuple(p0), tuple(dv), enter, leave)  # type: ignore[arg-type]


def _crossing_blocks(rays: _Rays, sel: np.ndarray, t_start: np.ndarray | float, t_end: np.ndarray | float,
                     grid: GridSpec) -> tuple[np.ndarray, list[_Block]]:
    """The kernel of the traversal: the crossings of rays ``sel`` over ``[t_start, t_end]`` in four
    blocks (start voxels, then the x, y and z plane crossings), each listing a ray's crossings
    contiguously, rays in order and, per ray, in increasing ``t``.

    Returns:
        ``keep`` ``(K,)`` int64: the rays (indices into ``rays``) whose clipped segment is not empty,
        and the blocks, whose ``count`` arrays are aligned with ``keep``.
    """
    t_lo = np.maximum(np.broadcast_to(np.asarray(t_start, np.float64), sel.shape), rays.enter[sel])
    t_hi = np.minimum(np.broadcast_to(np.asarray(t_end, np.float64), sel.shape), rays.leave[sel])
    ok = np.flatnonzero(t_lo < t_hi)
    keep = sel[ok]
    t_lo, t_hi = t_lo[ok], t_hi[ok]
    p0 = [c[keep] for c in rays.p0]
    dv = [c[keep] for c in rays.dv]
    shape = grid.shape
    strides = (shape[1] * shape[2], shape[2], 1)
    # Rounding can put a coordinate a hair outside [0, shape) at the segment's ends; clamping it
    # names the voxel the ray touches there, so no crossing needs filtering afterwards.
    start = np.zeros(len(keep), np.int32)
    for a in range(3):
        ia = np.floor(p0[a] + dv[a] * t_lo).astype(np.int32)
        np.clip(ia, 0, shape[a] - 1, out=ia)
        start += ia * np.int32(strides[a])
    k = len(keep)
    blocks = [_Block(np.ones(k, np.int64), start, np.zeros(k, np.int32), t_lo, np.zeros(k))]
    for a in range(3):
        up = dv[a] > 0
        i0 = np.floor(p0[a] + dv[a] * t_lo).astype(np.int64)
        i1 = np.floor(p0[a] + dv[a] * t_hi).astype(np.int64)
        # Never cross the plane that leaves the grid (the clipped end may sit exactly on it).
        i1 = np.where(up, np.minimum(i1, shape[a] - 1), np.maximum(i1, 0))
        count = np.where(dv[a] == 0, 0, np.maximum(np.where(up, i1 - i0, i0 - i1), 0))
        total = int(count.sum())
        if total == 0:
            blocks.append(_Block(count, np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(k), np.zeros(k)))
            continue
        j = np.arange(total, dtype=np.int32) - np.repeat((np.cumsum(count) - count).astype(np.int32), count)
        sign = np.where(up, 1, -1)
        # The j-th crossing of axis a: plane i0 + 1 + j going up (entering voxel i0 + 1 + j), plane
        # i0 - j going down (entering voxel i0 - 1 - j), at t = t_first + j * t_step.
        enter0 = np.where(up, i0 + 1, i0 - 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_first = (np.where(up, i0 + 1, i0) - p0[a]) / dv[a]
            t_step = sign / dv[a]
        flat = np.repeat((enter0 * strides[a]).astype(np.int32), count)
        flat += j * np.repeat((sign * strides[a]).astype(np.int32), count)
        jf = j.astype(np.float32)
        for b in range(3):
            if b == a:
                continue
            # Coordinate b at each crossing, as base + j * slope (float32 voxel units).
            cb = np.repeat((p0[b] + dv[b] * t_first).astype(np.float32), count)
            cb += jf * np.repeat((dv[b] * t_step).astype(np.float32), count)
            ib = cb.astype(np.int32)  # truncation = floor for c >= 0; -1 < c < 0 gives 0, as clamping would
            np.clip(ib, 0, shape[b] - 1, out=ib)
            ib *= np.int32(strides[b])
            flat += ib
        blocks.append(_Block(count, flat, j, t_first, t_step))
    return keep, blocks


@dataclass(frozen=True)
class AggregatedRays:
    """The scene's static LiDAR returns with the sensor origin of each, for the aggregated mask.

    Attributes:
        points: ``(N, 3)`` float32 returns, scene frame (``scene_from_global``), metres.
        origins: ``(N, 3)`` float32 the origin of the scan that saw each, same frame.
        scene_from_global: ``(4, 4)`` the scene frame (with the poses the labels used).
    """

    points: np.ndarray
    origins: np.ndarray
    scene_from_global: np.ndarray


def lidar_visibility(points: np.ndarray, origin: np.ndarray, grid: GridSpec,
                     config: VisibilityConfig = VisibilityConfig()) -> np.ndarray:
    """Occ3D's LiDAR mask: voxels traversed by a ray from its origin to a return, or holding one.

    Args:
        points: ``(N, 3+)`` returns, metres, grid frame (the keyframe's ego frame).
        origin: ``(3,)`` one sensor origin for all, or ``(N, 3)`` one per return, metres, same frame.
        grid: the label grid.
        config: chunk size.
    Returns:
        ``grid.shape`` uint8, 1 observed (free or occupied), 0 unobserved.
    """
    pts = np.asarray(points, np.float64)[:, :3]
    origins = np.asarray(origin, np.float64)
    per_ray = origins.ndim == 2
    if per_ray and origins.shape != pts.shape:
        raise ValueError(f"lidar_visibility: {len(origins)} origins for {len(pts)} returns")
    mask = np.zeros(grid.num_voxels, np.uint8)
    for s in range(0, len(pts), config.ray_chunk):
        # Direction = return - origin, t in [0, 1]: the ray ends exactly at the return, so the
        # return's voxel (if inside the grid) is the last one listed.
        o = origins[s:s + config.ray_chunk] if per_ray else origins.reshape(3)
        d = pts[s:s + config.ray_chunk] - o
        rays = _Rays.build(o, d, grid)
        _, blocks = _crossing_blocks(rays, np.arange(rays.n), 0.0, 1.0, grid)
        for b in blocks:
            mask[b.voxel] = 1
    return mask.reshape(grid.shape)


@dataclass(frozen=True)
class CameraView:
    """One pinhole camera in the label frame.

    Attributes:
        intrinsic: ``(3, 3)`` pixels.
        frame_from_cam: ``(4, 4)`` camera -> label frame (the keyframe's ego frame).
        width, height: image size, pixels.
    """

    intrinsic: np.ndarray
    frame_from_cam: np.ndarray
    width: int
    height: int


def camera_pixel_stride(intrinsic: np.ndarray, grid: GridSpec, max_range: float) -> float:
    """Pixel spacing of camera rays that hits every unoccluded voxel whose centre is in the image.

    A ray passes through a voxel if it passes through the voxel's inscribed sphere (diameter = the
    smallest voxel edge ``v``), i.e. if it is within ``asin(v / 2r) >= v / 2r`` radians of the
    direction to the centre at distance ``r``. The lattice of image points (borders included) puts a
    point within ``s / sqrt(2)`` pixels of any point of the image, and a pixel distance ``p`` spans
    at most ``p / f`` radians (``f`` the smaller focal length; less off-axis). So a spacing
    ``s < f * v / (sqrt(2) * max_range)`` sends a ray through every voxel within ``max_range`` of
    the camera whose centre projects into the image and whose view is not blocked. For nuScenes'
    front cameras (f about 1266 px) on the default grid (farthest corner about 72 m) that is about
    6 px, for the rear camera (f about 809 px) about 4 px: 40 to 90 thousand rays per camera.

    Args:
        intrinsic: ``(3, 3)`` pinhole matrix, pixels.
        grid: the label grid (``v`` = its smallest voxel edge).
        max_range: farthest distance from the camera to the grid, metres.
    Returns:
        Spacing in pixels (a safety factor of 0.95 below the bound).
    """
    f = float(min(intrinsic[0, 0], intrinsic[1, 1]))
    return 0.95 * f * min(grid.voxel_size) / (np.sqrt(2.0) * max_range)


def _grid_corners(grid: GridSpec) -> np.ndarray:
    lo, hi = np.asarray(grid.range_min), np.asarray(grid.range_max)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def frustum_max_range(view: CameraView, grid: GridSpec) -> float:
    """Farthest distance from the camera centre to a point of the grid inside its viewing pyramid.

    The intersection of the grid's box and the pyramid is a convex polytope, so the farthest point
    is one of its vertices: a box corner inside the pyramid, a box edge crossing a side plane of
    the pyramid, or a pyramid edge (an image corner's ray) leaving the box. All are computed
    exactly; the result bounds the distance of every voxel a ray of this camera can reach.
    """
    cam_from_frame = np.linalg.inv(view.frame_from_cam)
    k_inv = np.linalg.inv(view.intrinsic)
    corners_px = np.array([[0, 0, 1], [view.width, 0, 1], [view.width, view.height, 1], [0, view.height, 1]], float)
    edges_cam = corners_px @ k_inv.T
    normals = np.array([np.cross(edges_cam[i], edges_cam[(i + 1) % 4]) for i in range(4)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    if normals @ np.array([0.0, 0.0, 1.0]) @ np.ones(4) < 0:  # keep them pointing into the pyramid
        normals = -normals
    box = _grid_corners(grid) @ cam_from_frame[:3, :3].T + cam_from_frame[:3, 3]
    cand = [box]
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") != 1:  # box edges join corners that differ on one axis
                continue
            da, db = normals @ box[a], normals @ box[b]
            cross = (da * db) < 0
            w = da[cross] / (da[cross] - db[cross])
            cand.append(box[a] + w[:, None] * (box[b] - box[a]))
    pts = np.concatenate(cand)
    inside = np.all(pts @ normals.T >= -1e-9, axis=1)
    best = float(np.linalg.norm(pts[inside], axis=1).max()) if inside.any() else 0.0
    # The image corners' rays, to where they leave the box.
    dirs = edges_cam @ view.frame_from_cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rays = _Rays.build(view.frame_from_cam[:3, 3], dirs, grid)
    exits = rays.leave[rays.enter < rays.leave]
    return max(best, float(exits.max()) if len(exits) else 0.0)


def camera_rays(view: CameraView, grid: GridSpec, stride_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rays of one camera through a lattice of image points, in the label frame.

    The lattice spans the whole image, borders included (``u`` from 0 to ``width``, ``v`` from 0 to
    ``height``), at a spacing no larger than ``stride_px`` (default :func:`camera_pixel_stride` for the
    grid's farthest corner from the camera).

    Returns:
        ``origin`` ``(3,)`` camera centre and ``directions`` ``(R, 3)`` unit vectors, label frame.
    """
    origin = view.frame_from_cam[:3, 3].copy()
    if stride_px is None:
        stride_px = camera_pixel_stride(view.intrinsic, grid, max(frustum_max_range(view, grid), 1.0))
    nu = int(np.ceil(view.width / stride_px)) + 1
    nv = int(np.ceil(view.height / stride_px)) + 1
    u, v = np.meshgrid(np.linspace(0.0, view.width, nu), np.linspace(0.0, view.height, nv), indexing="xy")
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    d_cam = pix @ np.linalg.inv(view.intrinsic).T
    d = d_cam @ view.frame_from_cam[:3, :3].T
    return origin, d / np.linalg.norm(d, axis=1, keepdims=True)


def camera_visibility(occupied: np.ndarray, views: list[CameraView], grid: GridSpec,
                      config: VisibilityConfig = VisibilityConfig()) -> np.ndarray:
    """Voxels seen by at least one camera: crossed by a camera ray up to and including its first
    occupied voxel.

    Args:
        occupied: ``grid.shape`` bool, True where a voxel is occupied (blocks the view).
        views: the cameras, in the label frame.
        grid: the label grid.
        config: ray spacing, chunking and distance bands.
    Returns:
        ``grid.shape`` uint8, 1 visible from some camera, 0 not.
    """
    occ = np.asarray(occupied, bool).reshape(-1)
    if occ.size != grid.num_voxels:
        raise ValueError(f"occupancy grid has {occ.size} voxels, the grid {grid.shape} has {grid.num_voxels}")
    mask = np.zeros(grid.num_voxels, np.uint8)
    bands = (0.0, *config.camera_bands, np.inf)
    for view in views:
        origin, dirs = camera_rays(view, grid, config.camera_stride_px)
        for s in range(0, len(dirs), config.ray_chunk):
            _cast_until_hit(origin, dirs[s:s + config.ray_chunk], occ, grid, bands, mask)
    return mask.reshape(grid.shape)


def _cast_until_hit(origin: np.ndarray, dirs: np.ndarray, occ: np.ndarray, grid: GridSpec,
                    bands: tuple[float, ...], mask: np.ndarray) -> None:
    """Mark in ``mask`` the voxels of each ray up to and including its first occupied one."""
    rays = _Rays.build(origin, dirs, grid)
    alive = np.flatnonzero(rays.enter < rays.leave)
    for lo, hi in zip(bands[:-1], bands[1:]):
        if len(alive) == 0:
            return
        keep, blocks = _crossing_blocks(rays, alive, lo, hi, grid)
        # Each block lists a ray's crossings in increasing t, so a ray's first occupied crossing in
        # a block is its first blocked entry there; the earliest over the blocks is where it stops.
        first = np.full(len(keep), np.inf)
        for b in blocks:
            blocked = np.flatnonzero(occ[b.voxel])
            if len(blocked) == 0:
                continue
            owner = b.owners(blocked)
            lead = np.ones(len(blocked), bool)
            lead[1:] = owner[1:] != owner[:-1]
            ray = owner[lead]  # unique within a block
            first[ray] = np.minimum(first[ray], b.t(blocked[lead], ray))
        hit = np.isfinite(first)
        for b in blocks:
            if not hit.any():  # no ray stops in this band: every crossing is seen
                mask[b.voxel] = 1
                continue
            # Crossing j of a ray is seen when its t is at most the ray's first hit: j <= j_max. The
            # small slack keeps the hit voxel itself (t computed the same way) on rounding.
            with np.errstate(divide="ignore", invalid="ignore"):
                j_max = np.floor((first - b.t_first) / b.t_step + 1e-6)
            j_max = np.where(b.t_step == 0, np.where(b.t_first <= first, 0, -1), j_max)
            j_max = np.nan_to_num(j_max, nan=-1, posinf=2 ** 30, neginf=-1).astype(np.int32)
            seen = b.j <= np.repeat(j_max, b.count)
            mask[b.voxel[seen]] = 1
        stopped = np.zeros(rays.n, bool)
        stopped[keep[np.isfinite(first)]] = True
        alive = alive[~stopped[alive] & (rays.leave[alive] > hi)]
