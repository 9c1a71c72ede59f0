"""The streaming training pipeline: webdataset shards -> typed, pinned :class:`model.batch.Batch`.

Two modes, both infinite streams (the trainer runs for a step budget, so every DDP rank takes the
same number of steps whatever the shard sizes):

**Random** (default), inside every DataLoader worker::

    shard list --split_by_node--> this rank's shards --split_by_worker--> this worker's shards
      -> resampled with replacement (seeded) -> tar samples -> shuffle buffer (seeded)
      -> [skip: resume replay, before any decoding] -> decode_sample -> OpenCV JPEG decode (DCT-reduced
         when the model input is small) -> resize / crop / flip with intrinsics and projections updated
      -> collate into a Batch (in the worker) -> pinned memory (DataLoader pin thread)

**Scene-sequential** (``scene_sequential``): each batch slot of each rank is its own stream that
reads whole shards in order, so it walks every scene keyframe by keyframe, as the temporal encoder
needs; shard order is reshuffled (seeded) each pass. Workers own disjoint slots and yield single
samples in a fixed round-robin, the training process collates them, so slot ``b`` of every batch is
always the same stream.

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
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from model.augment import (
    ImageAug,
    apply_image_aug,
    centre_image_aug,
    projection_from,
    resize_affine,
    sample_image_aug,
)
from model.batch import Batch, Supervision
from shards.manifest import MANIFEST_JSON, ShardManifest
from shards.reader import REDUCE_FLAGS, decode_images, decode_sample
from shards.sample import ShardSample
from shards.schema import SUPPORTED_SCHEMA_VERSIONS

__all__ = ["StreamConfig", "TrainSample", "ShardStream", "prepare_sample", "collate", "build_loader",
           "choose_reduce", "slot_shards", "DataSource", "resolve_data_source", "IMAGENET_MEAN", "IMAGENET_STD",
           "NUM_FUTURE"]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32) * 255.0
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32) * 255.0
NUM_FUTURE = 6
_HISTORY = 4
_MAP_POINTS = 20
_FLOW_DT = 0.5  # the label store's flow is metres per keyframe interval (0.5 s); the batch wants m/s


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
        augment, aug_scale, aug_flip: image augmentation (see :func:`model.augment.sample_image_aug`);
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
class TrainSample:
    """One sample ready to collate: the Batch fields without the batch axis (numpy), see :mod:`model.batch`."""

    images: np.ndarray
    img_from_ego: np.ndarray
    intrinsics: np.ndarray
    ego_from_cam: np.ndarray
    prev_ego_from_ego: np.ndarray
    is_first: bool
    occ_semantics: np.ndarray
    mask_camera: np.ndarray
    flow: np.ndarray
    future_semantics: np.ndarray
    future_valid: np.ndarray
    future_ego_from_ego: np.ndarray
    gt_boxes: np.ndarray
    gt_velocity: np.ndarray
    gt_labels: np.ndarray
    gt_future: np.ndarray
    gt_future_mask: np.ndarray
    map_polylines: np.ndarray
    map_labels: np.ndarray
    ego_future: np.ndarray
    ego_future_mask: np.ndarray
    ego_history: np.ndarray
    ego_history_mask: np.ndarray
    command: int
    supervision: tuple[bool, ...]
    token: str
    scene: str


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
    """

    urls: tuple[str, ...]
    schema_version: int
    grid: Optional[GridSpec]
    description: str
    source_dataroot: str = ""
    source_version: str = ""

    def to_dict(self) -> dict:
        return {"urls": list(self.urls), "schema_version": self.schema_version,
                "grid": self.grid.to_dict() if self.grid is not None else None, "description": self.description,
                "source_dataroot": self.source_dataroot, "source_version": self.source_version}


