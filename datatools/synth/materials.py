"""Surface materials of the synthetic world: lidarseg class, camera albedo and LiDAR reflectivity.

The lidarseg indices are those of :data:`datatools.classes.NUSCENES_LIDARSEG_NAMES` (the devkit's
32-class table), looked up by name so the two can never disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

from datatools.classes import NUSCENES_LIDARSEG_NAMES

__all__ = ["Material", "lidarseg_index", "ROAD", "SIDEWALK", "LAWN", "PLAZA", "BUILDING", "POLE", "TRUNK",
           "CROWN", "HEDGE", "PAINT_REFLECTIVITY", "PAINT_COLOR", "SKY_TOP", "SKY_HORIZON"]


def lidarseg_index(name: str) -> int:
    """Lidarseg index of a nuScenes class name (e.g. ``vehicle.car`` -> 17)."""
    return NUSCENES_LIDARSEG_NAMES.index(name)


@dataclass(frozen=True)
class Material:
    """What a surface looks like to the sensors.

    Attributes:
        label: nuScenes lidarseg index.
        color: RGB albedo, 0..255.
        reflectivity: LiDAR intensity scale in ``[0, 1]`` (intensity = 255 * reflectivity * shading).
    """

    label: int
    color: tuple[int, int, int]
    reflectivity: float


ROAD = Material(lidarseg_index("flat.driveable_surface"), (78, 78, 82), 0.06)
SIDEWALK = Material(lidarseg_index("flat.sidewalk"), (170, 166, 158), 0.14)
LAWN = Material(lidarseg_index("flat.terrain"), (92, 128, 60), 0.10)
PLAZA = Material(lidarseg_index("flat.other"), (150, 120, 100), 0.12)
BUILDING = Material(lidarseg_index("static.manmade"), (180, 170, 160), 0.20)
POLE = Material(lidarseg_index("static.manmade"), (110, 112, 118), 0.30)
TRUNK = Material(lidarseg_index("static.vegetation"), (96, 70, 48), 0.15)
CROWN = Material(lidarseg_index("static.vegetation"), (54, 104, 46), 0.12)
HEDGE = Material(lidarseg_index("static.vegetation"), (44, 92, 40), 0.12)

PAINT_REFLECTIVITY = 0.55
"""Road paint is retro-reflective: much brighter in LiDAR intensity than asphalt."""
PAINT_COLOR = (232, 232, 226)
SKY_TOP = (92, 140, 210)
SKY_HORIZON = (196, 214, 232)
