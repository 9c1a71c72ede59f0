"""The streaming training pipeline: webdataset shards -> pinned batches -> :class:`model.data.batch.Batch` on the device.

Two modes, both infinite streams (the trainer runs for a step budget, so every DDP rank takes the
same number of steps whatever the shard sizes):

**Random** (``StreamConfig``'s default; the trainer uses it only with ``train.scene_sequential=false``,
which needs ``model.temporal.history_frames=0``), inside every DataLoader worker::

    shard list --split_by_node--> this rank's shards --split_by_worker--> this worker's shards
      -> resampled with replacement (seeded) -> tar samples -> shuffle buffer (seeded)
      -> [skip: resume replay, before any decoding] -> decode_sample -> OpenCV JPEG decode (DCT-reduced
         when the model input is small) -> resize / crop / flip with intrinsics and projections updated
      -> pack into a PackedBatch (in the worker; uint8 images and grids, see model.data.packed)
      -> pinned memory (DataLoader pin thread) -> .to(device, non_blocking=True) expands it into a Batch

**Scene-sequential** (``scene_sequential``; the trainer's default): each batch slot of each rank is its own stream that
reads whole shards in order, so it walks every scene keyframe by keyframe, as the temporal encoder
needs; shard order is reshuffled (seeded) each pass. Workers own disjoint slots and yield single
one-sample packed batches in a fixed round-robin, the training process joins them, so slot ``b`` of
every batch is always the same stream.

Shards are local paths or URLs: every stream reads them through :func:`shards.streaming.tar_samples`,
which streams a remote shard (read ahead in a thread, the next shard while the current one is
decoded) and reads it again from its start after a dropped connection, passing over the samples it
already yielded, so the stream, and every rank's step count, are those of a clean read.

When there are fewer shards than stream slots (ranks x workers, or ranks x batch slots), the shard
list is repeated so that no slot is empty (an empty slot would hang DDP); slots then share shards.

Determinism: every random choice (shard resampling, shuffle buffer, augmentation) comes from a
generator seeded by ``(seed, rank, worker or slot, reseed, sample position)``. Replaying the stream
for a resumed run (``skip``) drops already consumed samples before decoding them, so the resumed
run sees exactly the samples, and the same augmentations, that the uninterrupted run would have.

In random mode consecutive batches do not continue scenes, so ``is_first`` is set for every sample
(the temporal encoder starts fresh); in scene-sequential mode it comes from the sample.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import count
from pathlib import Path
from typing import Optional

import numpy as np
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID, GridSpec
from model.data.packed import PackedBatch, concat_packed, pack_samples
from shards.manifest import MANIFEST_JSON, ShardManifest
from shards.reader import decode_sample
from shards.remote import is_url, join, manifest_location, parent, redact
from shards.schema import SUPPORTED_SCHEMA_VERSIONS
from shards.streaming import tar_samples

__all__ = ["StreamConfig", "ShardStream", "build_loader", "slot_shards", "DataSource", "resolve_data_source"]

@dataclass(frozen=True)
class StreamConfig:
    """What the pipeline needs.

    Attributes:
        urls: shard URLs or paths (already expanded).
        batch_size: samples per batch of this rank.
        num_workers: DataLoader workers (0: read in the calling process).
        image_size: ``(H, W)`` model input, pixels.
        grid: label grid of the shards (checks occupancy shapes).
        shuffle_buffer: samples per worker's shuffle buffer (random mode; 0 keeps stream order).
        scene_sequential: see the module docstring.
        augment, aug_scale, aug_flip: image augmentation (see :func:`model.data.augment.sample_image_aug`);
            without ``augment`` every image gets the deterministic fit-width, keep-bottom transform.
        seed: base seed; reseed: mixed into every seed (a fresh stream on resume with ``reseed``).
        skip_batches: batches of this rank already consumed (stream replay on resume).
        rank, world_size: this rank and the number of ranks.
        pin_memory: pin batches (only useful when training on CUDA).
        check_crc: verify member checksums while decoding (cheap, catches damaged bytes).
    """

    urls: tuple[str, ...]
    batch_size: int
    num_workers: int
    image_size: tuple[int, int]
    grid: GridSpec = DEFAULT_GRID
    shuffle_buffer: int = 64
    scene_sequential: bool = False
    augment: bool = True
    aug_scale: tuple[float, float] = (1.0, 1.1)
    aug_flip: float = 0.5
    seed: int = 0
    reseed: int = 0
    skip_batches: int = 0
    rank: int = 0
    world_size: int = 1
    pin_memory: bool = False
    check_crc: bool = True

    def __post_init__(self) -> None:
        if not self.urls:
            raise ValueError("the training stream needs at least one shard")
        if self.batch_size < 1 or self.num_workers < 0:
            raise ValueError(f"batch_size must be >= 1 and num_workers >= 0, got {self.batch_size}, {self.num_workers}")

    @property
    def effective_workers(self) -> int:
        """Workers actually used: in scene-sequential mode a divisor of ``batch_size`` (slots split evenly)."""
        if not self.scene_sequential or self.num_workers <= 1:
            return self.num_workers
        return max(w for w in range(1, self.num_workers + 1) if self.batch_size % w == 0)


@dataclass(frozen=True)
class DataSource:
    """The shards a run reads.

    Attributes:
        urls: every shard, expanded (brace patterns resolved), in order.
        schema_version: their sample layout.
        grid: their label grid (from the manifest; None when no manifest was found).
        description: what the user gave (a pattern or a manifest path), for logs and checkpoints.
        source_dataroot, source_version: the dataroot the shards were made from, as the manifest
            records it ("" without a manifest).
        manifest: the manifest the shards were found in or beside, a path or a URL ("" without one).
    """

    urls: tuple[str, ...]
    schema_version: int
    grid: Optional[GridSpec]
    description: str
    source_dataroot: str = ""
    source_version: str = ""
    manifest: str = ""

    def to_dict(self) -> dict:
        """JSON values for ``config.json`` and checkpoints; URLs without their credentials."""
        return {"urls": [redact(u) for u in self.urls], "schema_version": self.schema_version,
                "grid": self.grid.to_dict() if self.grid is not None else None,
                "description": redact(self.description), "source_dataroot": self.source_dataroot,
                "source_version": self.source_version, "manifest": redact(self.manifest)}

    @classmethod
    def from_dict(cls, d: dict) -> DataSource:
        """The data source a run recorded (:meth:`to_dict`, ``RUN/config.json``'s ``data``).

        Raises:
            ValueError: a record without ``urls`` or ``schema_version``.
        """
        try:
            urls, version = tuple(str(u) for u in d["urls"]), int(d["schema_version"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"the recorded data source has no valid {exc}") from None
        grid = GridSpec.from_dict(d["grid"]) if d.get("grid") else None
        return cls(urls, version, grid, str(d.get("description", "")), str(d.get("source_dataroot", "")),
                   str(d.get("source_version", "")), str(d.get("manifest", "")))


def resolve_data_source(shards: Optional[str] = None, manifest: Optional[str] = None,
                        split: Optional[str] = None) -> DataSource:
    """Shards from a URL / brace pattern (``S/train-{000000..000123}.tar``) or from a manifest.

    ``manifest`` is a ``manifest.json`` or its folder, on disk or at a URL (``http(s)://`` always, the
    fsspec protocols with the ``remote`` extra: :mod:`shards.remote`); its shards are resolved
    relative to it, and remote ones are streamed (:mod:`shards.streaming`). With a pattern, a ``manifest.json`` in the shards' folder (when there is one) supplies the
    grid and schema version; without one, the first sample's ``meta.json`` gives the version.

    Raises:
        DataError: neither or both given, no shard matches, a listed shard is missing, or the
            schema version is one this code does not read.
    """
    import webdataset as wds

    if (shards is None) == (manifest is None):
        raise DataError("give exactly one of --shards and --manifest", kind="bad_arguments")
    if manifest is not None:
        found = manifest_location(manifest, MANIFEST_JSON)
        man = ShardManifest.load(found)
        splits = [man.split(split)] if split else list(man.splits)
        urls = tuple(join(parent(found), sh.name) for sp in splits for sh in sp.shards)
        version, grid, desc = man.schema_version, man.grid, redact(manifest)
        _check_exist(urls, desc)
    else:
        urls = tuple(wds.shardlists.expand_urls(shards))
        desc = redact(shards)
        _check_exist(urls, desc)
        beside = Path(urls[0]).parent / MANIFEST_JSON if not is_url(urls[0]) else None
        found = str(beside) if beside is not None and beside.is_file() else ""
        man = ShardManifest.load(found) if found else None
        version = man.schema_version if man is not None else _first_schema_version(urls)
        grid = man.grid if man is not None else None
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        raise DataError(f"shards have schema version {version}, this code reads {SUPPORTED_SCHEMA_VERSIONS}",
                        desc, kind="unknown_schema")
    source = man.source if man is not None else None
    return DataSource(urls, int(version), grid, desc, source.dataroot if source else "",
                      source.version if source else "", found)


def _check_exist(urls: Sequence[str], desc: str) -> None:
    if not urls:
        raise DataError("no shards to read", desc, kind="missing_shards")
    for u in urls:
        if not is_url(u) and not u.startswith("pipe:") and not Path(u).is_file():
            raise DataError("shard file does not exist", u, kind="missing_shards")


def _first_schema_version(urls: Sequence[str]) -> int:
    import json

    for raw in tar_samples(iter([{"url": urls[0]}])):
        try:
            return int(json.loads(bytes(raw["meta.json"]))["schema_version"])
        except (KeyError, ValueError, TypeError):
            raise DataError("first sample has no readable meta.json", urls[0], str(raw.get("__key__")),
                            kind="corrupt_shard") from None
    raise DataError("shard holds no sample", urls[0], kind="corrupt_shard")


def slot_shards(urls: Sequence[str], rank: int, world_size: int, worker: int, num_workers: int) -> list[str]:
    """This (rank, worker)'s shards: webdataset's ``split_by_node`` then ``split_by_worker``.

    The list is first repeated until every (rank, worker) slot gets at least one shard.
    """
    import webdataset as wds

    slots = world_size * max(num_workers, 1)
    cycled = list(urls) * math.ceil(slots / len(urls))
    ranked = list(_with_rank(lambda: wds.split_by_node(iter(cycled)), rank, world_size))
    return list(_with_worker(lambda: wds.split_by_worker(iter(ranked)), worker, num_workers))


def _with_rank(make, rank: int, world_size: int):
    """Run a webdataset splitter with this rank's identity (it reads RANK / WORLD_SIZE)."""
    return _with_env(make, {"RANK": str(rank), "WORLD_SIZE": str(world_size)})


def _with_worker(make, worker: int, num_workers: int):
    return _with_env(make, {"WORKER": str(worker), "NUM_WORKERS": str(max(num_workers, 1))})


def _with_env(make, values: dict[str, str]):
    import os

    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        return list(make())
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _seed(cfg: StreamConfig, *parts: int) -> int:
    return int(np.random.SeedSequence([cfg.seed, cfg.reseed, cfg.rank, *parts]).generate_state(1)[0])


class ShardStream(IterableDataset):
    """The per-worker stream (see the module docstring); yields Batches (random) or TrainSamples (sequential)."""

    def __init__(self, cfg: StreamConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        if self.cfg.scene_sequential:
            return self._sequential(worker, workers)
        return self._random(worker, workers)

    # ------------------------------------------------------------------------------ random mode
    def _random(self, loader_worker: int, workers: int) -> Iterator[PackedBatch]:
        cfg = self.cfg
        # The DataLoader takes batch j from its worker j % workers, starting at worker 0. A replayed
        # stream starts at global batch skip_batches, so worker w plays the part ("logical worker")
        # that produced batch skip_batches + w, w + workers, ... in the original run.
        worker = (loader_worker + cfg.skip_batches) % workers
        mine = slot_shards(cfg.urls, cfg.rank, cfg.world_size, worker, workers)
        shard_rng = random.Random(_seed(cfg, worker, 1))

        def resampled() -> Iterator[dict]:
            while True:
                yield {"url": shard_rng.choice(mine)}

        stream: Iterator[dict] = tar_samples(resampled())
        if cfg.shuffle_buffer > 0:
            import webdataset as wds

            stream = wds.shuffle(cfg.shuffle_buffer, initial=cfg.shuffle_buffer,
                              rng=random.Random(_seed(cfg, worker, 2)))(stream)
        # Batches this logical worker produced before the replay point.
        done = max(cfg.skip_batches - worker + workers - 1, 0) // workers
        skip = done * cfg.batch_size
        pending: list = []
        rngs: list[np.random.Generator] = []
        for index, raw in enumerate(stream):
            if index < skip:
                continue
            pending.append(decode_sample(raw, cfg.grid, cfg.check_crc))
            rngs.append(np.random.default_rng(_seed(cfg, worker, 3, index)))
            if len(pending) == cfg.batch_size:
                yield self._pack(pending, rngs, sequential=False)
                pending, rngs = [], []

    # -------------------------------------------------------------------------- sequential mode
    def _sequential(self, worker: int, workers: int) -> Iterator[PackedBatch]:
        cfg = self.cfg
        slots = [b for b in range(cfg.batch_size) if b % workers == worker]
        streams = [self._scene_stream(b) for b in slots]
        for _ in count():
            for stream in streams:
                yield next(stream)

    def _scene_stream(self, slot: int) -> Iterator[PackedBatch]:
        cfg = self.cfg
        # Batch slots split this rank's shards as workers do in random mode.
        mine = slot_shards(cfg.urls, cfg.rank, cfg.world_size, slot, cfg.batch_size)
        index = 0
        for epoch in count():
            order = list(mine)
            random.Random(_seed(cfg, slot, 4, epoch)).shuffle(order)
            for raw in tar_samples(iter([{"url": u} for u in order])):
                if index >= cfg.skip_batches:
                    rng = np.random.default_rng(_seed(cfg, slot, 5, index))
                    yield self._pack([decode_sample(raw, cfg.grid, cfg.check_crc)], [rng], sequential=True)
                index += 1

    def _pack(self, samples: list, rngs: list, sequential: bool) -> PackedBatch:
        cfg = self.cfg
        return pack_samples(samples, cfg.image_size, rngs if cfg.augment else None, cfg.aug_scale, cfg.aug_flip,
                            sequential=sequential, grid=cfg.grid)


def _keep_freed_memory(_worker: int = 0) -> None:
    """Ask glibc to keep freed large blocks for reuse instead of unmapping them.

    Every sample allocates tens of MB (decoded JPEGs, label arrays); by default each large block is
    a fresh ``mmap`` whose pages fault in again on first touch, which costs about as much as the
    copy itself. Raising the mmap and trim thresholds turns that into plain reuse. A no-op where
    the C library has no ``mallopt``.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 31)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


def build_loader(cfg: StreamConfig) -> Iterator[PackedBatch]:
    """An endless iterator of this rank's batches, packed (see :mod:`model.data.packed`) and pinned when asked.

    Use each as ``batch = packed.to(device, non_blocking=True)``, which gives the model's
    :class:`~model.data.batch.Batch`.
    """
    workers = cfg.effective_workers
    sequential = cfg.scene_sequential
    loader = DataLoader(ShardStream(cfg), batch_size=None, num_workers=workers,
                        pin_memory=cfg.pin_memory and not sequential,
                        prefetch_factor=(2 * cfg.batch_size if sequential else 2) if workers > 0 else None,
                        persistent_workers=False, worker_init_fn=_keep_freed_memory if workers > 0 else None)
    if not sequential:
        yield from loader
        return
    pending: list[PackedBatch] = []
    for part in loader:
        pending.append(part)
        if len(pending) == cfg.batch_size:
            batch = concat_packed(pending)
            yield batch.pin_memory() if cfg.pin_memory else batch
            pending = []
