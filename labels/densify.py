"""Densification (step 4 of SurroundOcc's generator): normals, Poisson reconstruction, density trim.

Open3D does the heavy lifting. Two facts shape this module:

- Poisson's output depends on its thread count (checked on open3d 0.20: 1 and 2 threads give
  different vertices for the same input), and it crashes when asked for more threads than there are
  cores. The thread count is therefore explicit, capped at the core count, and pinned to one by
  :class:`~labels.config.OccConfig` so labels do not depend on how many workers run.
- Normal *estimation* is per point and independent of threads; their *orientation* is done here in
  numpy, towards the sensor that saw each point (a wall seen from both sides gets both sides right,
  where orienting everything towards one keyframe's sensor cannot).
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

__all__ = ["voxel_downsample", "estimate_normals", "poisson_vertices", "depth_for_cell", "ownership_margin",
           "MIN_POISSON_POINTS"]

MIN_POISSON_POINTS = 16
"""Below this many points Poisson is not attempted; the points themselves are returned."""


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


@contextlib.contextmanager
def _native_stderr_silenced():
    """PoissonRecon prints warnings (``getValue assumes leaf node``) straight to file descriptor 2,
    past open3d's verbosity setting; silence that descriptor for the call."""
    fd = 2  # the C library's stderr, whatever Python's sys.stderr has been replaced with
    try:
        sys.stderr.flush()
    except (AttributeError, OSError, ValueError):
        pass
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def voxel_downsample(points: np.ndarray, cell: float, *attributes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Average points on a cubic grid of ``cell`` metres.

    Args:
        points: ``(N, 3)`` metres, any frame.
        cell: cell edge, metres; ``<= 0`` returns the inputs unchanged.
        attributes: arrays with ``N`` rows; each output row takes the row of the cell's first point
            (in input order), which keeps the result independent of summation order.
    Returns:
        ``(points (M, 3) float32, *attributes (M, ...))``, cells in ascending key order.
    """
    if cell <= 0 or len(points) == 0:
        return (np.asarray(points, np.float32), *attributes)
    p = np.asarray(points, np.float32)
    key3 = np.floor(p * np.float32(1.0 / cell)).astype(np.int32)
    key3 -= key3.min(axis=0)
    span = key3.max(axis=0).astype(np.int64) + 1
    key = (key3[:, 0].astype(np.int64) * span[1] + key3[:, 1]) * span[2] + key3[:, 2]
    order = np.argsort(key)
    sorted_key = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    counts = np.diff(np.r_[starts, len(order)])
    mean = np.add.reduceat(p[order], starts, axis=0, dtype=np.float64) / counts[:, None]
    first = np.minimum.reduceat(order, starts)  # the cell's first point in input order, whatever the sort
    return (mean.astype(np.float32), *(np.asarray(a)[first] for a in attributes))


def estimate_normals(points: np.ndarray, view_points: np.ndarray, knn: int) -> np.ndarray:
    """Unit normals from the ``knn`` nearest neighbours, each pointing towards its viewpoint.

    Args:
        points: ``(N, 3)`` metres.
        view_points: ``(N, 3)`` or ``(3,)``: where the sensor was, same frame.
        knn: neighbours per point (SurroundOcc: 20).
    Returns:
        ``(N, 3)`` float64 normals with ``dot(n, view - p) >= 0``.
    """
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(knn)))
    normals = np.asarray(pcd.normals)
    to_view = np.asarray(view_points, np.float64) - np.asarray(points, np.float64)
    flip = np.einsum("ij,ij->i", normals, np.broadcast_to(to_view, normals.shape)) < 0
    normals[flip] *= -1.0
    return normals


def depth_for_cell(points: np.ndarray, cell: float, max_depth: int, scale: float = 1.1) -> int:
    """Smallest octree depth whose finest cell over ``points``' bounding cube is at most ``cell``.

    Open3D's Poisson fits its octree to the bounding cube of the points grown by ``scale`` (1.1).
    """
    if len(points) == 0:
        return 1
    extent = float(np.max(np.ptp(np.asarray(points, np.float64), axis=0))) * scale
    depth = int(np.ceil(np.log2(max(extent / cell, 2.0))))
    return int(min(max(depth, 1), max_depth))


def poisson_mesh(points: np.ndarray, normals: np.ndarray, depth: int, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson surface of oriented points: its vertices and their densities.

    Args:
        points: ``(N, 3)`` metres.
        normals: ``(N, 3)`` unit normals, oriented.
        depth: octree depth.
        threads: Poisson threads (capped at the core count: more crashes open3d).
    Returns:
        ``(vertices (V, 3) float64, densities (V,) float64)``, same frame; a density is the octree
        depth of the samples supporting the vertex (low = far from any sample). Fewer than
        :data:`MIN_POISSON_POINTS` points come back as they are, with infinite density.
    """
    points = np.asarray(points, np.float64)
    if len(points) < MIN_POISSON_POINTS:
        return points.copy(), np.full(len(points), np.inf)
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    n_threads = int(max(1, min(threads, os.cpu_count() or 1)))
    with _native_stderr_silenced():
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), n_threads=n_threads)
    vertices = np.asarray(mesh.vertices)
    if len(vertices) == 0:
        return points.copy(), np.full(len(points), np.inf)
    return vertices, np.asarray(densities)


