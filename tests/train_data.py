"""Small synthetic shard sets for the trainer, loader and evaluation tests.

A real synthetic dataroot (``datatools.synth``), a label store written here straight from the
dataroot's boxes and poses (quick, and with exactly the supervision mixture a test asks for), and
real shards written by ``shards.build``. Labels are simple but consistent: occupancy is the ground
layer plus every box's voxels, futures and trajectories come from the annotations and ego poses.

The label store is the documented layout (``L/manifest.json`` + per-sample ``.npz`` files); the
grid is small (40 m x 40 m x 8 m at 1 m) so that a CPU trains on it in seconds.
"""

from __future__ import annotations

import contextlib
import io
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from datatools.boxes import points_in_boxes
from datatools.classes import OCC_EMPTY
from datatools.geometry import matrix_to_yaw
from datatools.grid import GridSpec
from datatools.supervision import SUPERVISION_FLAGS

GRID = GridSpec((-20.0, -20.0, -4.0), (20.0, 20.0, 4.0), (1.0, 1.0, 1.0))
"""Label grid of the test shards: (40, 40, 8), 1 m voxels."""
MODEL_GRID_OVERRIDES = {
    "model.label_grid.range_min": "-20,-20,-4", "model.label_grid.range_max": "20,20,4",
    "model.label_grid.voxel_size": "1,1,1",
    "model.grid.range_min": "-20,-20,-4", "model.grid.range_max": "20,20,4", "model.grid.voxel_size": "2,2,2",
}
"""``tiny`` model overrides that match :data:`GRID` (prediction on a 2 m grid)."""
MICRO_OVERRIDES = {
    "model.image_size": "64,112", "model.num_gaussians": "256", "model.splat.max_radius": "2",
    "model.embed_dim": "32", "model.fpn.channels": "32", "model.backbone.width": "16",
    "model.heads.num_agent_queries": "16", "model.heads.num_map_queries": "8",
    "model.label_grid.range_min": "-20,-20,-4", "model.label_grid.range_max": "20,20,4",
    "model.label_grid.voxel_size": "1,1,1",
    "model.grid.range_min": "-20,-20,-4", "model.grid.range_max": "20,20,4", "model.grid.voxel_size": "2,2,2",
    "model.heads.neck_voxel_size": "2", "model.encoder.self_voxel_size": "2",
}
"""A ``tiny`` model shrunk further (256 Gaussians, 32 channels, 2 m prediction voxels, 64 x 112 images)
so that a CPU step takes about a second: for tests of the loop, not of the model's quality. Order
matters (each override is validated in turn: ranges before voxel sizes)."""

ALL = ("occupancy", "occupancy_semantics", "mask_camera", "flow", "future_occupancy", "detection", "motion",
       "planning", "map")
OCC_ONLY = ("occupancy", "occupancy_semantics", "mask_camera")
BOXES_ONLY = ("detection", "motion")
TRAJ_ONLY = ("planning",)


