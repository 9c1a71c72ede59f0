"""Colour tables: occupancy classes (plus the occupied-unknown value 255), map classes, trajectories.

All colours are RGB uint8. The occupancy colours are :data:`datatools.classes.OCC_COLORS` (the
SurroundOcc / Occ3D palette); this module only adds what that table lacks: a colour for 255
(occupied, class unknown) and the background used for empty space.
"""

from __future__ import annotations

import numpy as np

from datatools.classes import (
    DETECTION_CLASSES,
    MAP_CLASSES,
    OCC_CLASSES,
    OCC_COLORS,
    OCC_EMPTY,
    OCC_NUM_CLASSES,
)
from datatools.supervision import OCC_UNKNOWN

__all__ = [
    "UNKNOWN_COLOR", "EMPTY_COLOR", "BACKGROUND", "FOREGROUND", "MAP_COLORS", "HISTORY_COLOR",
    "FUTURE_COLOR", "PLAN_COLOR", "EGO_COLOR", "COMMAND_NAMES", "occupancy_lut", "occupancy_rgb",
    "occupancy_legend_entries", "map_legend_entries", "class_name", "overlay_colors", "detection_to_occ",
]

UNKNOWN_COLOR = (96, 96, 96)
"""Occupied voxel of unknown class (value 255, samples without lidarseg). A darker grey than
``other_flat`` (139, 137, 137) so the two stay apart."""

EMPTY_COLOR = (44, 44, 52)
"""Background for empty (17) and outside-the-grid space: a dark slate, so that every class colour
(including the near-white ``manmade``, and ``noise``, which is black) and the white box outlines
stand out."""

BACKGROUND = (16, 16, 20)
"""Canvas outside the plot area (margins, legend)."""

FOREGROUND = (230, 230, 230)
"""Text, ticks and axes."""

MAP_COLORS: dict[str, tuple[int, int, int]] = {
    "divider": (255, 165, 0),
    "ped_crossing": (0, 191, 255),
    "boundary": (220, 20, 60),
}
"""Polyline colour per map class (:data:`datatools.classes.MAP_CLASSES`)."""

HISTORY_COLOR = (170, 170, 255)
FUTURE_COLOR = (60, 255, 120)
PLAN_COLOR = (255, 80, 200)
EGO_COLOR = (255, 255, 255)

COMMAND_NAMES: tuple[str, ...] = ("turn right", "turn left", "go straight")
"""Driving command by value (VAD order: 0 right, 1 left, 2 straight)."""


def occupancy_lut() -> np.ndarray:
    """``(256, 3)`` uint8 RGB lookup table for a semantics grid value.

    Ids 0..16 take :data:`OCC_COLORS`, 17 (empty) and values no class uses take
    :data:`EMPTY_COLOR`, 255 takes :data:`UNKNOWN_COLOR`.
    """
    lut = np.tile(np.asarray(EMPTY_COLOR, np.uint8), (256, 1))
    lut[:OCC_NUM_CLASSES] = OCC_COLORS
    lut[OCC_EMPTY] = EMPTY_COLOR
    lut[OCC_UNKNOWN] = UNKNOWN_COLOR
    return lut


_LUT = occupancy_lut()


def occupancy_rgb(values: np.ndarray) -> np.ndarray:
    """Colour of semantics values: ``(...)`` uint8 ids -> ``(..., 3)`` uint8 RGB."""
    return _LUT[np.asarray(values, dtype=np.uint8)]


def class_name(value: int) -> str:
    """Name of a semantics value: an occupancy class, ``unknown`` for 255, ``id <v>`` otherwise."""
    if value == OCC_UNKNOWN:
        return "occupied, class unknown"
    if 0 <= value < OCC_NUM_CLASSES:
        return OCC_CLASSES[value]
    return f"id {value}"


def occupancy_legend_entries(counts: dict[int, int] | None = None) -> list[tuple[str, tuple[int, int, int]]]:
    """Legend rows for the occupancy classes 0..16 and 255 (empty is the background, not listed).

    Args:
        counts: optional voxel count per value; when given, each row says ``id name (count)``.
    Returns:
        ``[(text, rgb), ...]`` in id order.
    """
    rows = []
    for value in [*range(OCC_EMPTY), OCC_UNKNOWN]:
        text = f"{value:>3} {class_name(value)}"
        if counts is not None:
            text += f"  {counts.get(value, 0)}"
        rows.append((text, tuple(int(c) for c in _LUT[value])))
    return rows


def map_legend_entries() -> list[tuple[str, tuple[int, int, int]]]:
    """Legend rows for the map polyline classes."""
    return [(f"map: {name}", MAP_COLORS[name]) for name in MAP_CLASSES]


def overlay_colors() -> np.ndarray:
    """``(K, 3)`` uint8: every flat colour the pictures draw with (classes, map, trajectories, text,
    backgrounds). Palette PNGs keep these exactly, so a class colour survives quantisation."""
    cols = [*occupancy_lut()[[*range(OCC_EMPTY), OCC_UNKNOWN]], EMPTY_COLOR, BACKGROUND, FOREGROUND,
            *MAP_COLORS.values(), HISTORY_COLOR, FUTURE_COLOR, PLAN_COLOR, EGO_COLOR, (0, 0, 0)]
    return np.unique(np.asarray(cols, np.uint8).reshape(-1, 3), axis=0)


_DET_TO_OCC = np.array([OCC_CLASSES.index(name) for name in DETECTION_CLASSES], np.int64)


def detection_to_occ(det_labels: np.ndarray) -> np.ndarray:
    """Detection labels (index into :data:`DETECTION_CLASSES`, -1 none) -> occupancy ids ``(N,)`` int64,
    so predicted boxes take the colour of the same class in the occupancy table (0 for -1)."""
    d = np.asarray(det_labels, np.int64)
    return np.where(d >= 0, _DET_TO_OCC[np.clip(d, 0, len(_DET_TO_OCC) - 1)], 0)
