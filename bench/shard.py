"""Benchmark of ``gaussianad-data shard`` and of reading shards; prints JSON.

Write: the shard writer (one worker, then ``--workers``) against ``tar cf`` of the same camera
JPEGs, in the same run, on a warm page cache. Read: the training decoder (``decode_sample`` +
``decode_images``, full size and DCT-reduced 1/2) over the shards, against the same decoder
work over the loose files (the six JPEGs and the label ``.npz`` files of each sample).

The input is the synthetic world at nuScenes camera size (1600x900 JPEGs) with a label store of
every group at the default grid (occupancy, masks, flow, six future grids, trajectory, boxes,
map), generated once into ``--work`` and reused.

    .venv/bin/python bench/shard.py [--scenes 4 --samples 10 --workers 2 --work /tmp/gaussianad-bench-shard]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import label_groups  # noqa: E402

from datatools.classes import OCC_EMPTY  # noqa: E402
from datatools.grid import DEFAULT_GRID  # noqa: E402
from datatools.nuscenes_source import NuScenesSource  # noqa: E402
from datatools.records import CAMERA_CHANNELS  # noqa: E402
from datatools.supervision import SUPERVISION_FLAGS  # noqa: E402
from shards.build import ShardConfig, write_shards  # noqa: E402
from shards.plan import ShardLimits  # noqa: E402
from shards.reader import open_shards  # noqa: E402

VERSION = "v1.0-synth"


def _world(work: Path, scenes: int, samples: int) -> Path:
    root = work / f"synth-{scenes}x{samples}"
    if not (root / VERSION / "scene.json").is_file():
        from datatools.synth import LidarSpec, SynthConfig, generate

        shutil.rmtree(root, ignore_errors=True)
        # Cameras at nuScenes size are what is measured; a sparse LiDAR and no truth keep generation short.
        generate(SynthConfig(scenes=scenes, samples=samples, seed=0, image_size=(1600, 900), sweeps_per_keyframe=0,
                             lidar=LidarSpec(beams=8, azimuth_steps=90), truth=False), root, progress=False)
    return root


def _label_arrays(rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """One sample's label groups with the label store's dtypes and shapes and a plausible structure."""
    shape = DEFAULT_GRID.shape
    sem = np.full(shape, OCC_EMPTY, np.uint8)
    sem[:, :, :6] = 11
    sem[:, :, 6:9][rng.random((shape[0], shape[1], 3)) < 0.08] = 15
    for x, y in rng.integers(10, 190, (30, 2)):
        sem[x:x + 9, y:y + 4, 6:10] = rng.choice([4, 7, 10])
    flow = np.zeros((*shape, 3), np.float16)
    flow[sem == 4] = np.float16(1.2)
    return label_groups(rng, sem, flow)


def _label_store(work: Path, src: NuScenesSource) -> Path:
    store = work / f"labels-{src.dataroot.name}"
    if (store / "manifest.json").is_file():
        return store
    rng = np.random.default_rng(0)
    entries = []
    for scene in src.scenes():
        for index, token in enumerate(scene.sample_tokens):
            folder = store / scene.name / token
            folder.mkdir(parents=True, exist_ok=True)
            for stem, arrays in _label_arrays(rng).items():
                np.savez_compressed(folder / f"{stem}.npz", **arrays)
            entries.append({"token": token, "scene": scene.name, "index": index, "timestamp": 0,
                            "path": f"{scene.name}/{token}/labels.npz", "flags": {f: True for f in SUPERVISION_FLAGS},
                            "reasons": {}})
    (store / "manifest.json").write_text(json.dumps({
        "format": "gaussianad-labels", "format_version": 1, "code_version": {"package": "bench", "git": None},
        "config": {}, "grid": DEFAULT_GRID.to_dict(), "samples": entries}))
    return store


def _files(src: NuScenesSource, store: Path) -> list[tuple[list[Path], list[Path]]]:
    """Per sample: its JPEG paths (camera order) and its label files."""
    out = []
    for scene in src.scenes():
        for kf in src.keyframes(scene):
            jpegs = [kf.cameras[c].image_path for c in CAMERA_CHANNELS if c in kf.cameras]
            out.append((jpegs, sorted((store / scene.name / kf.token).glob("*.npz"))))
    return out


def _warm(paths: list[Path]) -> None:
    for p in paths:
        p.read_bytes()


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _tar_cf(root: Path, jpegs: list[Path], out: Path):
    """A callable that runs ``tar cf`` over the JPEGs, and the archive it writes."""
    listing = out.with_suffix(".list")
    listing.write_text("\n".join(str(p.relative_to(root)) for p in jpegs) + "\n")
    target = out.with_suffix(".tar")

    def run() -> float:
        t = time.perf_counter()
        subprocess.run(["tar", "cf", str(target), "-C", str(root), "-T", str(listing)], check=True)
        return time.perf_counter() - t

    return run, target


def _write_once(root: Path, store: Path, out: Path, workers: int, fsync: bool, limits: ShardLimits):
    shutil.rmtree(out, ignore_errors=True)
    return write_shards(ShardConfig(root, VERSION, store, out, limits=limits, workers=workers, fsync=fsync,
                                    progress=False))


def _write_report(s, workers: int, fsync: bool) -> dict:
    return {"workers": workers, "fsync": fsync, "shards": s.shards_written, "samples": s.num_samples,
            "bytes": s.num_bytes, "write_seconds": round(s.write_seconds, 4),
            "MB_per_s": round(s.num_bytes / 1e6 / s.write_seconds, 1),
            "samples_per_s": round(s.num_samples / s.write_seconds, 1), "end_to_end_seconds": round(s.seconds, 3)}


def _write_vs_tar(root: Path, store: Path, work: Path, jpegs: list[Path], workers: int, repeats: int,
                  limits: ShardLimits) -> dict:
    """tar and the writer take turns, so that both see the same machine load; best of ``repeats`` each."""
    tar_run, tar_file = _tar_cf(root, jpegs, work / "tar_cf")
    configs = [(1, False), (1, True), (workers, False)]
    tar_best = float("inf")
    best: dict = {}
    for _ in range(repeats):
        tar_best = min(tar_best, tar_run())
        for cfg in configs:
            s = _write_once(root, store, work / "shards", cfg[0], cfg[1], limits)
            if cfg not in best or s.write_seconds < best[cfg].write_seconds:
                best[cfg] = s
    size = tar_file.stat().st_size
    tar = {"seconds": round(tar_best, 4), "bytes": size, "MB_per_s": round(size / 1e6 / tar_best, 1),
           "samples_per_s": round(len(jpegs) / 6 / tar_best, 1)}
    writes = [_write_report(best[cfg], *cfg) for cfg in configs]
    _write_once(root, store, work / "shards", 1, True, limits)  # leave the shards for the read benchmark
    return {"tar_cf_images": tar, "write": writes,
            "write_one_worker_over_tar": round(writes[0]["MB_per_s"] / tar["MB_per_s"], 3)}


def _decode_loose(files: list[tuple[list[Path], list[Path]]], reduce: int) -> int:
    """The training decoder's work on loose files: read and decode six JPEGs, load every label array."""
    import cv2

    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2}[reduce]
    n = 0
    for jpegs, labels in files:
        for p in jpegs:
            img = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), flag)
            cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        for p in labels:
            with np.load(p, allow_pickle=False) as z:
                for k in z.files:
                    z[k]
        n += 1
    return n


