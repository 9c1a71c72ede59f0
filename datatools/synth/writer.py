"""The nuScenes tables of a synthetic dataroot: records built in memory, written as JSON at the end.

Record layouts follow the nuScenes schema (v1.0) field for field, so the official devkit loads the
result unchanged. Tokens come from :func:`~datatools.synth.tokens.make_token`, so they are the same
for the same seed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from datatools.classes import NUSCENES_LIDARSEG_NAMES
from datatools.geometry import matrix_to_quaternion
from datatools.synth.tokens import make_token

__all__ = ["NuScenesTables", "TABLE_NAMES", "ATTRIBUTES", "VISIBILITY_LEVELS", "pose_record"]

TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
               "log", "scene", "sample", "sample_data", "sample_annotation", "map")
"""The 13 tables every dataroot has (lidarseg is a 14th, written when any scene has lidarseg)."""

ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
"""The eight nuScenes attributes."""

VISIBILITY_LEVELS = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
"""nuScenes visibility tokens and levels: the fraction of the object visible in the six images."""


def pose_record(transform: np.ndarray) -> tuple[list[float], list[float]]:
    """``(4, 4)`` -> nuScenes ``(translation, rotation)`` lists (quaternion w first)."""
    return [float(v) for v in transform[:3, 3]], [float(v) for v in matrix_to_quaternion(transform[:3, :3])]


class NuScenesTables:
    """All records of one dataroot, in insertion order."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}
        self.lidarseg: list[dict] = []
        for i, name in enumerate(NUSCENES_LIDARSEG_NAMES):
            self.tables["category"].append({"token": self.category_token(name), "name": name,
                                            "description": f"nuScenes lidarseg class {name}", "index": i})
        for name in ATTRIBUTES:
            self.tables["attribute"].append({"token": self.attribute_token(name), "name": name,
                                             "description": f"nuScenes attribute {name}"})
        for token, level in VISIBILITY_LEVELS:
            lo, hi = level[1:].split("-")
            self.tables["visibility"].append({"token": token, "level": level,
                                              "description": f"visibility of whole object is between {lo} and {hi}%"})

    def token(self, name: str) -> str:
        return make_token(self.seed, name)

    def category_token(self, name: str) -> str:
        return self.token(f"category/{name}")

    def attribute_token(self, name: str) -> str:
        return self.token(f"attribute/{name}")

    def add(self, table: str, record: dict) -> dict:
        self.tables[table].append(record)
        return record

    def write(self, version_dir: Path) -> None:
        """Write every table (and ``lidarseg.json`` when there are lidarseg records) into ``version_dir``."""
        version_dir.mkdir(parents=True, exist_ok=True)
        for name, records in self.tables.items():
            (version_dir / f"{name}.json").write_text(json.dumps(records, indent=1))
        if self.lidarseg:
            (version_dir / "lidarseg.json").write_text(json.dumps(self.lidarseg, indent=1))