def _occupancy(boxes: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Ground layer (driveable surface) plus each box's voxels, ego frame, ``GRID.shape`` uint8."""
    sem = np.full(GRID.shape, OCC_EMPTY, np.uint8)
    ground = GRID.points_to_index(np.array([[0.0, 0.0, -0.25]]))[0, 2]
    sem[:, :, ground] = 11
    centers = GRID.voxel_centers()
    for box, label in zip(boxes, labels):
        # Only the voxels inside the box's bounding sphere need the exact test.
        r = 0.5 * float(np.linalg.norm(box[3:6]))
        lo = np.clip(GRID.points_to_index((box[:3] - r)[None])[0], 0, np.array(GRID.shape) - 1)
        hi = np.clip(GRID.points_to_index((box[:3] + r)[None])[0] + 1, 0, np.array(GRID.shape))
        if np.any(hi <= lo):
            continue
        sub = centers[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        inside = points_in_boxes(sub.reshape(-1, 3), box[None, :3], box[None, 3:6], box[None, 6]) >= 0
        view = sem[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].reshape(-1)
        view[inside] = label
        sem[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = view.reshape(sub.shape[:3])
    return sem


def _write(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def build_shards(root: Path, scenes: int = 5, samples: int = 4, maxcount: int = 8,
                 flags_of: Callable[[int], tuple[str, ...]] = lambda i: ALL, seed: int = 0) -> Path:
    """Dataroot ``root/data``, label store ``root/labels``, shards ``root/shards`` (returned).

    Args:
        root: folder (created); an existing complete build is reused.
        scenes, samples: synthetic scenes and keyframes per scene.
        maxcount: samples per shard (scenes are never split, so shard sizes differ).
        flags_of: global sample index -> the supervision flags that sample gets.
        seed: synthetic world seed.
    """
    shards = root / "shards"
    if (shards / "manifest.json").is_file():
        return shards
    from datatools.nuscenes_source import NuScenesSource
    from datatools.synth.config import LidarSpec, SynthConfig
    from datatools.synth.generate import generate
    from shards.build import ShardConfig, write_shards
    from shards.plan import ShardLimits

    data = root / "data"
    cfg = SynthConfig(scenes=scenes, samples=samples, sweeps_per_keyframe=0, image_size=(160, 90), truth=False,
                      lidar=LidarSpec(beams=8, azimuth_steps=90), seed=seed, val_scenes=0)
    with contextlib.redirect_stderr(io.StringIO()):
        generate(cfg, data, overwrite=True, progress=False)
    src = NuScenesSource(data, cfg.version)
    labels = root / "labels"
    entries = []
    index = 0
    for scene in src.scenes():
        kfs = src.keyframes(scene)
        anns = [src.annotations(kf.lidar, frame="ego") for kf in kfs]
        for t, kf in enumerate(kfs):
            wanted = set(flags_of(index))
            index += 1
            folder = labels / kf.scene_name / kf.token
            a = anns[t]
            det = a.detection_label
            boxes = np.concatenate([a.boxes.center, a.boxes.size, a.boxes.yaw[:, None]], axis=1).astype(np.float32)
            occ_ids = a.boxes.label.astype(np.uint8)
            ego_t_from_global = kf.ego_from_global
            rel = [ego_t_from_global @ kfs[t + k].global_from_ego if t + k < len(kfs) else None for k in range(1, 7)]
            if "occupancy" in wanted:
                _write(folder / "labels.npz", semantics=_occupancy(boxes, occ_ids),
                       mask_lidar=np.ones(GRID.shape, np.uint8), mask_camera=np.ones(GRID.shape, np.uint8),
                       flow=np.zeros((*GRID.shape, 3), np.float16))
            if "future_occupancy" in wanted:
                fut_sem = np.full((6, *GRID.shape), OCC_EMPTY, np.uint8)
                valid = np.zeros(6, np.uint8)
                poses = np.tile(np.eye(4), (6, 1, 1))
                for k in range(6):
                    if rel[k] is None:
                        continue
                    moved = anns[t + k + 1].transformed(rel[k])
                    mb = np.concatenate([moved.boxes.center, moved.boxes.size, moved.boxes.yaw[:, None]], axis=1)
                    fut_sem[k] = _occupancy(mb, moved.boxes.label.astype(np.uint8))
                    valid[k], poses[k] = 1, rel[k]
                if valid.any():
                    tokens = np.array([kfs[t + k + 1].token if valid[k] else "" for k in range(6)], "<U32")
                    _write(folder / "future.npz", future_tokens=tokens, future_valid=valid,
                           future_ego_from_ego=poses, future_semantics=fut_sem)
                else:
                    wanted.discard("future_occupancy")
            if "planning" in wanted:
                fut = np.zeros((6, 3), np.float32)
                fv = np.zeros(6, np.uint8)
                for k in range(6):
                    if rel[k] is not None:
                        p = rel[k] @ kf.ego_from_lidar
                        fut[k] = (p[0, 3], p[1, 3], matrix_to_yaw(rel[k][:3, :3]))
                        fv[k] = 1
                hist = np.zeros((4, 3), np.float32)
                hv = np.zeros(4, np.uint8)
                for k in range(4):
                    if t - k - 1 >= 0:
                        p = ego_t_from_global @ kfs[t - k - 1].global_from_ego
                        hist[k] = (p[0, 3], p[1, 3], matrix_to_yaw(p[:3, :3]))
                        hv[k] = 1
                if fv.any():
                    y_end = fut[np.flatnonzero(fv)[-1], 1]
                    command = 1 if y_end > 2 else (0 if y_end < -2 else 2)
                    _write(folder / "trajectory.npz", ego_future=fut, ego_future_valid=fv, ego_history=hist,
                           ego_history_valid=hv, ego_velocity=np.zeros(3, np.float32),
                           ego_acceleration=np.zeros(3, np.float32), command=np.array(command, np.int64))
                else:
                    wanted.discard("planning")
            if "detection" in wanted or "motion" in wanted:
                future = np.zeros((len(boxes), 6, 2), np.float32)
                fvalid = np.zeros((len(boxes), 6), np.uint8)
                for k in range(6):
                    if rel[k] is None:
                        continue
                    moved = anns[t + k + 1].transformed(rel[k])
                    where = {inst: j for j, inst in enumerate(moved.boxes.instance)}
                    for i, inst in enumerate(a.boxes.instance):
                        if inst in where:
                            future[i, k] = moved.boxes.center[where[inst], :2]
                            fvalid[i, k] = 1
                _write(folder / "agents.npz", boxes=boxes, velocity=a.boxes.velocity.astype(np.float32),
                       det_label=det.astype(np.int64), occ_label=occ_ids,
                       instance=np.array(list(a.boxes.instance), "<U32"),
                       num_lidar_pts=a.num_lidar_pts.astype(np.int64), visibility=a.visibility.astype(np.int64),
                       future=future, future_valid=fvalid)
            if "map" in wanted:
                xs = np.linspace(-15.0, 15.0, 20)
                lines = np.stack([np.stack([xs, np.full(20, y)], 1) for y in (-3.5, 0.0, 3.5)]).astype(np.float32)
                _write(folder / "map.npz", polylines=lines, labels=np.array([2, 0, 2], np.int64))
            flags = {f: f in wanted for f in SUPERVISION_FLAGS}
            flags["mask_lidar"] = "occupancy" in wanted
            flags["flow"] = "occupancy" in wanted and "flow" in wanted
            entries.append({"token": kf.token, "scene": kf.scene_name, "flags": flags})
    labels.mkdir(parents=True, exist_ok=True)
    (labels / "manifest.json").write_text(json.dumps({
        "format": "gaussianad-labels", "grid": GRID.to_dict(), "config": {"test": True}, "code_version": "test",
        "samples": entries}))
    with contextlib.redirect_stderr(io.StringIO()):
        write_shards(ShardConfig(data, cfg.version, labels, shards, limits=ShardLimits(maxcount=maxcount),
                                 progress=False, fsync=False))
    return shards


def mixed_flags(index: int) -> tuple[str, ...]:
    """Every fourth sample has every label; the others only occupancy, only boxes, or only a trajectory."""
    return (ALL, OCC_ONLY, BOXES_ONLY, TRAJ_ONLY)[index % 4]


def shard_paths(shards: Path) -> list[str]:
    """The shard files of a folder, in name order."""
    return sorted(str(p) for p in shards.glob("*.tar"))