def resolve_data_source(shards: Optional[str] = None, manifest: Optional[str] = None,
                        split: Optional[str] = None) -> DataSource:
    """Shards from a URL / brace pattern (``S/train-{000000..000123}.tar``) or from a manifest.

    With a pattern, a ``manifest.json`` in the shards' folder (when there is one) supplies the
    grid and schema version; without one, the first sample's ``meta.json`` gives the version.

    Raises:
        DataError: neither or both given, no shard matches, a listed shard is missing, or the
            schema version is one this code does not read.
    """
    import webdataset as wds

    if (shards is None) == (manifest is None):
        raise DataError("give exactly one of --shards and --manifest", kind="bad_arguments")
    if manifest is not None:
        man = ShardManifest.load(manifest)
        folder = Path(manifest) if Path(manifest).is_dir() else Path(manifest).parent
        splits = [man.split(split)] if split else list(man.splits)
        urls = tuple(str(folder / sh.name) for sp in splits for sh in sp.shards)
        version, grid, desc = man.schema_version, man.grid, str(manifest)
    else:
        urls = tuple(wds.shardlists.expand_urls(shards))
        desc = shards
        _check_exist(urls, desc)
        beside = Path(urls[0]).parent / MANIFEST_JSON if "://" not in urls[0] else None
        man = ShardManifest.load(beside) if beside is not None and beside.is_file() else None
        version = man.schema_version if man is not None else _first_schema_version(urls)
        grid = man.grid if man is not None else None
    _check_exist(urls, desc)
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        raise DataError(f"shards have schema version {version}, this code reads {SUPPORTED_SCHEMA_VERSIONS}", desc,
                        kind="unknown_schema")
    source = man.source if man is not None else None
    return DataSource(urls, int(version), grid, desc, source.dataroot if source else "", source.version if source else "")


def _check_exist(urls: Sequence[str], desc: str) -> None:
    if not urls:
        raise DataError("no shards to read", desc, kind="missing_shards")
    for u in urls:
        if "://" not in u and not u.startswith("pipe:") and not Path(u).is_file():
            raise DataError("shard file does not exist", u, kind="missing_shards")


def _first_schema_version(urls: Sequence[str]) -> int:
    import json

    for raw in _tar_samples(iter([{"url": urls[0]}])):
        try:
            return int(json.loads(bytes(raw["meta.json"]))["schema_version"])
        except (KeyError, ValueError, TypeError):
            raise DataError("first sample has no readable meta.json", urls[0], str(raw.get("__key__")),
                            kind="corrupt_shard") from None
    raise DataError("shard holds no sample", urls[0], kind="corrupt_shard")


def choose_reduce(in_width: int, out_width: int, max_scale: float) -> int:
    """Largest JPEG DCT reduction (1, 2, 4, 8) that still leaves at least the pixels the resize needs.

    Args:
        in_width: stored JPEG width, pixels.
        out_width: model input width, pixels.
        max_scale: the largest augmentation factor relative to fitting the width.
    """
    need = out_width * max_scale
    return max(r for r in REDUCE_FLAGS if r == 1 or in_width / r >= need)


def _padded(arr: Optional[np.ndarray], shape: tuple[int, ...], dtype, fill=0) -> np.ndarray:
    out = np.full(shape, fill, dtype)
    if arr is not None:
        n = min(len(arr), shape[0])
        out[:n] = arr[:n]
    return out


