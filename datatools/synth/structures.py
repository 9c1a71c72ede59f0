"""Static structure of the town: kerbed sidewalks, lawns, plazas, buildings, hedges, trees, street lights.

Built once per world from a :class:`~datatools.synth.town.TownLayout` and a seeded generator, in the
global frame. None of it is annotated with boxes (nuScenes annotates no static structure); all of it
carries lidarseg labels (``flat.*``, ``static.manmade``, ``static.vegetation``).
"""

from __future__ import annotations

import numpy as np

from datatools.synth import materials as mat
from datatools.synth.primitives import KIND_BOX, KIND_CYLINDER, KIND_SPHERE, Primitives, make_primitives
from datatools.synth.town import TownLayout

__all__ = ["build_structures"]

_BUILDING_TINTS = ((186, 172, 160), (160, 164, 176), (204, 196, 178), (150, 128, 116), (196, 188, 200),
                   (140, 150, 150))


class _Collector:
    """Accumulates primitives given in the town frame; converts them to global at the end."""

    def __init__(self, town: TownLayout) -> None:
        self.town = town
        self.rows: list[tuple] = []

    def box(self, x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, m: mat.Material,
            color: tuple[int, int, int] | None = None) -> None:
        self.rows.append((KIND_BOX, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2),
                          ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2), m, color))

    def cylinder(self, x: float, y: float, z0: float, z1: float, r: float, m: mat.Material) -> None:
        self.rows.append((KIND_CYLINDER, (x, y, (z0 + z1) / 2), (r, r, (z1 - z0) / 2), m, None))

    def sphere(self, x: float, y: float, z: float, r: float, m: mat.Material) -> None:
        self.rows.append((KIND_SPHERE, (x, y, z), (r, r, r), m, None))

    def build(self) -> Primitives:
        if not self.rows:
            return Primitives.empty()
        kind = [r[0] for r in self.rows]
        center = np.array([r[1] for r in self.rows], np.float64)
        center[:, :2] = self.town.to_global(center[:, :2])
        half = [r[2] for r in self.rows]
        yaw = [self.town.yaw if r[0] == KIND_BOX else 0.0 for r in self.rows]
        label = [r[3].label for r in self.rows]
        color = [r[4] if r[4] is not None else r[3].color for r in self.rows]
        refl = [r[3].reflectivity for r in self.rows]
        return make_primitives(kind, center, half, yaw, label, color, refl)


def build_structures(town: TownLayout, rng: np.random.Generator) -> Primitives:
    """All static structure of the town, global frame.

    Args:
        town: the road layout.
        rng: seeded generator (the only source of randomness, so the world is deterministic per seed).
    Returns:
        :class:`Primitives` with ``owner == -1``.
    """
    col = _Collector(town)
    sw = town.sidewalk_width
    zr, zs = town.road_z, town.sidewalk_z
    zl = town.road_z + town.lawn_height
    for x0, x1, y0, y1, (rw, re, rs, rn) in town.blocks():
        # Sidewalk strips along the road-facing sides (the corner squares are covered twice: harmless).
        if rw:
            col.box(x0, x0 + sw, y0, y1, zr, zs, mat.SIDEWALK)
        if re:
            col.box(x1 - sw, x1, y0, y1, zr, zs, mat.SIDEWALK)
        if rs:
            col.box(x0, x1, y0, y0 + sw, zr, zs, mat.SIDEWALK)
        if rn:
            col.box(x0, x1, y1 - sw, y1, zr, zs, mat.SIDEWALK)
        lx0, lx1 = x0 + (sw if rw else 0), x1 - (sw if re else 0)
        ly0, ly1 = y0 + (sw if rs else 0), y1 - (sw if rn else 0)
        col.box(lx0, lx1, ly0, ly1, zr, zl, mat.LAWN)
        _street_furniture(col, town, rng, (x0, x1, y0, y1), (rw, re, rs, rn))
        _buildings(col, rng, (lx0, lx1, ly0, ly1), zl)
        _block_interior(col, rng, (lx0, lx1, ly0, ly1), zl)
    return col.build()


