"""Class tables: occupancy (SurroundOcc ids), nuScenes lidarseg -> occupancy, category -> occupancy,
detection classes and map classes. One table each; everything else imports from here.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "OCC_CLASSES", "OCC_NOISE", "OCC_EMPTY", "OCC_NUM_CLASSES", "SEMANTIC_CLASSES", "OCC_DYNAMIC", "OCC_COLORS",
    "LIDARSEG_TO_OCC", "lidarseg_to_occ", "category_to_occ", "DETECTION_CLASSES",
    "category_to_detection", "MAP_CLASSES", "NUSCENES_LIDARSEG_NAMES",
]

OCC_CLASSES: tuple[str, ...] = (
    "noise", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
    "manmade", "vegetation", "empty",
)
"""Occupancy class names indexed by SurroundOcc id: 0 noise/ignore ... 16 vegetation, 17 empty."""

OCC_NOISE = 0
OCC_EMPTY = 17
OCC_NUM_CLASSES = 18
SEMANTIC_CLASSES: tuple[int, ...] = tuple(range(1, OCC_EMPTY))
"""The 16 semantic class ids, 1 barrier ... 16 vegetation: the classes per-class IoU and mIoU score
(0 noise and 17 empty are not classes)."""
OCC_DYNAMIC: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 9, 10)
"""Classes of things that move (bicycle, bus, car, construction vehicle, motorcycle, pedestrian,
trailer, truck): the Gaussians the future-scene flow applies to."""

OCC_COLORS = np.array([
    [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255],
    [200, 180, 0], [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255],
    [139, 137, 137], [75, 0, 75], [150, 240, 80], [230, 230, 250], [0, 175, 0], [255, 255, 255],
], dtype=np.uint8)
"""RGB colour per occupancy id (the palette SurroundOcc and Occ3D visualisations use)."""

# The 32 nuScenes lidarseg class names, indexed by lidarseg index (devkit colormap order).
NUSCENES_LIDARSEG_NAMES: tuple[str, ...] = (
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller", "human.pedestrian.wheelchair",
    "movable_object.barrier", "movable_object.debris", "movable_object.pushable_pullable",
    "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy",
    "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
    "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
)

LIDARSEG_TO_OCC = np.zeros(32, dtype=np.uint8)
"""``(32,)`` uint8 lookup: nuScenes lidarseg index -> occupancy id (SurroundOcc's table)."""
for _src, _dst in {9: 1, 14: 2, 15: 3, 16: 3, 17: 4, 18: 5, 21: 6, 2: 7, 3: 7, 4: 7, 6: 7, 12: 8,
                   22: 9, 23: 10, 24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 30: 16}.items():
    LIDARSEG_TO_OCC[_src] = _dst


def lidarseg_to_occ(labels: np.ndarray) -> np.ndarray:
    """nuScenes lidarseg indices ``(N,)`` (any int dtype, 0..31) -> occupancy ids ``(N,)`` uint8."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() > 31):
        raise ValueError(f"lidarseg index out of range 0..31: {labels.min()}..{labels.max()}")
    return LIDARSEG_TO_OCC[labels.astype(np.int64)]


_NAME_TO_LIDARSEG = {name: i for i, name in enumerate(NUSCENES_LIDARSEG_NAMES)}


def category_to_occ(category_name: str) -> int:
    """nuScenes category name (e.g. ``vehicle.car``) -> occupancy id, by the same table as lidarseg.

    Unknown names map to 0 (noise/ignore): callers report them as a problem.
    """
    idx = _NAME_TO_LIDARSEG.get(category_name)
    return int(LIDARSEG_TO_OCC[idx]) if idx is not None else OCC_NOISE


DETECTION_CLASSES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
    "pedestrian", "traffic_cone",
)
"""The 10 nuScenes detection classes, in the devkit's order; a box's detection label indexes this."""

_DETECTION_MAP = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
}


def category_to_detection(category_name: str) -> int:
    """nuScenes category name -> index into :data:`DETECTION_CLASSES`, or -1 (not a detection class)."""
    name = _DETECTION_MAP.get(category_name)
    return DETECTION_CLASSES.index(name) if name is not None else -1


MAP_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
"""Vector-map classes (MapTR / VAD): road + lane dividers, pedestrian crossings, road boundaries."""
