"""Exact ray casting against :class:`~datatools.synth.primitives.Primitives` and a ground plane.

The caller (a LiDAR or a camera) knows which rays can possibly meet which primitive (its ray grid
lets it bound every primitive's footprint cheaply) and passes those candidate ``(ray, primitive)``
pairs. Every pair is then intersected exactly, vectorised per primitive kind, and each ray keeps its
nearest hit. Rays share one origin (the sensor centre).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.synth.primitives import KIND_BOX, KIND_CYLINDER, KIND_SPHERE, Primitives

__all__ = ["Hits", "GROUND", "NO_HIT", "cast_rays"]

GROUND = -2
"""``Hits.prim`` value of a ray that ends on the ground plane."""
NO_HIT = -1
"""``Hits.prim`` value of a ray that meets nothing within range."""

_EPS = 1e-6
_PAIR_CHUNK = 2_000_000  # pairs per kernel call: bounds temporary memory to a few hundred MB


@dataclass(frozen=True)
class Hits:
    """Nearest hit of each ray.

    Attributes:
        t: ``(N,)`` float64 distance along the (unit) ray, metres; ``inf`` where nothing was hit.
        prim: ``(N,)`` int64 index of the primitive hit, :data:`GROUND` or :data:`NO_HIT`.
        normal: ``(N, 3)`` float64 outward unit normal at the hit, same frame as the rays.
    """

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray


def cast_rays(origin: np.ndarray, dirs: np.ndarray, prims: Primitives, pair_ray: np.ndarray,
              pair_prim: np.ndarray, ground_z: float, max_range: float) -> Hits:
    """Nearest intersection of each ray with the candidate primitives and the plane ``z = ground_z``.

    Args:
        origin: ``(3,)`` common origin of the rays, metres.
        dirs: ``(N, 3)`` unit directions, same frame as ``prims``.
        prims: the solids.
        pair_ray, pair_prim: ``(M,)`` int64 candidate pairs (ray index, primitive index); pairs that do
            not intersect are simply discarded, so a conservative candidate set is correct.
        ground_z: height of the ground plane, metres (the plane is infinite).
        max_range: hits farther than this are ignored, metres.
    Returns:
        :class:`Hits` for the N rays.
    """
    n = len(dirs)
    best_t = np.full(n, np.inf)
    best_p = np.full(n, NO_HIT, np.int64)
    normal = np.zeros((n, 3))
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < -1e-9, (ground_z - origin[2]) / dz, np.inf)
    ground = (tg > _EPS) & (tg <= max_range)
    best_t[ground] = tg[ground]
    best_p[ground] = GROUND
    normal[ground] = (0.0, 0.0, 1.0)
    for start in range(0, len(pair_ray), _PAIR_CHUNK):
        rays = pair_ray[start:start + _PAIR_CHUNK]
        pid = pair_prim[start:start + _PAIR_CHUNK]
        kinds = prims.kind[pid]
        found = []
        for kind, kernel in ((KIND_BOX, _box), (KIND_CYLINDER, _cylinder), (KIND_SPHERE, _sphere)):
            sel = np.flatnonzero(kinds == kind)
            if len(sel) == 0:
                continue
            r, p = rays[sel], pid[sel]
            t, nrm = kernel(origin, dirs[r], prims.center[p], prims.half[p], prims.yaw[p])
            ok = np.isfinite(t) & (t <= max_range)
            if ok.any():
                found.append((r[ok], p[ok], t[ok], nrm[ok]))
                # Nearest hit per ray: an unbuffered minimum (much cheaper than sorting the pairs).
                np.minimum.at(best_t, r[ok], t[ok])
        for r, p, t, nrm in found:
            win = t == best_t[r]
            best_p[r[win]] = p[win]
            normal[r[win]] = nrm[win]
    return Hits(best_t, best_p, normal)


def _box(origin: np.ndarray, d: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray):
    """Slab test in each box's own frame; ``(M,)`` t (inf: miss) and ``(M, 3)`` world normals."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = origin[None] - center
    ox = c * rel[:, 0] + s * rel[:, 1]
    oy = -s * rel[:, 0] + c * rel[:, 1]
    oz = rel[:, 2]
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    dzz = d[:, 2]
    o = np.stack([ox, oy, oz], axis=1)
    dl = np.stack([dx, dy, dzz], axis=1)
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    inv = 1.0 / dl
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    axis = np.argmax(tmin, axis=1)
    tn = np.take_along_axis(tmin, axis[:, None], axis=1)[:, 0]
    tf = tmax.min(axis=1)
    hit = (tn <= tf) & (tn > _EPS)
    t = np.where(hit, tn, np.inf)
    sign = -np.sign(np.take_along_axis(dl, axis[:, None], axis=1)[:, 0])
    nl = np.zeros((len(t), 3))
    nl[np.arange(len(t)), axis] = sign
    nrm = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], axis=1)
    return t, nrm


def _cylinder(origin: np.ndarray, d: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray):
    """Vertical capped cylinder: side quadric and the two caps."""
    del yaw
    r = half[:, 0]
    hz = half[:, 2]
    ox = origin[0] - center[:, 0]
    oy = origin[1] - center[:, 1]
    oz = origin[2] - center[:, 2]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    cc = ox ** 2 + oy ** 2 - r ** 2
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    zs = oz + ts * d[:, 2]
    side_ok = (disc >= 0) & (a > 1e-12) & (ts > _EPS) & (np.abs(zs) <= hz)
    t_side = np.where(side_ok, ts, np.inf)
    # A ray entering through a cap meets the top when going down and the bottom when going up.
    cap_z = np.where(d[:, 2] < 0, hz, -hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (cap_z - oz) / d[:, 2]
    px = ox + tc * d[:, 0]
    py = oy + tc * d[:, 1]
    cap_ok = (np.abs(d[:, 2]) > 1e-12) & (tc > _EPS) & (px ** 2 + py ** 2 <= r ** 2)
    t_cap = np.where(cap_ok, tc, np.inf)
    t = np.minimum(t_side, t_cap)
    use_cap = t_cap < t_side
    hx = ox + t_side * d[:, 0]
    hy = oy + t_side * d[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        nside = np.stack([hx / r, hy / r, np.zeros_like(hx)], axis=1)
    ncap = np.stack([np.zeros_like(hx), np.zeros_like(hx), np.sign(cap_z)], axis=1)
    nrm = np.where(use_cap[:, None], ncap, nside)
    nrm = np.nan_to_num(nrm)
    return t, nrm


def _sphere(origin: np.ndarray, d: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray):
    del yaw
    r = half[:, 0]
    o = origin[None] - center
    b = (o * d).sum(axis=1)
    cc = (o * o).sum(axis=1) - r ** 2
    disc = b * b - cc
    t = -b - np.sqrt(np.maximum(disc, 0))
    ok = (disc >= 0) & (t > _EPS)
    t = np.where(ok, t, np.inf)
    with np.errstate(invalid="ignore"):
        nrm = (o + np.where(ok, t, 0)[:, None] * d) / r[:, None]
    return t, nrm
