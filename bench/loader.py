"""Benchmark of the streaming training reader (model.data.loader) against pure JPEG decoding; prints JSON.

For 1 and 2 DataLoader workers, in the same run and on the same shards:

- ``decode``: the floor, OpenCV decoding the same six JPEGs per sample (at the DCT reduction the
  pipeline picks for the model input) in as many processes as the pipeline has workers;
- ``pipeline``: ``build_loader`` end to end (resampled shards, shuffle buffer, ``decode_sample``
  with CRC checks, JPEG decode, resize / crop / flip, label arrays, packing into a PackedBatch,
  transfer from the worker), batch size 1, as the trainer receives it before ``.to(device)``;
- ``decode_resize``: the same decoding followed by the model input's resize and crop of every image
  (``apply_image_aug`` with the evaluation transform: what any reader of these JPEGs must do);
- ``overhead``: ``1 - pipeline / decode`` samples/s and ``overhead_vs_decode_resize``: ``1 -
  pipeline / decode_resize`` (the goals: under 15 % against pure decoding at paper resolution, and
  against decode + resize at tiny resolution, where the resize is a large part of the floor);
- ``pipeline_with_cpu_expansion``: the same plus ``PackedBatch.to("cpu")`` in the training process
  (what CPU training pays; on a GPU the expansion runs on the device);
- ``transfer_only``: a DataLoader moving tensors of a packed sample's size from its workers with no
  work at all: the floor that inter-process transfer alone sets on this machine;
- ``pipeline_http``: ``pipeline`` again with the shards read over HTTP from the manifest's URL,
  served by ``http.server`` on 127.0.0.1 in this process (streamed, read ahead, retried:
  ``shards.streaming``), and ``http_vs_local``, its rate over the local one.

Two model inputs: ``paper`` (896 x 1600, full-size decode) and ``tiny`` (96 x 160, 1/8 DCT decode).
The data: the synthetic world at nuScenes camera size with a label store of every group on the
default 200 x 200 x 16 grid, generated once into ``--work`` and reused. Its camera JPEGs are
replaced by the six real nuScenes keyframe images of ``shared/realdata`` (same 1600 x 900 size) when
they are there, because rendered images decode faster than real photographs and would flatter
nothing but the floor.

    .venv/bin/python bench/loader.py [--batches 24 --work /tmp/gaussianad-bench-loader]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import label_groups  # noqa: E402

from datatools.classes import OCC_EMPTY  # noqa: E402
from datatools.grid import DEFAULT_GRID  # noqa: E402
from datatools.supervision import SUPERVISION_FLAGS  # noqa: E402
from model.data.loader import StreamConfig, build_loader, resolve_data_source  # noqa: E402
from model.data.packed import choose_reduce  # noqa: E402

VERSION = "v1.0-synth"
REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
MODELS = {"paper": (896, 1600), "tiny": (96, 160)}


def _label_arrays(rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """One sample's label files with the label store's dtypes and shapes and some structure."""
    shape = DEFAULT_GRID.shape
    sem = np.full(shape, OCC_EMPTY, np.uint8)
    sem[:, :, :6] = 11
    for x, y in rng.integers(10, 190, (30, 2)):
        sem[x:x + 9, y:y + 4, 6:10] = rng.choice([4, 7, 10])
    return label_groups(rng, sem, np.zeros((*shape, 3), np.float16))


def _shards(work: Path, scenes: int, samples: int) -> Path:
    """Synthetic dataroot + label store + shards in ``work`` (built once)."""
    from datatools.nuscenes_source import NuScenesSource
    from datatools.synth import LidarSpec, SynthConfig, generate
    from shards.build import ShardConfig, write_shards

    out = work / f"shards-{scenes}x{samples}"
    if (out / "manifest.json").is_file():
        return out
    root = work / f"synth-{scenes}x{samples}"
    shutil.rmtree(root, ignore_errors=True)
    generate(SynthConfig(scenes=scenes, samples=samples, seed=0, image_size=(1600, 900), sweeps_per_keyframe=0,
                         lidar=LidarSpec(beams=8, azimuth_steps=90), truth=False), root, progress=False)
    real = REALDATA / "nuscenes-keyframe" / "samples"
    if real.is_dir():
        for cam_dir in (root / "samples").iterdir():
            photo = next((real / cam_dir.name).glob("*.jpg"), None)
            if cam_dir.name.startswith("CAM_") and photo is not None:
                for f in cam_dir.glob("*.jpg"):
                    shutil.copyfile(photo, f)
    src = NuScenesSource(root, VERSION)
    store = work / "labels"
    shutil.rmtree(store, ignore_errors=True)
    rng = np.random.default_rng(0)
    entries = []
    for scene in src.scenes():
        for token in scene.sample_tokens:
            folder = store / scene.name / token
            folder.mkdir(parents=True, exist_ok=True)
            for stem, arrays in _label_arrays(rng).items():
                np.savez_compressed(folder / f"{stem}.npz", **arrays)
            entries.append({"token": token, "scene": scene.name, "flags": dict.fromkeys(SUPERVISION_FLAGS, True)})
    (store / "manifest.json").write_text(json.dumps({"format": "gaussianad-labels", "code_version": "bench",
                                                    "config": {}, "grid": DEFAULT_GRID.to_dict(), "samples": entries}))
    write_shards(ShardConfig(root, VERSION, store, out, fsync=False, progress=False))
    return out


def _jpegs(shard_dir: Path) -> list[list[bytes]]:
    from shards.reader import open_shards

    return [[j for j in s.jpeg if j is not None] for s in open_shards(shard_dir)]


def _decode_worker(args) -> int:
    import cv2

    from model.data.augment import apply_image_aug, centre_image_aug

    samples, reduce, seconds, out_size = args
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for jpeg in samples[n % len(samples)]:
            image = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), flag), cv2.COLOR_BGR2RGB)
            if out_size is not None:
                apply_image_aug(image, centre_image_aug((image.shape[1], image.shape[0]), out_size))
        n += 1
    return n


def _decode_rate(samples: list[list[bytes]], reduce: int, workers: int, seconds: float,
                 out_size: tuple[int, int] | None = None) -> float:
    """Samples/s of pure JPEG decoding in ``workers`` processes; with ``out_size`` (``(width, height)``
    pixels) each decoded image is also resized and cropped to the model input."""
    with mp.get_context("fork").Pool(workers) as pool:
        counts = pool.map(_decode_worker, [(samples, reduce, seconds, out_size)] * workers)
    return sum(counts) / seconds


def _pipeline_rate(urls: tuple[str, ...], image_size: tuple[int, int], workers: int, batches: int,
                   expand: bool) -> float:
    """Samples/s arriving in the training process (``expand``: also turned into the model's Batch on CPU)."""
    it = build_loader(StreamConfig(urls, batch_size=1, num_workers=workers, image_size=image_size, grid=DEFAULT_GRID,
                                   shuffle_buffer=4, augment=True))
    for _ in range(2 * max(workers, 1)):  # start-up: worker processes and the first shards
        next(it)
    t = time.perf_counter()
    for _ in range(batches):
        packed = next(it)
        if expand:
            packed.to("cpu")
    rate = batches / (time.perf_counter() - t)
    it.close()
    return rate


class _Payload(__import__("torch").utils.data.IterableDataset):
    """Yields, without any work, tensors of a packed sample's size (the cost of moving them alone)."""

    def __init__(self, image_shape: tuple[int, ...]) -> None:
        super().__init__()
        self.image_shape = image_shape

    def __iter__(self):
        import torch

        while True:
            yield {"images": torch.zeros(self.image_shape, dtype=torch.uint8),
                   "grids": torch.zeros((7, *DEFAULT_GRID.shape), dtype=torch.uint8),
                   "flow": torch.zeros((*DEFAULT_GRID.shape, 3), dtype=torch.float16)}


def _transfer_rate(image_shape: tuple[int, ...], workers: int, batches: int) -> float:
    """Samples/s of a DataLoader moving a packed sample's bytes from ``workers`` workers, with no work."""
    from torch.utils.data import DataLoader

    it = iter(DataLoader(_Payload(image_shape), batch_size=None, num_workers=workers))
    for _ in range(2 * workers):
        next(it)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches / (time.perf_counter() - t)


@contextlib.contextmanager
def _http_server(folder: Path):
    """``http://127.0.0.1:<port>`` serving ``folder`` from a thread of this process (``http.server``)."""
    import threading
    from functools import partial
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(Quiet, directory=str(folder)))
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/gaussianad-bench-loader"))
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--batches", type=int, default=24, help="batches timed per pipeline measurement")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    shard_dir = _shards(args.work, args.scenes, args.samples)
    urls = tuple(str(p) for p in sorted(shard_dir.glob("*.tar")))
    jpegs = _jpegs(shard_dir)
    results = []
    server = contextlib.ExitStack()
    base = server.enter_context(_http_server(shard_dir))
    http_urls = resolve_data_source(manifest=f"{base}/manifest.json").urls
    for name in args.models:
        size = MODELS[name]
        reduce = choose_reduce(1600, size[1], 1.1)
        for w in args.workers:
            pipe = _pipeline_rate(urls, size, w, args.batches, expand=False)
            http = _pipeline_rate(http_urls, size, w, args.batches, expand=False)  # right after: same load
            seconds = max(args.batches / max(pipe, 1e-9), 3.0)
            dec = _decode_rate(jpegs, reduce, w, seconds)
            dec_resize = _decode_rate(jpegs, reduce, w, seconds, out_size=(size[1], size[0]))
            cpu_batch = _pipeline_rate(urls, size, w, args.batches, expand=True)
            dec_w = -(-1600 // reduce)
            transfer = _transfer_rate((6, -(-900 // reduce), dec_w, 3), w, 4 * args.batches)
            results.append({"model_input": f"{size[0]}x{size[1]}", "preset": name, "jpeg_reduce": reduce,
                            "workers": w, "decode_samples_per_s": round(dec, 2),
                            "decode_resize_samples_per_s": round(dec_resize, 2),
                            "pipeline_samples_per_s": round(pipe, 2), "overhead": round(1 - pipe / dec, 3),
                            "overhead_vs_decode_resize": round(1 - pipe / dec_resize, 3),
                            "pipeline_with_cpu_expansion_samples_per_s": round(cpu_batch, 2),
                            "transfer_only_samples_per_s": round(transfer, 2),
                            "pipeline_http_samples_per_s": round(http, 2), "http_vs_local": round(http / pipe, 3)})
    server.close()
    real = (REALDATA / "nuscenes-keyframe").is_dir()
    print(json.dumps({"benchmark": "loader",
                      "images": "6 x 1600x900 JPEG per sample (" + ("real nuScenes photos" if real else "synthetic") + ")",
                      "grid": list(DEFAULT_GRID.shape),
                      "cpu_count": mp.cpu_count(), "results": results}, indent=1))


if __name__ == "__main__":
    main()
