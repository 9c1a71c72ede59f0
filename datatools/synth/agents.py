"""Annotated objects: vehicles, pedestrians, cyclists, traffic cones and barriers.

Every agent moves on a straight line at constant velocity and constant heading (zero velocity for
parked cars, standing pedestrians, cones and barriers). That choice is deliberate: the devkit's
``get_boxes`` interpolates keyframe annotations linearly for the 20 Hz sweeps, so with linear motion
its interpolated boxes are *exactly* the analytic boxes, and box-derived labels can be checked to
the millimetre.

An agent's body is a few primitives strictly inside its annotation box (at least 5 cm from every
face), and the box floats 5 cm above the surface it stands on, so no ground point is ever inside a
box and every point of the body is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.synth.materials import lidarseg_index
from datatools.synth.primitives import KIND_BOX, KIND_CYLINDER, KIND_SPHERE, Primitives, make_primitives

__all__ = ["Agent", "AGENT_KINDS", "make_body", "random_size"]

AGENT_KINDS: dict[str, str] = {
    "car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
    "pedestrian": "human.pedestrian.adult", "cyclist": "vehicle.bicycle",
    "cone": "movable_object.trafficcone", "barrier": "movable_object.barrier",
}
"""Agent kind -> nuScenes category name (also its lidarseg class: a cyclist's rider is labelled with
the bicycle, as its box holds both)."""

_CAR_COLORS = ((200, 30, 30), (30, 60, 160), (220, 220, 220), (30, 30, 30), (120, 120, 130), (200, 160, 40),
               (40, 120, 60), (150, 150, 160))
_CLOTHES = ((60, 60, 120), (140, 40, 40), (40, 40, 40), (200, 180, 140), (80, 120, 80))


@dataclass(frozen=True)
class Agent:
    """One annotated object of a scene.

    Attributes:
        name: stable name within the scene (``car-003``), the seed of its instance token.
        kind: key of :data:`AGENT_KINDS`.
        category: nuScenes category name.
        attribute: nuScenes attribute name, or ``""`` (cones and barriers have none).
        size: ``(l, w, h)`` metres.
        position: ``(3,)`` global box centre at ``t = 0`` (the scene's first keyframe), metres.
        velocity: ``(3,)`` global velocity, m/s (z = 0).
        yaw: heading in the global frame, radians.
        body: primitives in the box frame (origin at the box centre, x forward).
        instance_token: the nuScenes instance token.
    """

    name: str
    kind: str
    category: str
    attribute: str
    size: tuple[float, float, float]
    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    body: Primitives
    instance_token: str

    @property
    def moving(self) -> bool:
        return bool(np.linalg.norm(self.velocity) > 1e-9)

    def center_at(self, t: np.ndarray) -> np.ndarray:
        """``(N, 3)`` global box centre at times ``t`` ``(N,)`` seconds after the first keyframe."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        return self.position[None] + t[:, None] * self.velocity[None]

    def primitives_at(self, t: float, owner: int) -> Primitives:
        """The body placed at time ``t`` (seconds), global frame, tagged with ``owner``."""
        return self.body.placed(self.center_at(np.array([t]))[0], self.yaw, owner)


def random_size(kind: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """A plausible ``(l, w, h)`` for an agent kind, metres (nuScenes-like means)."""
    if kind == "car":
        return (rng.uniform(4.1, 4.9), rng.uniform(1.75, 2.0), rng.uniform(1.45, 1.75))
    if kind == "truck":
        return (rng.uniform(6.5, 8.5), rng.uniform(2.3, 2.6), rng.uniform(2.9, 3.5))
    if kind == "bus":
        return (rng.uniform(10.5, 12.0), rng.uniform(2.8, 3.0), rng.uniform(3.1, 3.4))
    if kind == "pedestrian":
        return (rng.uniform(0.6, 0.8), rng.uniform(0.6, 0.8), rng.uniform(1.6, 1.9))
    if kind == "cyclist":
        return (rng.uniform(1.7, 1.9), rng.uniform(0.6, 0.75), rng.uniform(1.65, 1.8))
    if kind == "cone":
        return (0.4, 0.4, rng.uniform(0.7, 1.0))
    if kind == "barrier":
        return (rng.uniform(2.0, 2.5), rng.uniform(0.5, 0.6), 1.0)
    raise ValueError(f"unknown agent kind {kind!r}")


def make_body(kind: str, size: tuple[float, float, float], rng: np.random.Generator) -> Primitives:
    """Primitives of an agent's body in its box frame; every one lies >= 5 cm inside the box."""
    length, w, h = size
    b = -h / 2  # box bottom
    label = lidarseg_index(AGENT_KINDS[kind])
    rows: list[tuple] = []  # (kind, centre, half, colour, reflectivity)

    def box(x0, x1, y0, y1, z0, z1, color, refl):
        rows.append((KIND_BOX, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2),
                     ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2), color, refl))

    def cyl(x, y, z0, z1, r, color, refl):
        rows.append((KIND_CYLINDER, (x, y, (z0 + z1) / 2), (r, r, (z1 - z0) / 2), color, refl))

    def sph(x, y, z, r, color, refl):
        rows.append((KIND_SPHERE, (x, y, z), (r, r, r), color, refl))

    m = 0.05
    if kind == "car":
        paint = _CAR_COLORS[int(rng.integers(len(_CAR_COLORS)))]
        box(-length / 2 + m, length / 2 - m, -w / 2 + m, w / 2 - m, b + 0.22, b + 0.6 * h, paint, 0.35)
        box(-0.3 * length, 0.22 * length, -w / 2 + 0.15, w / 2 - 0.15, b + 0.6 * h, b + h - m, (60, 70, 80), 0.15)
    elif kind == "truck":
        paint = _CAR_COLORS[int(rng.integers(len(_CAR_COLORS)))]
        box(-length / 2 + m, length / 2 - m, -w / 2 + 0.2, w / 2 - 0.2, b + 0.4, b + 0.95, (50, 50, 50), 0.2)
        box(length / 2 - 2.1, length / 2 - m, -w / 2 + m, w / 2 - m, b + 0.95, b + 0.78 * h, paint, 0.35)
        box(-length / 2 + m, length / 2 - 2.3, -w / 2 + m, w / 2 - m, b + 0.95, b + h - m, (215, 215, 210), 0.4)
    elif kind == "bus":
        box(-length / 2 + m, length / 2 - m, -w / 2 + m, w / 2 - m, b + 0.3, b + h - m, (210, 60, 40), 0.35)
    elif kind == "pedestrian":
        cloth = _CLOTHES[int(rng.integers(len(_CLOTHES)))]
        r = min(length, w) / 2 - 0.1
        cyl(0.0, 0.0, b + 0.02, b + h - 0.27, r, cloth, 0.25)
        sph(0.0, 0.0, b + h - 0.17, 0.12, (200, 160, 130), 0.25)
    elif kind == "cyclist":
        cloth = _CLOTHES[int(rng.integers(len(_CLOTHES)))]
        box(-length / 2 + m, length / 2 - m, -0.08, 0.08, b + 0.05, b + 0.95, (40, 40, 40), 0.3)
        cyl(-0.1, 0.0, b + 0.8, b + h - 0.28, min(0.2, w / 2 - 0.1), cloth, 0.25)
        sph(-0.05, 0.0, b + h - 0.17, 0.11, (200, 160, 130), 0.25)
    elif kind == "cone":
        cyl(0.0, 0.0, b + 0.02, b + h - m, 0.14, (250, 110, 20), 0.9)
    elif kind == "barrier":
        box(-length / 2 + m, length / 2 - m, -w / 2 + m, w / 2 - m, b + 0.02, b + h - m, (230, 60, 50), 0.7)
    else:
        raise ValueError(f"unknown agent kind {kind!r}")
    n = len(rows)
    return make_primitives([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], [0.0] * n,
                           [label] * n, [r[3] for r in rows], [r[4] for r in rows])
