"""Benchmark of the extra label groups, visibility masks first; prints one JSON object.

- ``real_keyframe``: the real nuScenes keyframe (34,720 LiDAR points, six 1600x900 cameras), its
  occupancy built by ``build-occ``; LiDAR and camera mask timed ``--repeats`` times.
- ``real_sequence``: the real 11-keyframe sequence aggregated by ``build-occ``'s default mode; the
  LiDAR mask of every keyframe from its own scan only and from the aggregated cloud (every scan's
  static returns, each from its own origin), with the share of voxels observed (all, beyond 25 m).
- ``synthetic``: every keyframe of a small synthetic world (6 keyframes, six 400x225 cameras),
  with its analytic occupancy; every group of :class:`labels.extras.SceneExtras` timed.

Wall-clock and CPU seconds are both reported (the CPU time is the fairer number on a shared
machine). Run: ``.venv/bin/python bench/masks.py [--repeats 5] [--synth-root DIR]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from datatools.classes import OCC_EMPTY  # noqa: E402
from datatools.grid import DEFAULT_GRID  # noqa: E402
from datatools.nuscenes_source import NuScenesSource  # noqa: E402
from labels.extras import SceneExtras  # noqa: E402
from labels.visibility import CameraView, camera_rays, camera_visibility, lidar_visibility  # noqa: E402

REALDATA = REPO.parent / "shared" / "realdata"


def _timed(fn, repeats: int) -> tuple[object, dict]:
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, {"wall_s_median": round(statistics.median(walls), 4), "cpu_s_median": round(statistics.median(cpus), 4),
                 "wall_s_min": round(min(walls), 4)}


def real_keyframe(repeats: int, work: Path) -> dict:
    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig

    root = REALDATA / "nuscenes-keyframe"
    if not root.is_dir():
        return {"skipped": f"real data not found at {root}"}
    store = work / "store_keyframe"
    build_occ(OccConfig(), root, "v1.0-mini", store, BuildOptions(workers=1), progress=False)
    src = NuScenesSource(root, "v1.0-mini")
    kf = src.keyframes(src.scenes()[0])[0]
    sem = np.load(store / kf.scene_name / kf.token / "labels.npz")["semantics"]
    pts = src.load_points(kf.lidar, "lidar")[:, :3]
    pts = pts[~np.all(np.abs(pts) <= 3.0, axis=1)]
    pts_ego = pts @ kf.ego_from_lidar[:3, :3].T + kf.ego_from_lidar[:3, 3]
    views = [CameraView(c.intrinsic, kf.ego_from_global @ c.global_from_cam, c.width, c.height)
             for c in kf.cameras.values()]
    lidar, t_lidar = _timed(lambda: lidar_visibility(pts_ego, kf.ego_from_lidar[:3, 3], DEFAULT_GRID), repeats)
    occ = sem != OCC_EMPTY
    cam, t_cam = _timed(lambda: camera_visibility(occ, views, DEFAULT_GRID), repeats)
    return {"lidar_rays": int(len(pts_ego)), "camera_rays": int(sum(len(camera_rays(v, DEFAULT_GRID)[1]) for v in views)),
            "occupied_voxels": int(occ.sum()), "mask_lidar_voxels": int(lidar.sum()),
            "mask_camera_voxels": int(cam.sum()), "mask_lidar": t_lidar, "mask_camera": t_cam}


def real_sequence() -> dict:
    from labels.aggregate import aggregate_scene, static_rays
    from labels.config import OccConfig
    from labels.extras import extras_config

    root = REALDATA / "nuscenes-sequence"
    if not root.is_dir():
        return {"skipped": f"real data not found at {root}"}
    src = NuScenesSource(root, "v1.0-mini")
    cfg = OccConfig()
    agg = aggregate_scene(src, src.scenes()[0], cfg)
    kfs = [kb.keyframe for kb in agg.keyframes]
    ex = extras_config(cfg)
    rays = static_rays(agg, ex.visibility.aggregate_cell)
    centres = cfg.grid.voxel_centers()
    far = np.hypot(centres[..., 0], centres[..., 1]) > 25.0
    out = {"keyframes": len(kfs), "aggregated_rays": int(len(rays.points))}
    for name, r in (("keyframe_only", None), ("aggregated", rays)):
        extras = SceneExtras(src, kfs, [None] * len(kfs), cfg.grid, ex, agg.heights, r)
        masks, timing = _timed(lambda extras=extras: [extras._mask_lidar(k) for k in kfs], 1)
        out[name] = {"cpu_s_per_keyframe": round(timing["cpu_s_median"] / len(kfs), 4),
                     "observed": round(float(np.mean([m.mean() for m in masks])), 4),
                     "observed_beyond_25m": round(float(np.mean([m[far].mean() for m in masks])), 4)}
    return out


def synthetic(root: Path | None, work: Path) -> dict:
    if root is None:
        from datatools.synth import SynthConfig, generate

        root = work / "synth"
        generate(SynthConfig(scenes=2, samples=6, seed=0), root, progress=False)
    src = NuScenesSource(root, "v1.0-synth")
    per_group: dict[str, list] = {}
    cpu_total = []
    n = 0
    for scene in src.scenes():
        kfs = src.keyframes(scene)
        sems = [np.load(root / "truth" / scene.name / f"{k.token}.npz")["semantics"] for k in kfs]
        se = SceneExtras(src, kfs, sems, DEFAULT_GRID)
        for i in range(len(kfs)):
            c = time.process_time()
            ex = se.keyframe(i)
            cpu_total.append(time.process_time() - c)
            for k, v in ex.timing.to_dict().items():
                per_group.setdefault(k, []).append(v)
            n += 1
    return {"keyframes": n, "wall_s_median_per_group": {k: round(statistics.median(v), 4) for k, v in per_group.items()},
            "wall_s_max_per_group": {k: round(max(v), 4) for k, v in per_group.items()},
            "cpu_s_median_per_keyframe": round(statistics.median(cpu_total), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--synth-root", type=Path, default=None, help="an existing synthetic dataroot")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        out = {"real_keyframe": real_keyframe(args.repeats, work), "real_sequence": real_sequence(),
               "synthetic": synthetic(args.synth_root, work)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