def prepare_sample(sample: ShardSample, image_size: tuple[int, int], rng: Optional[np.random.Generator],
                   aug_scale: tuple[float, float] = (1.0, 1.0), aug_flip: float = 0.0,
                   sequential: bool = True, grid: GridSpec = DEFAULT_GRID) -> TrainSample:
    """Decode, augment and convert one shard sample.

    Args:
        sample: from :func:`shards.reader.decode_sample` (JPEGs not decoded yet).
        image_size: ``(H, W)`` model input.
        rng: augmentation generator; None applies the deterministic evaluation transform.
        aug_scale, aug_flip: see :func:`model.augment.sample_image_aug`.
        sequential: keep the sample's ``is_first`` (scene order); False sets it (no temporal context).
        grid: label grid, for the shapes of absent label groups.
    Returns:
        The sample with every Batch field filled (absent label groups get neutral values and their
        supervision flags are False).
    """
    out_h, out_w = image_size
    calib = sample.calib
    present = [i for i in range(len(CAMERA_CHANNELS)) if calib.camera_present[i]]
    if not present:
        raise DataError("sample has no camera image", sample.meta.url or None, sample.meta.token, kind="missing_image")
    orig = (int(calib.image_size[present[0], 0]), int(calib.image_size[present[0], 1]))
    reduce = choose_reduce(orig[0], out_w, aug_scale[1] if rng is not None else 1.0)
    decoded = decode_images(sample, reduce)
    dec_h, dec_w = decoded.images.shape[1:3]
    # Original pixels -> decoded pixels, in the pixel-centre convention of model.augment.
    to_decoded = resize_affine(dec_w / orig[0], dec_h / orig[1])
    c = len(CAMERA_CHANNELS)
    images = np.zeros((c, 3, out_h, out_w), np.float32)
    intrinsics = np.zeros((c, 3, 3), np.float64)
    img_from_ego = np.zeros((c, 4, 4), np.float64)
    for i in present:
        aug: ImageAug = (sample_image_aug(rng, (dec_w, dec_h), (out_w, out_h), aug_scale, aug_flip)
                         if rng is not None else centre_image_aug((dec_w, dec_h), (out_w, out_h)))
        pixels = apply_image_aug(decoded.images[i], aug)
        images[i] = ((pixels.astype(np.float32) - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)
        intrinsics[i] = aug.affine((dec_w, dec_h)) @ to_decoded @ calib.intrinsics[i]
        img_from_ego[i] = projection_from(intrinsics[i], calib.ego_from_cam[i])

    shape = grid.shape
    occ = sample.occupancy
    fut = sample.future
    ego = sample.ego
    ag = sample.agents
    mp = sample.map
    if ag is not None:
        labels = ag.det_label.astype(np.int64)
        boxes = ag.boxes.astype(np.float32)
        velocity = np.nan_to_num(ag.velocity.astype(np.float32))  # unknown velocity -> 0 (no mask in the batch)
        future = ag.future.astype(np.float32)
        future_mask = ag.future_valid.astype(bool)
    else:
        labels = np.zeros(0, np.int64)
        boxes, velocity = np.zeros((0, 7), np.float32), np.zeros((0, 2), np.float32)
        future, future_mask = np.zeros((0, 6, 2), np.float32), np.zeros((0, 6), bool)
    if future.shape[1] != 6:
        future = _padded(future.transpose(1, 0, 2), (6, len(labels), 2), np.float32).transpose(1, 0, 2)
        future_mask = _padded(future_mask.T, (6, len(labels)), bool).T
    fut_valid = _padded(fut.future_valid.astype(bool) if fut is not None else None, (NUM_FUTURE,), bool)
    eye = np.eye(4, dtype=np.float32)
    fut_pose = np.tile(eye, (NUM_FUTURE, 1, 1))
    fut_sem = np.zeros((NUM_FUTURE, *shape), np.int64)
    if fut is not None:
        n = min(len(fut.future_valid), NUM_FUTURE)
        fut_pose[:n] = fut.future_ego_from_ego[:n]
        fut_sem[:n] = fut.future_semantics[:n]
    return TrainSample(
        images=images, img_from_ego=img_from_ego.astype(np.float32), intrinsics=intrinsics.astype(np.float32),
        ego_from_cam=calib.ego_from_cam.astype(np.float32), prev_ego_from_ego=calib.prev_ego_from_ego.astype(np.float32),
        is_first=bool(sample.meta.is_first) if sequential else True,
        occ_semantics=(occ.semantics.astype(np.int64) if occ is not None else np.zeros(shape, np.int64)),
        mask_camera=(occ.mask_camera.astype(bool) if occ is not None and occ.mask_camera is not None
                     else np.ones(shape, bool)),
        flow=(occ.flow.astype(np.float32) / _FLOW_DT if occ is not None and occ.flow is not None
              else np.zeros((*shape, 3), np.float32)),
        future_semantics=fut_sem, future_valid=fut_valid, future_ego_from_ego=fut_pose,
        gt_boxes=boxes, gt_velocity=velocity, gt_labels=labels, gt_future=future, gt_future_mask=future_mask,
        map_polylines=(mp.polylines.astype(np.float32) if mp is not None else np.zeros((0, _MAP_POINTS, 2), np.float32)),
        map_labels=(mp.labels.astype(np.int64) if mp is not None else np.zeros(0, np.int64)),
        ego_future=_padded(ego.ego_future if ego is not None else None, (6, 3), np.float32),
        ego_future_mask=_padded(ego.ego_future_valid.astype(bool) if ego is not None else None, (6,), bool),
        ego_history=_padded(ego.ego_history if ego is not None else None, (_HISTORY, 3), np.float32),
        ego_history_mask=_padded(ego.ego_history_valid.astype(bool) if ego is not None else None, (_HISTORY,), bool),
        command=int(ego.command) if ego is not None else 2,
        supervision=sample.supervision.as_tuple(), token=sample.meta.token, scene=sample.meta.scene,
    )


def collate(samples: Sequence[TrainSample]) -> Batch:
    """Stack samples into a :class:`Batch`, padding boxes and map elements (``Nmax``, ``Mmax`` >= 1)."""
    b = len(samples)
    nmax = max([1, *(len(s.gt_labels) for s in samples)])
    mmax = max([1, *(len(s.map_labels) for s in samples)])

    def stack(name: str, dtype) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(getattr(s, name)) for s in samples]).astype(dtype, copy=False))

    gt_boxes = np.zeros((b, nmax, 7), np.float32)
    gt_velocity = np.zeros((b, nmax, 2), np.float32)
    gt_labels = np.full((b, nmax), -1, np.int64)
    gt_future = np.zeros((b, nmax, 6, 2), np.float32)
    gt_future_mask = np.zeros((b, nmax, 6), bool)
    map_polylines = np.zeros((b, mmax, _MAP_POINTS, 2), np.float32)
    map_labels = np.full((b, mmax), -1, np.int64)
    for i, s in enumerate(samples):
        n, m = len(s.gt_labels), len(s.map_labels)
        gt_boxes[i, :n], gt_velocity[i, :n], gt_labels[i, :n] = s.gt_boxes, s.gt_velocity, s.gt_labels
        gt_future[i, :n], gt_future_mask[i, :n] = s.gt_future, s.gt_future_mask
        map_polylines[i, :m], map_labels[i, :m] = s.map_polylines, s.map_labels
    flags = np.array([s.supervision for s in samples], bool).reshape(b, len(SUPERVISION_FLAGS))
    return Batch(
        images=stack("images", np.float32), img_from_ego=stack("img_from_ego", np.float32),
        intrinsics=stack("intrinsics", np.float32), ego_from_cam=stack("ego_from_cam", np.float32),
        prev_ego_from_ego=stack("prev_ego_from_ego", np.float32),
        is_first=torch.tensor([s.is_first for s in samples], dtype=torch.bool),
        occ_semantics=stack("occ_semantics", np.int64), mask_camera=stack("mask_camera", bool),
        flow=stack("flow", np.float32), future_semantics=stack("future_semantics", np.int64),
        future_valid=stack("future_valid", bool), future_ego_from_ego=stack("future_ego_from_ego", np.float32),
        gt_boxes=torch.from_numpy(gt_boxes), gt_velocity=torch.from_numpy(gt_velocity),
        gt_labels=torch.from_numpy(gt_labels), gt_box_mask=torch.from_numpy(gt_labels >= 0),
        gt_future=torch.from_numpy(gt_future), gt_future_mask=torch.from_numpy(gt_future_mask),
        map_polylines=torch.from_numpy(map_polylines), map_labels=torch.from_numpy(map_labels),
        map_mask=torch.from_numpy(map_labels >= 0),
        ego_future=stack("ego_future", np.float32), ego_future_mask=stack("ego_future_mask", bool),
        ego_history=stack("ego_history", np.float32), ego_history_mask=stack("ego_history_mask", bool),
        command=torch.tensor([s.command for s in samples], dtype=torch.int64),
        supervision=Supervision(**{n: torch.from_numpy(flags[:, i].copy()) for i, n in enumerate(SUPERVISION_FLAGS)}),
        tokens=[s.token for s in samples], scenes=[s.scene for s in samples],
    )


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


