"""Label quality against the synthetic world's analytic occupancy; prints one JSON object per line.

For each dataset, three labellings of the same keyframes are scored against
``<dataroot>/truth/<scene>/<token>.npz`` (:mod:`labels.quality`: precision, recall, IoU of occupancy,
per-class IoU and mIoU, counts summed over keyframes):

- ``default``: ``build-occ`` in its default mode (static map meshed once per scene, objects once);
- ``faithful``: ``build-occ --mode faithful`` (SurroundOcc's Poisson of the merged cloud per keyframe);
- ``single_frame``: the keyframe's own scan voxelized, no aggregation, no densification.

Datasets: ``small`` (2 scenes x 6 keyframes, 9 sweeps between keyframes: the test fixture's world),
``hill`` (the same world on a 4 degree grade, recorded as nuScenes records it: ego poses with z = 0
and the true pitch and roll), ``no_sweeps`` (1 scene x 11 keyframes without sweeps, like the real
nuScenes sequence), and, with ``--nuscenes-sized DIR``, the bench scenes of ``bench/build_occ.py``
(40 keyframes, 9 sweeps; scored on every ``--stride``-th keyframe, since a faithful keyframe there
costs minutes). ``--real DIR`` (a nuScenes dataroot, ``--real-version``) has no truth: its rows
give only the label-side figures.

Besides the scores, every row has ``road_thick``: the share of the (x, y) columns holding
driveable surface whose road spans three or more z layers (one or two is a road surface; more is
the same road at several heights), ``class_0``: the share of occupied voxels of class 0 (a
lidarseg noise point's class, or no class), ``no_class`` (the two modes): the share no label
reached,
``bands``: IoU and mIoU per horizontal range band from the ego, and (for the two modes) ``travel``:
per class the median and 95th percentile of how far labels travelled to the voxels (metres, see
:class:`labels.occupancy.KeyframeLabels`) and the share labelled along the surface.
``--no-heights`` builds the default mode with the poses as given (before the height recovery),
``--capped-semantics`` with the former semantic rule (nearest labelled point within a fixed 1 m,
nothing along the surface).
A last line says whether the default mode is at least as good as the faithful one on IoU and mIoU.

Run: ``.venv/bin/python bench/label_quality.py [--datasets small,hill,no_sweeps] [--nuscenes-sized DIR]
[--real DIR]``.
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

from datatools.classes import OCC_CLASSES, OCC_EMPTY, OCC_NOISE  # noqa: E402
from datatools.nuscenes_source import NuScenesSource  # noqa: E402
from datatools.synth import SynthConfig, generate  # noqa: E402
from labels.aggregate import aggregate_scene  # noqa: E402
from labels.baseline import single_frame_labels  # noqa: E402
from labels.config import OccConfig  # noqa: E402
from labels.heights import HeightConfig  # noqa: E402
from labels.occupancy import label_keyframe_detail  # noqa: E402
from labels.quality import QualityCounts, count_labels  # noqa: E402
from labels.semantics import static_labels  # noqa: E402
from labels.surface import surfaces  # noqa: E402

VERSION = "v1.0-synth"
DATASETS = {
    "small": SynthConfig(scenes=2, samples=6, seed=0, cameras=False),
    "hill": SynthConfig(scenes=2, samples=6, seed=0, cameras=False, grade_deg=4.0),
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


BANDS = ((0.0, 20.0), (20.0, 35.0), (35.0, 50.0))
"""Horizontal range bands from the ego origin, metres."""
DRIVEABLE = 11


class _Tally:
    """Label-side figures of one method over many keyframes."""

    def __init__(self) -> None:
        self.counts = QualityCounts.zero()
        self.bands = [QualityCounts.zero() for _ in BANDS]
        self.thick = self.road_cols = self.class0 = self.unreached = self.occupied = 0
        self.detailed = False
        self.travel: dict[int, list] = {}
        self.propagated: dict[int, list] = {}

    def add(self, pred: np.ndarray, truth, band_masks, detail=None) -> None:
        n = (pred == DRIVEABLE).sum(axis=2)
        self.thick += int((n >= 3).sum())
        self.road_cols += int((n > 0).sum())
        self.class0 += int((pred == OCC_NOISE).sum())
        self.occupied += int((pred != OCC_EMPTY).sum())
        if detail is not None:
            self.detailed = True
            self.unreached += int(((detail.classes == 0) & np.isnan(detail.travel)).sum())
        if truth is not None:
            self.counts = self.counts + count_labels(pred, truth)
            self.bands = [b + count_labels(pred, truth, m) for b, m in zip(self.bands, band_masks)]
        if detail is not None:
            for c in np.unique(detail.classes):
                sel = detail.classes == c
                self.travel.setdefault(int(c), []).append(detail.travel[sel])
                self.propagated.setdefault(int(c), []).append(detail.propagated[sel])

    def row(self, scored: bool) -> dict:
        out = {"road_thick": round(self.thick / max(self.road_cols, 1), 4),
               "class_0": round(self.class0 / max(self.occupied, 1), 4)}
        if self.detailed:
            out["no_class"] = round(self.unreached / max(self.occupied, 1), 4)
        if scored:
            out.update(self.counts.score().to_dict())
            out["bands"] = {f"{int(lo)}-{int(hi)}m": {k: v for k, v in b.score().to_dict().items()
                                                      if k in ("iou", "miou")} for (lo, hi), b in zip(BANDS, self.bands)}
        if self.travel:
            travel = {}
            for c in sorted(self.travel):
                t = np.concatenate(self.travel[c])
                t = t[np.isfinite(t)]
                if len(t) == 0:
                    continue
                travel[OCC_CLASSES[c] if c < len(OCC_CLASSES) else str(c)] = {
                    "median_m": round(float(np.median(t)), 2), "p95_m": round(float(np.percentile(t, 95)), 2),
                    "along_surface": round(float(np.concatenate(self.propagated[c]).mean()), 4)}
            out["travel"] = travel
        return out


def _band_masks(grid) -> list[np.ndarray]:
    c = grid.voxel_centers()
    r = np.hypot(c[..., 0], c[..., 1])
    return [(r >= lo) & (r < hi) for lo, hi in BANDS]


def _score(root: Path, stride: int, modes: list[str], version: str = VERSION, heights: bool = True,
           capped: bool = False) -> list[dict]:
    """Score each mode (and the single-frame baseline) on every ``stride``-th keyframe of every scene."""
    src = NuScenesSource(root, version)
    tallies = {m: _Tally() for m in [*modes, "single_frame"]}
    seconds = {m: 0.0 for m in tallies}
    keyframes = 0
    base = OccConfig(heights=HeightConfig(recover=heights))
    if capped:
        base = dataclasses.replace(base, semantic_reach_per_metre=0.0, semantic_propagate=False)
    masks = _band_masks(base.grid)
    scored = False
    for scene in src.scenes():
        t = time.perf_counter()
        agg = aggregate_scene(src, scene, base)
        t_agg = time.perf_counter() - t
        chosen = agg.keyframes[::stride]
        paths = [root / "truth" / scene.name / f"{kb.keyframe.token}.npz" for kb in chosen]
        truths = [np.load(p)["semantics"] if p.is_file() else None for p in paths]
        scored = scored or any(tr is not None for tr in truths)
        keyframes += len(chosen)
        for mode in modes:
            cfg = dataclasses.replace(base, mode=mode)
            t = time.perf_counter()
            magg = agg if mode == "default" else aggregate_scene(src, scene, cfg)
            static = static_labels(magg, cfg)
            picked = magg.keyframes[::stride]
            for surface, truth in zip(surfaces(magg, cfg, picked), truths):
                detail = label_keyframe_detail(surface, static, cfg)
                tallies[mode].add(detail.semantics, truth, masks, detail)
            seconds[mode] += (t_agg if mode == "default" else 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        as_recorded = {k.token: k for k in src.keyframes(scene)}  # its boxes are read against these poses
        for kb, truth in zip(chosen, truths):
            tallies["single_frame"].add(single_frame_labels(src, as_recorded[kb.keyframe.token], base), truth, masks)
        seconds["single_frame"] += time.perf_counter() - t
    return [{"method": m, "keyframes": keyframes, "seconds": round(seconds[m], 1), **c.row(scored)}
            for m, c in tallies.items()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--datasets", default="small,no_sweeps", help=f"comma-separated, of {sorted(DATASETS)}")
    p.add_argument("--nuscenes-sized", type=Path, default=None, help="dataroot written by bench/build_occ.py")
    p.add_argument("--stride", type=int, default=8, help="nuScenes-sized data: score every N-th keyframe")
    p.add_argument("--work", type=Path, default=REPO / "bench_out" / "label_quality")
    p.add_argument("--modes", default="default,faithful")
    p.add_argument("--real", type=Path, default=None, help="a real nuScenes dataroot (no truth)")
    p.add_argument("--real-version", default="v1.0-mini")
    p.add_argument("--no-heights", action="store_true", help="default mode with the poses as given")
    p.add_argument("--capped-semantics", action="store_true", help="the former fixed 1 m semantic cap")
    args = p.parse_args()
    modes = args.modes.split(",")
    runs = [(name, _dataroot(name, args.work), 1, VERSION) for name in args.datasets.split(",") if name]
    if args.nuscenes_sized is not None:
        runs.append(("nuscenes_sized", args.nuscenes_sized, args.stride, VERSION))
    if args.real is not None:
        runs.append(("real", args.real, 1, args.real_version))
    verdict = []
    for name, root, stride, version in runs:
        rows = _score(root, stride, modes, version, heights=not args.no_heights, capped=args.capped_semantics)
        for row in rows:
            print(json.dumps({"dataset": name, **row}), flush=True)
        by = {r["method"]: r for r in rows}
        if "default" in by and "faithful" in by and "iou" in by["default"]:
            verdict.append({"dataset": name, "iou": [by["default"]["iou"], by["faithful"]["iou"]],
                            "miou": [by["default"]["miou"], by["faithful"]["miou"]],
                            "default_not_worse": by["default"]["iou"] >= by["faithful"]["iou"]
                            and by["default"]["miou"] >= by["faithful"]["miou"]})
    if verdict:
        print(json.dumps({"verdict": verdict, "default_not_worse": all(v["default_not_worse"] for v in verdict)}))


if __name__ == "__main__":
    main()
