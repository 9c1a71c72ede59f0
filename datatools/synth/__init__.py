"""The synthetic nuScenes-format world generator (the embedded default dataset of demo and tests).

``generate(config, out)`` writes a small but format-exact nuScenes dataroot rendered from an
analytic 3D town (ray-cast LiDAR with lidarseg, six rendered cameras, box annotations, map
expansion) plus the analytic ground truth beside it; ``build_world(config)`` gives the world itself,
whose queries (:meth:`World.classify`, :meth:`World.surface_distance`) tests measure against.
"""

from datatools.synth.config import NUSCENES_SIZED, LidarSpec, SynthConfig
from datatools.synth.generate import generate
from datatools.synth.summary import SynthSummary
from datatools.synth.world import Classification, SceneWorld, World, build_world

__all__ = ["SynthConfig", "LidarSpec", "NUSCENES_SIZED", "SynthSummary", "generate", "build_world", "World",
           "SceneWorld", "Classification"]
