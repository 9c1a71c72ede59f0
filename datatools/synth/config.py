"""Configuration of the synthetic nuScenes-format world generator."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from datatools.grid import DEFAULT_GRID, GridSpec

__all__ = ["SynthConfig", "LidarSpec", "NUSCENES_SIZED"]


@dataclass(frozen=True)
class LidarSpec:
    """A spinning LiDAR like nuScenes' Velodyne HDL-32E.

    Attributes:
        beams: number of lasers (rows); ring 0 is the lowest.
        elevation_min, elevation_max: elevation of the lowest and highest beam, degrees (evenly spaced).
        azimuth_steps: firings per revolution (columns).
        max_range: metres; farther surfaces return nothing.
        range_noise: standard deviation of the range noise, metres (clipped at 3 sigma).
    """

    beams: int = 32
    elevation_min: float = -30.67
    elevation_max: float = 10.67
    azimuth_steps: int = 1084
    max_range: float = 80.0
    range_noise: float = 0.01

    def __post_init__(self) -> None:
        if self.beams < 2 or self.azimuth_steps < 8:
            raise ValueError(f"LiDAR needs >= 2 beams and >= 8 azimuth steps, got {self.beams}, {self.azimuth_steps}")
        if not self.elevation_min < self.elevation_max:
            raise ValueError("LiDAR elevation_min must be below elevation_max")
        if self.max_range <= 1.0 or self.range_noise < 0:
            raise ValueError("LiDAR max_range must exceed 1 m and range_noise must be >= 0")


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        scenes: number of scenes.
        samples: keyframes (2 Hz samples) per scene.
        sweeps_per_keyframe: LiDAR sweeps between consecutive keyframes (nuScenes: 9, i.e. 20 Hz).
        trailing_sweeps: sweeps after the scene's last keyframe (nuScenes records some; at most
            ``sweeps_per_keyframe``); their ``sample_token`` is the last sample's.
        seed: everything (world, agents, noise, tokens) is a deterministic function of it.
        image_size: camera ``(width, height)`` pixels; intrinsics are scaled from 1600 x 900 ones.
        cameras: render the six camera images (off only for LiDAR-only experiments).
        lidar: the LiDAR model.
        no_lidarseg_scenes: indices of scenes written without lidarseg.
        turn_scenes: indices of scenes whose ego turns at an intersection; None: every odd index.
        agent_density: scale on the number of agents spawned along each route.
        version: the table folder name.
        location: map location; the devkit's map API only accepts its four real names.
        val_scenes: the last this-many scenes form the ``val`` split (the rest ``train``); None: one
            scene when there are several, none when there is one.
        truth: write the analytic ground truth beside the dataroot.
        truth_grid: the grid of the truth occupancy (in each keyframe's ego frame).
        jpeg_quality: 1..100.
        grade_deg: a hilly world: the whole town is tilted so that its roads along both town axes
            rise at this grade (degrees; 0 is level), with a cross slope of the same angle. Recorded as nuScenes records it: ego poses
            with the true pitch and roll and translation z = 0, boxes consistent with those poses.
    """

    scenes: int = 2
    samples: int = 6
    sweeps_per_keyframe: int = 9
    trailing_sweeps: int = 0
    seed: int = 0
    image_size: tuple[int, int] = (400, 225)
    cameras: bool = True
    lidar: LidarSpec = field(default_factory=LidarSpec)
    no_lidarseg_scenes: tuple[int, ...] = ()
    turn_scenes: Optional[tuple[int, ...]] = None
    agent_density: float = 1.0
    version: str = "v1.0-synth"
    location: str = "singapore-onenorth"
    val_scenes: Optional[int] = None
    truth: bool = True
    truth_grid: GridSpec = DEFAULT_GRID
    jpeg_quality: int = 90
    grade_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError(f"scenes must be >= 1, got {self.scenes}")
        if self.samples < 2:
            raise ValueError(f"samples (keyframes per scene) must be >= 2, got {self.samples}")
        if self.sweeps_per_keyframe < 0:
            raise ValueError(f"sweeps_per_keyframe must be >= 0, got {self.sweeps_per_keyframe}")
        if not 0 <= self.trailing_sweeps <= self.sweeps_per_keyframe:
            raise ValueError(f"trailing_sweeps must be in 0..sweeps_per_keyframe, got {self.trailing_sweeps}")
        w, h = self.image_size
        if w < 16 or h < 16:
            raise ValueError(f"image_size must be at least 16 x 16, got {w} x {h}")
        for i in (*self.no_lidarseg_scenes, *(self.turn_scenes or ())):
            if not 0 <= i < self.scenes:
                raise ValueError(f"scene index {i} out of range 0..{self.scenes - 1}")
        if self.agent_density < 0:
            raise ValueError("agent_density must be >= 0")
        if self.val_scenes is not None and not 0 <= self.val_scenes < max(self.scenes, 1):
            raise ValueError(f"val_scenes must be in 0..{self.scenes - 1}, got {self.val_scenes}")
        if not -15.0 <= self.grade_deg <= 15.0:
            raise ValueError(f"grade_deg must be within +-15 degrees, got {self.grade_deg}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")
        if self.location not in ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown",
                                 "boston-seaport"):
            raise ValueError(f"location {self.location!r} is not one the devkit's map API accepts")

    @property
    def num_val_scenes(self) -> int:
        if self.val_scenes is not None:
            return self.val_scenes
        return 1 if self.scenes > 1 else 0

    @property
    def scans_per_scene(self) -> int:
        """LiDAR scans per scene: keyframes plus the sweeps between them."""
        return self.samples + (self.samples - 1) * self.sweeps_per_keyframe + self.trailing_sweeps

    def is_turn_scene(self, index: int) -> bool:
        return index in self.turn_scenes if self.turn_scenes is not None else index % 2 == 1

    def scene_has_lidarseg(self, index: int) -> bool:
        return index not in self.no_lidarseg_scenes


NUSCENES_SIZED = SynthConfig(scenes=1, samples=40, sweeps_per_keyframe=9, turn_scenes=(0,), val_scenes=0,
                             lidar=LidarSpec(azimuth_steps=1900), agent_density=1.5)
"""The benchmark preset: one nuScenes-sized scene (40 keyframes, 9 sweeps between them, about 35k
points a sweep: the ray grid is denser in azimuth than an HDL-32E's 1084 steps because rays into
the sky return nothing) with a turn."""
