"""Label quality against the synthetic world's analytic occupancy; prints one JSON object per line.

For each dataset, three labellings of the same keyframes are scored against
``<dataroot>/truth/<scene>/<token>.npz`` (:mod:`labels.quality`: precision, recall, IoU of occupancy,
per-class IoU and mIoU, counts summed over keyframes):

- ``default``: ``build-occ`` in its default mode (static map meshed once per scene, objects once);
- ``faithful``: ``build-occ --mode faithful`` (SurroundOcc's Poisson of the merged cloud per keyframe);
- ``single_frame``: the keyframe's own scan voxelized, no aggregation, no densification.

Datasets: ``small`` (2 scenes x 6 keyframes, 9 sweeps between keyframes: the test fixture's world),
``no_sweeps`` (1 scene x 11 keyframes without sweeps, like the real nuScenes sequence), and, with
``--nuscenes-sized DIR``, the bench scenes of ``bench/build_occ.py`` (40 keyframes, 9 sweeps; scored
on every ``--stride``-th keyframe, since a faithful keyframe there costs minutes).
A last line says whether the default mode is at least as good as the faithful one on IoU and mIoU.

Run: ``.venv/bin/python bench/label_quality.py [--datasets small,no_sweeps] [--nuscenes-sized DIR]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from datatools.nuscenes_source import NuScenesSource  # noqa: E402
from datatools.synth import SynthConfig, generate  # noqa: E402
from labels.aggregate import aggregate_scene  # noqa: E402
from labels.baseline import single_frame_labels  # noqa: E402
from labels.config import OccConfig  # noqa: E402
from labels.occupancy import label_keyframe  # noqa: E402
from labels.quality import QualityCounts, count_labels  # noqa: E402
from labels.semantics import static_labels  # noqa: E402
from labels.surface import surfaces  # noqa: E402

VERSION = "v1.0-synth"
DATASETS = {
    "small": SynthConfig(scenes=2, samples=6, seed=0, cameras=False),
    "no_sweeps": SynthConfig(scenes=1, samples=11, sweeps_per_keyframe=0, seed=3, cameras=False),
}


def _dataroot(name: str, work: Path) -> Path:
    root = work / name
    stamp = root / "bench_config.json"
    want = repr(DATASETS[name])
    if not (stamp.is_file() and stamp.read_text() == want):
        generate(DATASETS[name], root, progress=False, overwrite=True)
        stamp.write_text(want)
    return root


def _score(root: Path, stride: int, modes: list[str]) -> list[dict]:
    """Score each mode (and the single-frame baseline) on every ``stride``-th keyframe of every scene."""
    src = NuScenesSource(root, VERSION)
    counts = {m: QualityCounts.zero() for m in [*modes, "single_frame"]}
    seconds = {m: 0.0 for m in counts}
    keyframes = 0
    for scene in src.scenes():
        base = OccConfig()
        t = time.perf_counter()
        agg = aggregate_scene(src, scene, base)
        t_agg = time.perf_counter() - t
        chosen = agg.keyframes[::stride]
        truths = [np.load(root / "truth" / scene.name / f"{kb.keyframe.token}.npz")["semantics"] for kb in chosen]
        keyframes += len(chosen)
        for mode in modes:
            cfg = dataclasses.replace(base, mode=mode)
            t = time.perf_counter()
            static = static_labels(agg, cfg)
            for surface, truth in zip(surfaces(agg, cfg, chosen), truths):
                counts[mode] = counts[mode] + count_labels(label_keyframe(surface, static, cfg), truth)
            seconds[mode] += t_agg + time.perf_counter() - t
        t = time.perf_counter()
        for kb, truth in zip(chosen, truths):
            counts["single_frame"] = counts["single_frame"] + count_labels(single_frame_labels(src, kb.keyframe, base),
                                                                           truth)
        seconds["single_frame"] += time.perf_counter() - t
    return [{"method": m, "keyframes": keyframes, "seconds": round(seconds[m], 1), **c.score().to_dict()}
            for m, c in counts.items()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--datasets", default="small,no_sweeps", help=f"comma-separated, of {sorted(DATASETS)}")
    p.add_argument("--nuscenes-sized", type=Path, default=None, help="dataroot written by bench/build_occ.py")
    p.add_argument("--stride", type=int, default=8, help="nuScenes-sized data: score every N-th keyframe")
    p.add_argument("--work", type=Path, default=REPO / "bench_out" / "label_quality")
    p.add_argument("--modes", default="default,faithful")
    args = p.parse_args()
    modes = args.modes.split(",")
    runs = [(name, _dataroot(name, args.work), 1) for name in args.datasets.split(",") if name]
    if args.nuscenes_sized is not None:
        runs.append(("nuscenes_sized", args.nuscenes_sized, args.stride))
    verdict = []
    for name, root, stride in runs:
        rows = _score(root, stride, modes)
        for row in rows:
            print(json.dumps({"dataset": name, **row}), flush=True)
        by = {r["method"]: r for r in rows}
        if "default" in by and "faithful" in by:
            verdict.append({"dataset": name, "iou": [by["default"]["iou"], by["faithful"]["iou"]],
                            "miou": [by["default"]["miou"], by["faithful"]["miou"]],
                            "default_not_worse": by["default"]["iou"] >= by["faithful"]["iou"]
                            and by["default"]["miou"] >= by["faithful"]["miou"]})
    if verdict:
        print(json.dumps({"verdict": verdict, "default_not_worse": all(v["default_not_worse"] for v in verdict)}))


if __name__ == "__main__":
    main()