def density_trim(densities: np.ndarray, density_quantile: float) -> np.ndarray:
    """``(V,)`` bool: vertices kept by SurroundOcc's trim (density at or above the quantile of the
    finite densities; infinite ones, points kept as they are, always stay)."""
    densities = np.asarray(densities)
    finite = np.isfinite(densities)
    if density_quantile <= 0 or not finite.any():
        return np.ones(len(densities), bool)
    return ~finite | (densities >= np.quantile(densities[finite], density_quantile))


def poisson_vertices(points: np.ndarray, normals: np.ndarray, depth: int, density_quantile: float,
                     threads: int = 1) -> np.ndarray:
    """The vertices of the well-supported part of :func:`poisson_mesh`'s surface.

    Args:
        points, normals, depth, threads: as :func:`poisson_mesh`.
        density_quantile: vertices with density below this quantile of all vertex densities are
            dropped (Poisson's closing surfaces far from any sample).
    Returns:
        ``(V, 3)`` float64 vertices, same frame (the points themselves when there are too few).
    """
    vertices, densities = poisson_mesh(points, normals, depth, threads)
    return vertices[density_trim(densities, density_quantile)]


def ownership_margin(cell: float) -> float:
    """Metres a cloud's bounding box is grown to claim the vertices of :func:`poisson_vertices_many`:
    a quarter of the lattice gap, so grown boxes of neighbours stay apart by half the gap."""
    return 2.0 * cell + 0.5


def poisson_vertices_many(clouds: list[tuple[np.ndarray, np.ndarray]], cell: float, density_quantile: float,
                          threads: int = 1, max_depth: int = 12) -> list[np.ndarray]:
    """Poisson surfaces of many small clouds (e.g. objects in their own frames) in one reconstruction.

    Each Poisson call costs about a quarter of a second before it looks at a single point, which
    dominates for objects of a few thousand points. The clouds are laid out side by side on a square
    lattice whose pitch leaves empty space between them, meshed together, and the vertices are split
    back by ownership: a vertex belongs to the cloud whose bounding box, grown by
    :func:`ownership_margin`, holds it (the grown boxes never overlap); vertices in no such box (the
    closing surfaces Poisson inflates between clouds) belong to none and are dropped. Each cloud's
    vertices are then trimmed by its own density quantile, so the result is what separate
    reconstructions at the same cell size would give, up to Poisson's global solve.

    Args:
        clouds: ``(points (N_i, 3), normals (N_i, 3))`` per cloud, each in its own frame, metres.
        cell: finest octree cell wanted, metres (sets the depth over the whole lattice).
        density_quantile: per-cloud trim, as :func:`poisson_vertices`.
        threads: Poisson threads.
        max_depth: upper bound on the octree depth.
    Returns:
        Vertices ``(V_i, 3)`` float64 per cloud, in that cloud's own frame; a cloud with fewer than
        :data:`MIN_POISSON_POINTS` points comes back as its points.
    """
    out: list[np.ndarray] = [np.asarray(p, np.float64) for p, _ in clouds]
    todo = [i for i, (p, _) in enumerate(clouds) if len(p) >= MIN_POISSON_POINTS]
    if not todo:
        return out
    lows = {i: np.asarray(clouds[i][0], np.float64).min(axis=0) for i in todo}
    extent = max(float(np.ptp(np.asarray(clouds[i][0], np.float64), axis=0).max()) for i in todo)
    gap = 4.0 * ownership_margin(cell)  # 8 cells + 2 m: wide enough that the surfaces of neighbours do not touch
    pitch = extent + gap
    cols = int(np.ceil(np.sqrt(len(todo))))
    offsets = {i: np.array([(k % cols) * pitch, (k // cols) * pitch, 0.0]) - lows[i] for k, i in enumerate(todo)}
    pts = np.concatenate([np.asarray(clouds[i][0], np.float64) + offsets[i] for i in todo])
    nrm = np.concatenate([np.asarray(clouds[i][1], np.float64) for i in todo])
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    n_threads = int(max(1, min(threads, os.cpu_count() or 1)))
    depth = depth_for_cell(pts, cell, max_depth)
    with _native_stderr_silenced():
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), n_threads=n_threads)
    vertices = np.asarray(mesh.vertices)
    densities = np.asarray(densities)
    margin = ownership_margin(cell)
    for i in todo:
        p = np.asarray(clouds[i][0], np.float64) + offsets[i]
        lo, hi = p.min(axis=0) - margin, p.max(axis=0) + margin
        sel = np.all((vertices >= lo) & (vertices <= hi), axis=1)
        v, d = vertices[sel], densities[sel]
        if len(v) == 0:
            continue
        if density_quantile > 0:
            v = v[d >= np.quantile(d, density_quantile)]
        out[i] = v - offsets[i]
    return out