def _read(out: Path, files, reduce: int, repeats: int) -> dict:
    n = len(files)
    shard_s = loose_s = float("inf")
    for _ in range(repeats):  # alternate, so that both see the same machine load
        t = time.perf_counter()
        count = sum(1 for _ in open_shards(out, reduce=reduce))
        shard_s = min(shard_s, time.perf_counter() - t)
        t = time.perf_counter()
        _decode_loose(files, reduce)
        loose_s = min(loose_s, time.perf_counter() - t)
    assert count == n
    return {"reduce": reduce, "samples": n, "shards_samples_per_s": round(n / shard_s, 1),
            "loose_files_samples_per_s": round(n / loose_s, 1), "shards_over_loose": round(loose_s / shard_s, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--samples", type=int, default=10, help="keyframes per scene")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5, help="best of N for every timing")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "gaussianad-bench-shard")
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    root = _world(work, args.scenes, args.samples)
    src = NuScenesSource(root, VERSION)
    store = _label_store(work, src)
    files = _files(src, store)
    jpegs = [p for j, _ in files for p in j]
    _warm(jpegs + [p for _, lab in files for p in lab])
    limits = ShardLimits(maxcount=args.samples)  # one scene per shard, so that workers have shards to share
    result = {
        "input": {"samples": len(files), "scenes": args.scenes, "image_size": [1600, 900],
                  "jpeg_MB": round(sum(p.stat().st_size for p in jpegs) / 1e6, 1),
                  "label_MB": round(sum(p.stat().st_size for _, lab in files for p in lab) / 1e6, 1),
                  "cpu_count": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2)},
        **_write_vs_tar(root, store, work, jpegs, args.workers, args.repeats, limits),
    }
    out = work / "shards"
    result["read_warm_cache"] = [_read(out, files, 1, args.repeats), _read(out, files, 2, args.repeats)]
    result["notes"] = (
        "Warm page cache on both sides. MB/s counts the bytes each writes (tar: the JPEGs; shards: JPEGs + "
        "labels + calibration + metadata). Cold cache or a network file system: writing is bound by reading "
        "the inputs, where the many small loose files (6 JPEGs + 5 label files per sample) cost one open and "
        "seek each, and reading favours shards more, since one sequential stream replaces about 11 small "
        "random reads per sample.")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
