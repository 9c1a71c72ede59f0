"""Evaluation metrics of the paper, as pure functions and small accumulators over numpy arrays.

- :mod:`model.eval.metrics.planning`: planning L2 and collision rate (``prefix_mean`` and ``at_time``).
- :mod:`model.eval.metrics.occupancy`: semantic occupancy mIoU (classes 1-16) and geometry IoU.
- :mod:`model.eval.metrics.forecasting`: 4D occupancy forecasting mIoU / IoU at 1 s, 2 s, 3 s.
- :mod:`model.eval.metrics.detection`: 3D detection mAP / NDS through the nuScenes devkit.
- :mod:`model.eval.metrics.map_ap`: vector-map AP at Chamfer thresholds (MapTR's protocol).
- :mod:`model.eval.metrics.lifter_depth`: the lifter's per-cell depth and class against LiDAR.
- :mod:`model.eval.metrics.baselines`: input-free baselines fitted on the training labels (per-voxel
  prior, Copy & Paste, per-command mean plan, constant velocity).
"""
