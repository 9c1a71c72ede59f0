"""What a generator run produced, for logs and the demo."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["SynthSummary"]


@dataclass(frozen=True)
class SynthSummary:
    """Counts of one generated dataroot.

    Attributes:
        dataroot: the folder written.
        version: its table folder name.
        scenes, keyframes, sweeps: scene count, keyframe scans, non-key LiDAR sweeps.
        points: LiDAR points over all scans.
        boxes: sample annotations.
        instances: annotated objects.
        images: camera JPEGs.
        lidarseg: keyframes with lidarseg.
        bytes: total size of everything written (dataroot and truth).
        seconds: wall time of the run.
    """

    dataroot: Path
    version: str
    scenes: int
    keyframes: int
    sweeps: int
    points: int
    boxes: int
    instances: int
    images: int
    lidarseg: int
    bytes: int
    seconds: float

    def __str__(self) -> str:
        return (f"synthetic nuScenes dataroot {self.dataroot} ({self.version}): {self.scenes} scenes, "
                f"{self.keyframes} keyframes, {self.sweeps} sweeps, {self.points:,} LiDAR points, "
                f"{self.boxes} boxes of {self.instances} instances, {self.images} images, "
                f"{self.lidarseg} lidarseg files, {self.bytes / 1e6:.1f} MB in {self.seconds:.1f} s")