def _raise_shard_error(exn: Exception) -> bool:
    if isinstance(exn, DataError):
        raise exn
    raise DataError(f"shard cannot be read ({type(exn).__name__}: {exn})", kind="corrupt_shard") from exn


def _tar_samples(shard_dicts: Iterator[dict]) -> Iterator[dict]:
    import webdataset as wds

    return wds.tarfile_to_samples(handler=_raise_shard_error)(shard_dicts)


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
    def _random(self, loader_worker: int, workers: int) -> Iterator[Batch]:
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

        raw: Iterator[dict] = _tar_samples(resampled())
        if cfg.shuffle_buffer > 0:
            import webdataset as wds

            raw = wds.shuffle(cfg.shuffle_buffer, initial=cfg.shuffle_buffer,
                              rng=random.Random(_seed(cfg, worker, 2)))(raw)
        # Batches this logical worker produced before the replay point.
        done = max(cfg.skip_batches - worker + workers - 1, 0) // workers
        skip = done * cfg.batch_size
        pending: list[TrainSample] = []
        for index, sample in enumerate(raw):
            if index < skip:
                continue
            rng = np.random.default_rng(_seed(cfg, worker, 3, index))
            pending.append(self._prepare(sample, rng, sequential=False))
            if len(pending) == cfg.batch_size:
                yield collate(pending)
                pending = []

    # -------------------------------------------------------------------------- sequential mode
    def _sequential(self, worker: int, workers: int) -> Iterator[TrainSample]:
        cfg = self.cfg
        slots = [b for b in range(cfg.batch_size) if b % workers == worker]
        streams = [self._scene_stream(b) for b in slots]
        for _ in count():
            for stream in streams:
                yield next(stream)

    def _scene_stream(self, slot: int) -> Iterator[TrainSample]:
        cfg = self.cfg
        # Batch slots split this rank's shards as workers do in random mode.
        mine = slot_shards(cfg.urls, cfg.rank, cfg.world_size, slot, cfg.batch_size)
        index = 0
        for epoch in count():
            order = list(mine)
            random.Random(_seed(cfg, slot, 4, epoch)).shuffle(order)
            for raw in _tar_samples(iter([{"url": u} for u in order])):
                if index >= cfg.skip_batches:
                    rng = np.random.default_rng(_seed(cfg, slot, 5, index))
                    yield self._prepare(raw, rng, sequential=True)
                index += 1

    def _prepare(self, raw: dict, rng: np.random.Generator, sequential: bool) -> TrainSample:
        cfg = self.cfg
        sample = decode_sample(raw, cfg.grid, cfg.check_crc)
        return prepare_sample(sample, cfg.image_size, rng if cfg.augment else None, cfg.aug_scale, cfg.aug_flip,
                              sequential=sequential, grid=cfg.grid)


def build_loader(cfg: StreamConfig) -> Iterator[Batch]:
    """An endless iterator of Batches for this rank (pinned when ``cfg.pin_memory``).

    Move each batch with ``batch.to(device, non_blocking=True)``.
    """
    workers = cfg.effective_workers
    sequential = cfg.scene_sequential
    loader = DataLoader(ShardStream(cfg), batch_size=None, num_workers=workers,
                        pin_memory=cfg.pin_memory and not sequential,
                        prefetch_factor=(2 * cfg.batch_size if sequential else 2) if workers > 0 else None,
                        persistent_workers=False)
    if not sequential:
        yield from loader
        return
    pending: list[TrainSample] = []
    for sample in loader:
        pending.append(sample)
        if len(pending) == cfg.batch_size:
            batch = collate(pending)
            yield batch.pin_memory() if cfg.pin_memory else batch
            pending = []