def _street_furniture(col: _Collector, town: TownLayout, rng: np.random.Generator,
                      rect: tuple[float, float, float, float], sides: tuple[bool, bool, bool, bool]) -> None:
    """Trees near the lawn edge of the sidewalk and street lights at the kerb, along road-facing sides."""
    x0, x1, y0, y1 = rect
    zs = town.sidewalk_z
    sw = town.sidewalk_width
    # (start, end, fixed coordinate of the kerb, inward direction, along-x?)
    runs = []
    if sides[0]:
        runs.append((y0, y1, x0, +1.0, False))
    if sides[1]:
        runs.append((y0, y1, x1, -1.0, False))
    if sides[2]:
        runs.append((x0, x1, y0, +1.0, True))
    if sides[3]:
        runs.append((x0, x1, y1, -1.0, True))
    for a, b, kerb, inward, along_x in runs:
        trees = []
        s = a + sw + 4.0 + rng.uniform(0, 4)
        while s < b - sw - 4.0:
            trees.append(s)
            s += rng.uniform(11.0, 17.0)
        for s in trees:
            r = rng.uniform(1.4, 2.3)
            zc = zs + rng.uniform(3.1, 3.8) + r
            lat = kerb + inward * (sw - 0.45)
            x, y = (s, lat) if along_x else (lat, s)
            col.cylinder(x, y, zs, zc, rng.uniform(0.14, 0.22), mat.TRUNK)
            col.sphere(x, y, zc, r, mat.CROWN)
        s = a + sw + 8.0 + rng.uniform(0, 6)
        while s < b - sw - 4.0:
            if not trees or min(abs(s - t) for t in trees) > 3.0:
                lat = kerb + inward * 0.5
                x, y = (s, lat) if along_x else (lat, s)
                col.cylinder(x, y, zs, zs + 7.0, 0.12, mat.POLE)
                # The lamp arm reaches over the road, high above any vehicle.
                arm = 1.6
                ax0, ax1 = sorted((lat, lat - inward * arm))
                if along_x:
                    col.box(s - 0.1, s + 0.1, ax0, ax1, zs + 6.7, zs + 6.9, mat.POLE)
                else:
                    col.box(ax0, ax1, s - 0.1, s + 0.1, zs + 6.7, zs + 6.9, mat.POLE)
            s += rng.uniform(26.0, 34.0)


def _buildings(col: _Collector, rng: np.random.Generator, rect: tuple[float, float, float, float],
               zl: float) -> None:
    """Rows of buildings along the four sides of the lawn, set back from the sidewalk."""
    lx0, lx1, ly0, ly1 = rect
    max_depth = 16.0
    corner = max_depth + 5.0 + 2.0  # side rows keep clear of the corner zones used by the end rows
    rows = [
        (lx0, lx1, ly0, +1.0, True), (lx0, lx1, ly1, -1.0, True),
        (ly0 + corner, ly1 - corner, lx0, +1.0, False), (ly0 + corner, ly1 - corner, lx1, -1.0, False),
    ]
    for a, b, edge, inward, along_x in rows:
        s = a + rng.uniform(1.0, 6.0)
        while True:
            width = rng.uniform(9.0, 24.0)
            if s + width > b - 1.0:
                break
            if rng.uniform() < 0.85:
                setback = rng.uniform(2.0, 5.0)
                depth = rng.uniform(8.0, max_depth)
                height = float(rng.choice([rng.uniform(4.0, 9.0), rng.uniform(9.0, 26.0)]))
                tint = _BUILDING_TINTS[int(rng.integers(len(_BUILDING_TINTS)))]
                n0, n1 = sorted((edge + inward * setback, edge + inward * (setback + depth)))
                if along_x:
                    col.box(s, s + width, n0, n1, zl, zl + height, mat.BUILDING, tint)
                else:
                    col.box(n0, n1, s, s + width, zl, zl + height, mat.BUILDING, tint)
            s += width + rng.uniform(3.0, 10.0)


def _block_interior(col: _Collector, rng: np.random.Generator, rect: tuple[float, float, float, float],
                    zl: float) -> None:
    """A plaza (flat.other) or a hedge and a clump of trees in the middle of the block."""
    lx0, lx1, ly0, ly1 = rect
    cx, cy = (lx0 + lx1) / 2, (ly0 + ly1) / 2
    room = min(lx1 - lx0, ly1 - ly0) / 2 - 25.0
    if room < 3.0:
        return
    if rng.uniform() < 0.5:
        h = min(room, rng.uniform(5.0, 10.0))
        col.box(cx - h, cx + h, cy - h, cy + h, zl, zl + 0.02, mat.PLAZA)
    else:
        length = min(room, rng.uniform(4.0, 9.0))
        col.box(cx - length, cx + length, cy - 0.4, cy + 0.4, zl, zl + rng.uniform(0.9, 1.5), mat.HEDGE)
    for _ in range(int(rng.integers(2, 6))):
        x = cx + rng.uniform(-room, room)
        y = cy + rng.uniform(-room, room)
        if abs(y - cy) < 3.0:
            continue
        r = rng.uniform(1.5, 2.8)
        zc = zl + rng.uniform(2.5, 4.0) + r
        col.cylinder(x, y, zl, zc, rng.uniform(0.15, 0.28), mat.TRUNK)
        col.sphere(x, y, zc, r, mat.CROWN)
