"""The compact form a batch travels in, from loader worker to device, and its expansion into a Batch.

The training batch contract (:mod:`model.data.batch`) holds ImageNet-normalised float32 images and int64
label grids: about 100 MB per sample at the paper's input (six 1600 x 896 images) and 40 MB of grids
on the default 200 x 200 x 16 grid. Producing, copying between processes and pinning that much is
what would dominate the loader. So the workers build a :class:`PackedBatch` with the same fields in
their stored form: the decoded JPEGs as uint8 BGR at decode size plus, per image, the pixel map of
its augmentation; grids as uint8; flow as float16 (the label store's metres per 0.5 s).
``PackedBatch.to(device, non_blocking=True)`` moves those bytes (pinned first by the DataLoader) and
expands them *on the device* into the :class:`Batch` the model consumes: the resize / crop / flip
warp (:func:`model.data.augment.warp_images`), RGB order, normalisation, int64 grids, flow in m/s. On a
GPU that costs next to nothing; on CPU it is the same work the workers would otherwise have done.

:func:`pack_samples` turns decoded shard samples into a PackedBatch: OpenCV JPEG decode (DCT-reduced
when the model input is small), the augmentation drawn and its pixel map applied to the intrinsics
and ``img_from_ego`` (so they describe the images the model will see), neutral values for absent
label groups (their supervision flags say so), boxes, map elements and depth points padded to
``Nmax`` / ``Mmax`` / ``Pmax`` >= 1; depth points are mapped into the model images by each camera's
stored -> model pixel map, the same one the intrinsics get.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.horizons import FUTURE_STEPS, HISTORY_STEPS
from datatools.label_groups import MAP_POINTS
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from model.data.augment import (
    ImageAug,
    centre_image_aug,
    projection_from,
    resize_affine,
    sample_image_aug,
    warp_images,
)
from model.data.batch import Batch, Supervision
from shards.reader import REDUCE_FLAGS
from shards.sample import (
    Agents,
    Calibration,
    CameraDepth,
    EgoMotion,
    FutureOccupancy,
    MapElements,
    Occupancy,
    ShardSample,
)

__all__ = ["PackedBatch", "pack_samples", "concat_packed", "choose_reduce", "IMAGENET_MEAN", "IMAGENET_STD",
           "FLOW_DT"]

IMAGENET_MEAN = (0.485 * 255.0, 0.456 * 255.0, 0.406 * 255.0)
IMAGENET_STD = (0.229 * 255.0, 0.224 * 255.0, 0.225 * 255.0)
FLOW_DT = 0.5
"""The label store's flow is metres per keyframe interval (0.5 s); the batch's is m/s."""
_SHARED_MIN_BYTES = 1 << 20
_PRESHRINK = 1.5  # decoded images wider than this times what the model needs are area-shrunk first


@dataclass(frozen=True)
class PackedBatch:
    """A batch in transit. Same fields as :class:`model.data.batch.Batch` except these:

    - ``images`` uint8 ``(B, C, Hd, Wd, 3)``: the decoded JPEGs, BGR, at decode size (zeros for an
      absent camera); ``image_warp`` float32 ``(B, C, 3, 3)``: decoded pixel -> model pixel map
      (resize, crop, flip); ``out_size``: the model input ``(H, W)``;
    - ``occ_semantics`` uint8 ``(B, X, Y, Z)``, ``future_semantics`` uint8 ``(B, F, X, Y, Z)``;
    - ``flow`` float16 ``(B, X, Y, Z, 3)`` metres per 0.5 s.

    ``intrinsics`` and ``img_from_ego`` already describe the warped model images. Everything else
    has the Batch's dtype and shape. :meth:`to` gives the Batch.
    """

    images: torch.Tensor
    image_warp: torch.Tensor
    img_from_ego: torch.Tensor
    intrinsics: torch.Tensor
    ego_from_cam: torch.Tensor
    ego_from_lidar: torch.Tensor
    prev_ego_from_ego: torch.Tensor
    is_first: torch.Tensor
    occ_semantics: torch.Tensor
    mask_camera: torch.Tensor
    flow: torch.Tensor
    future_semantics: torch.Tensor
    future_valid: torch.Tensor
    future_ego_from_ego: torch.Tensor
    gt_boxes: torch.Tensor
    gt_velocity: torch.Tensor
    gt_labels: torch.Tensor
    gt_box_mask: torch.Tensor
    gt_future: torch.Tensor
    gt_future_mask: torch.Tensor
    map_polylines: torch.Tensor
    map_labels: torch.Tensor
    map_mask: torch.Tensor
    ego_future: torch.Tensor
    ego_future_mask: torch.Tensor
    ego_history: torch.Tensor
    ego_history_mask: torch.Tensor
    ego_velocity: torch.Tensor
    command: torch.Tensor
    depth_points: torch.Tensor
    depth_camera: torch.Tensor
    depth_semantics: torch.Tensor
    supervision: Supervision
    tokens: list[str]
    scenes: list[str]
    prev_tokens: list[str]
    out_size: tuple[int, int]

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    def pin_memory(self) -> PackedBatch:
        """A copy in pinned host memory (the DataLoader's pin thread calls this)."""
        return PackedBatch(**{n: getattr(self, n).pin_memory() for n in _PACKED_TENSORS},
                           supervision=self.supervision.pin_memory(), tokens=list(self.tokens),
                           scenes=list(self.scenes), prev_tokens=list(self.prev_tokens), out_size=self.out_size)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """Move to ``device`` and expand there into the :class:`Batch` the model takes."""
        moved = {n: getattr(self, n).to(device, non_blocking=non_blocking) for n in _PACKED_TENSORS}
        b, c, hd, wd, _ = moved["images"].shape
        bgr = moved.pop("images").reshape(b * c, hd, wd, 3).permute(0, 3, 1, 2).float()
        warped = warp_images(bgr[:, [2, 1, 0]], moved.pop("image_warp").reshape(b * c, 3, 3), self.out_size)
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=warped.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=warped.device).view(1, 3, 1, 1)
        images = ((warped - mean) / std).reshape(b, c, 3, *self.out_size)
        moved.update(images=images, occ_semantics=moved["occ_semantics"].long(),
                     future_semantics=moved["future_semantics"].long(), flow=moved["flow"].float() / FLOW_DT)
        return Batch(**moved, supervision=self.supervision.to(device, non_blocking), tokens=list(self.tokens),
                     scenes=list(self.scenes), prev_tokens=list(self.prev_tokens))


_META_FIELDS = ("supervision", "tokens", "scenes", "prev_tokens", "out_size")
_PACKED_TENSORS = tuple(f.name for f in fields(PackedBatch) if f.name not in _META_FIELDS)
"""The PackedBatch fields that are tensors (pinned, moved and joined along the batch axis)."""


def choose_reduce(in_width: int, out_width: int, max_scale: float) -> int:
    """Largest JPEG DCT reduction (1, 2, 4, 8) that still leaves at least the pixels the resize needs.

    Args:
        in_width: stored JPEG width, pixels.
        out_width: model input width, pixels.
        max_scale: the largest augmentation factor relative to fitting the width.
    """
    need = out_width * max_scale
    return max(r for r in REDUCE_FLAGS if r == 1 or in_width / r >= need)


def _alloc(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor (every element is written by the caller). Inside a DataLoader worker
    the large ones live in shared memory from the start, so the transfer to the training process
    does not copy them again."""
    from torch.utils.data import get_worker_info

    t = torch.empty(shape, dtype=dtype)
    if get_worker_info() is None or t.numel() * t.element_size() < _SHARED_MIN_BYTES:
        return t
    return t.share_memory_()


def _fill(dst: np.ndarray, src: Optional[np.ndarray]) -> None:
    """Copy the leading part of ``src`` that fits into ``dst`` (the rest keeps its neutral value)."""
    if src is None:
        return
    n = min(len(src), len(dst))
    dst[:n] = src[:n]


def pack_samples(samples: Sequence[ShardSample], image_size: tuple[int, int],
                 rngs: Optional[Sequence[np.random.Generator]], aug_scale: tuple[float, float] = (1.0, 1.0),
                 aug_flip: float = 0.0, sequential: bool = True, grid: GridSpec = DEFAULT_GRID) -> PackedBatch:
    """Decode, augment and pack shard samples.

    Args:
        samples: from :func:`shards.reader.decode_sample` (JPEGs not decoded yet).
        image_size: ``(H, W)`` model input, pixels.
        rngs: one augmentation generator per sample; None applies the deterministic evaluation
            transform (fit the width, keep the bottom, no flip).
        aug_scale, aug_flip: see :func:`model.data.augment.sample_image_aug`.
        sequential: keep each sample's ``is_first`` (scene order); False sets it for all (no temporal context).
        grid: the label grid (shapes of absent label groups).
    Raises:
        DataError: a sample without any camera, or an undecodable JPEG (naming shard and sample).
    """
    decoded = [_decode(s, image_size, rngs[i] if rngs is not None else None, aug_scale, aug_flip)
               for i, s in enumerate(samples)]
    packed = _absent_labels(samples, decoded, image_size, grid, sequential)
    for i, (sample, cameras) in enumerate(zip(samples, decoded)):
        _put_cameras(packed, i, cameras, sample.calib)
        _put_occupancy(packed, i, sample.occupancy)
        _put_future(packed, i, sample.future)
        _put_agents(packed, i, sample.agents)
        _put_map(packed, i, sample.map)
        _put_ego(packed, i, sample.ego)
        _put_depth(packed, i, sample.depth, cameras, sample.calib)
    return dataclasses.replace(packed, gt_box_mask=packed.gt_labels >= 0, map_mask=packed.map_labels >= 0)


def _absent_labels(samples: Sequence[ShardSample], decoded: Sequence[_Decoded], image_size: tuple[int, int],
                   grid: GridSpec, sequential: bool) -> PackedBatch:
    """The batch's PackedBatch with every label group at its neutral value (what an absent group
    packs as: its supervision flag is off), the per-sample metadata and supervision filled in, and
    room for the images at the largest decode size, the most boxes and the most map elements of
    the batch (at least one each). The images and the per-sample grids are left uninitialised:
    :func:`_put_cameras` and :func:`_put_occupancy` write every element of them."""
    b, c, shape, f = len(samples), len(CAMERA_CHANNELS), grid.shape, FUTURE_STEPS
    hd = max(d.size[0] for d in decoded)
    wd = max(d.size[1] for d in decoded)
    n = max([1, *(len(s.agents.det_label) for s in samples if s.agents is not None)])
    m = max([1, *(len(s.map.labels) for s in samples if s.map is not None)])
    p = max([1, *(len(s.depth.camera) for s in samples if s.depth is not None)])
    flags = np.array([s.supervision.as_tuple() for s in samples], bool).reshape(b, len(SUPERVISION_FLAGS))

    def zeros(*dims: int, dtype=torch.float32) -> torch.Tensor:
        return torch.zeros(dims, dtype=dtype)

    def eyes(*dims: int, size: int) -> torch.Tensor:
        return torch.eye(size).repeat(*dims, 1, 1)

    def full(*dims: int, value: int) -> torch.Tensor:
        return torch.full(dims, value, dtype=torch.int64)

    return PackedBatch(
        images=_alloc((b, c, hd, wd, 3), torch.uint8), image_warp=eyes(b, c, size=3),
        img_from_ego=zeros(b, c, 4, 4), intrinsics=zeros(b, c, 3, 3), ego_from_cam=zeros(b, c, 4, 4),
        ego_from_lidar=zeros(b, 4, 4), prev_ego_from_ego=zeros(b, 4, 4),
        is_first=torch.tensor([bool(s.meta.is_first) or not sequential for s in samples], dtype=torch.bool),
        occ_semantics=_alloc((b, *shape), torch.uint8), mask_camera=_alloc((b, *shape), torch.bool),
        flow=_alloc((b, *shape, 3), torch.float16),
        future_semantics=_alloc((b, f, *shape), torch.uint8), future_valid=zeros(b, f, dtype=torch.bool),
        future_ego_from_ego=eyes(b, f, size=4),
        gt_boxes=zeros(b, n, 7), gt_velocity=zeros(b, n, 2), gt_labels=full(b, n, value=-1),
        gt_box_mask=zeros(b, n, dtype=torch.bool), gt_future=zeros(b, n, f, 2),
        gt_future_mask=zeros(b, n, f, dtype=torch.bool),
        map_polylines=zeros(b, m, MAP_POINTS, 2), map_labels=full(b, m, value=-1),
        map_mask=zeros(b, m, dtype=torch.bool),
        ego_future=zeros(b, f, 3), ego_future_mask=zeros(b, f, dtype=torch.bool),
        ego_history=zeros(b, HISTORY_STEPS, 3), ego_history_mask=zeros(b, HISTORY_STEPS, dtype=torch.bool),
        ego_velocity=zeros(b, 2), command=full(b, value=2),
        depth_points=zeros(b, p, 3), depth_camera=full(b, p, value=-1), depth_semantics=full(b, p, value=0),
        supervision=Supervision(**{name: torch.from_numpy(flags[:, j].copy())
                                   for j, name in enumerate(SUPERVISION_FLAGS)}),
        tokens=[s.meta.token for s in samples], scenes=[s.meta.scene for s in samples],
        prev_tokens=[s.meta.prev if sequential and not s.meta.is_first else "" for s in samples],
        out_size=(int(image_size[0]), int(image_size[1])))


def _put_cameras(packed: PackedBatch, i: int, cameras: _Decoded, calib: Calibration) -> None:
    """Sample ``i``'s decoded images (zeros for an absent camera and around a smaller image), their
    pixel maps and the model-image intrinsics and projections, and its calibration."""
    images = packed.images.numpy()
    hd, wd = images.shape[2:4]
    for k, img in enumerate(cameras.pixels):
        if img is None or img.shape[:2] != (hd, wd):
            images[i, k] = 0
        if img is not None:
            images[i, k, :img.shape[0], :img.shape[1]] = img
    packed.image_warp.numpy()[i] = cameras.warp
    packed.intrinsics.numpy()[i] = cameras.intrinsics
    packed.img_from_ego.numpy()[i] = cameras.img_from_ego
    packed.ego_from_cam.numpy()[i] = calib.ego_from_cam
    packed.prev_ego_from_ego.numpy()[i] = calib.prev_ego_from_ego
    packed.ego_from_lidar.numpy()[i] = calib.ego_from_lidar


def _put_occupancy(packed: PackedBatch, i: int, occ: Optional[Occupancy]) -> None:
    """Sample ``i``'s grids; without labels: semantics 0 (ignore), camera mask all True, flow 0."""
    packed.occ_semantics.numpy()[i] = occ.semantics if occ is not None else 0
    packed.mask_camera.numpy()[i] = occ.mask_camera if occ is not None and occ.mask_camera is not None else True
    packed.flow.numpy()[i] = occ.flow if occ is not None and occ.flow is not None else 0


def _put_future(packed: PackedBatch, i: int, fut: Optional[FutureOccupancy]) -> None:
    """Sample ``i``'s future grids and poses (the steps that fit; the rest stay invalid, ignore 0)."""
    semantics = packed.future_semantics.numpy()
    semantics[i] = 0
    if fut is None:
        return
    _fill(packed.future_valid.numpy()[i], fut.future_valid.astype(bool))
    _fill(packed.future_ego_from_ego.numpy()[i], fut.future_ego_from_ego)
    _fill(semantics[i], fut.future_semantics)


def _put_agents(packed: PackedBatch, i: int, agents: Optional[Agents]) -> None:
    """Sample ``i``'s boxes, classes and future centres in the first slots (the rest keep label -1)."""
    if agents is None:
        return
    n = len(agents.det_label)
    t = min(agents.future.shape[1], FUTURE_STEPS)
    packed.gt_boxes.numpy()[i, :n] = agents.boxes
    packed.gt_velocity.numpy()[i, :n] = np.nan_to_num(agents.velocity)  # unknown -> 0 (the batch has no mask)
    packed.gt_labels.numpy()[i, :n] = agents.det_label
    packed.gt_future.numpy()[i, :n, :t] = agents.future[:, :t]
    packed.gt_future_mask.numpy()[i, :n, :t] = agents.future_valid[:, :t].astype(bool)


def _put_map(packed: PackedBatch, i: int, vector_map: Optional[MapElements]) -> None:
    """Sample ``i``'s polylines and classes in the first slots (the rest keep label -1)."""
    if vector_map is None:
        return
    m = len(vector_map.labels)
    packed.map_polylines.numpy()[i, :m] = vector_map.polylines
    packed.map_labels.numpy()[i, :m] = vector_map.labels


def _put_ego(packed: PackedBatch, i: int, ego: Optional[EgoMotion]) -> None:
    """Sample ``i``'s waypoints, velocity and command; without them: invalid waypoints, 0 m/s, command 2."""
    if ego is None:
        return
    _fill(packed.ego_future.numpy()[i], ego.ego_future)
    _fill(packed.ego_future_mask.numpy()[i], ego.ego_future_valid.astype(bool))
    _fill(packed.ego_history.numpy()[i], ego.ego_history)
    _fill(packed.ego_history_mask.numpy()[i], ego.ego_history_valid.astype(bool))
    packed.ego_velocity.numpy()[i] = np.nan_to_num(np.asarray(ego.ego_velocity, np.float32)[:2])
    packed.command.numpy()[i] = int(ego.command)


def _put_depth(packed: PackedBatch, i: int, depth: Optional[CameraDepth], cameras: _Decoded,
               calib: Calibration) -> None:
    """Sample ``i``'s depth points in the model images: ``[u, v]`` of the label's original image
    through the camera's stored -> model pixel map (the intrinsics' own), depth unchanged. A point
    whose camera is absent or that the crop moved out of the image stays as padding (camera -1,
    point 0, class 0)."""
    if depth is None:
        return
    n = len(depth.camera)
    cam = depth.camera.astype(np.int64)
    uv1 = np.column_stack([depth.points[:, :2].astype(np.float64), np.ones(n)])
    moved = np.zeros((n, 2))
    for k in np.unique(cam):
        sel = cam == k
        h, w = (int(x) for x in depth.image_hw[k])
        stored = (int(calib.image_size[k, 0]), int(calib.image_size[k, 1]))
        if not calib.camera_present[k] or h <= 0 or w <= 0:
            cam[sel] = -1
            continue
        # label pixels -> stored pixels (the same image unless the label was made at another size)
        a = cameras.stored_to_model[k] @ resize_affine(stored[0] / w, stored[1] / h)
        moved[sel] = uv1[sel] @ a[:2].T
    out_h, out_w = packed.out_size
    inside = ((moved[:, 0] >= -0.5) & (moved[:, 0] < out_w - 0.5) & (moved[:, 1] >= -0.5)
              & (moved[:, 1] < out_h - 0.5) & (cam >= 0))
    keep = np.flatnonzero(inside)
    packed.depth_points.numpy()[i, keep, :2] = moved[keep]
    packed.depth_points.numpy()[i, keep, 2] = depth.points[keep, 2]
    packed.depth_camera.numpy()[i, keep] = cam[keep]
    packed.depth_semantics.numpy()[i, keep] = depth.semantics[keep]


@dataclass(frozen=True)
class _Decoded:
    """One sample's cameras after decoding: per camera the ``(Hd, Wd, 3)`` uint8 BGR image (None when
    absent), the decoded -> model pixel map, the model intrinsics and ``img_from_ego`` (float32), and
    the stored -> model pixel map ``(C, 3, 3)`` float64 (identity for an absent camera)."""

    pixels: list
    size: tuple[int, int]
    warp: np.ndarray
    intrinsics: np.ndarray
    img_from_ego: np.ndarray
    stored_to_model: np.ndarray


def _decode(sample: ShardSample, image_size: tuple[int, int], rng: Optional[np.random.Generator],
            aug_scale: tuple[float, float], aug_flip: float) -> _Decoded:
    import cv2

    out_h, out_w = image_size
    calib = sample.calib
    c = len(CAMERA_CHANNELS)
    present = [k for k in range(c) if calib.camera_present[k]]
    fail = {"path": sample.meta.url or None, "sample": sample.meta.token}
    if not present:
        raise DataError("sample has no camera image", kind="missing_image", **fail)
    max_scale = aug_scale[1] if rng is not None else 1.0
    reduce = choose_reduce(int(calib.image_size[present[0], 0]), out_w, max_scale)
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    images: list[Optional[np.ndarray]] = [None] * c
    for k in present:
        img = cv2.imdecode(np.frombuffer(sample.jpeg[k], np.uint8), flag)
        if img is None:
            raise DataError(f"{CAMERA_CHANNELS[k]} JPEG cannot be decoded", kind="corrupt_image", **fail)
        # A strong downscale would alias under bilinear warping: shrink by area averaging first, to a
        # fixed size, so that the remaining random scale stays near 1.
        target = int(np.ceil(out_w * max_scale))
        if img.shape[1] > _PRESHRINK * target:
            img = cv2.resize(img, (target, max(int(round(img.shape[0] * target / img.shape[1])), 1)),
                             interpolation=cv2.INTER_AREA)
        images[k] = img
    shapes = {images[k].shape for k in present}
    if len(shapes) > 1:
        raise DataError(f"cameras decode to different sizes {sorted(shapes)}", kind="corrupt_image", **fail)
    dh, dw, _ = shapes.pop()
    warp = np.tile(np.eye(3), (c, 1, 1))
    stored_to_model = np.tile(np.eye(3), (c, 1, 1))
    intrinsics = np.zeros((c, 3, 3))
    img_from_ego = np.zeros((c, 4, 4))
    for k in present:
        stored = (int(calib.image_size[k, 0]), int(calib.image_size[k, 1]))
        # Stored pixels -> decoded pixels, in the pixel-centre convention of model.data.augment.
        to_decoded = resize_affine(dw / stored[0], dh / stored[1])
        aug: ImageAug = (sample_image_aug(rng, (dw, dh), (out_w, out_h), aug_scale, aug_flip)
                         if rng is not None else centre_image_aug((dw, dh), (out_w, out_h)))
        warp[k] = aug.affine((dw, dh))
        stored_to_model[k] = warp[k] @ to_decoded
        intrinsics[k] = stored_to_model[k] @ calib.intrinsics[k]
        img_from_ego[k] = projection_from(intrinsics[k], calib.ego_from_cam[k])
    return _Decoded(images, (dh, dw), warp.astype(np.float32), intrinsics.astype(np.float32),
                    img_from_ego.astype(np.float32), stored_to_model)


def concat_packed(parts: Sequence[PackedBatch]) -> PackedBatch:
    """Join packed batches along the batch axis (boxes, map elements and depth points re-padded to the longest)."""
    if len(parts) == 1:
        return parts[0]
    nmax = max(p.gt_boxes.shape[1] for p in parts)
    mmax = max(p.map_polylines.shape[1] for p in parts)
    pmax = max(p.depth_points.shape[1] for p in parts)

    def pad(t: torch.Tensor, n: int, value) -> torch.Tensor:
        if t.shape[1] == n:
            return t
        extra = torch.full((t.shape[0], n - t.shape[1], *t.shape[2:]), value, dtype=t.dtype)
        return torch.cat([t, extra], dim=1)

    padded = {"gt_boxes": (nmax, 0), "gt_velocity": (nmax, 0), "gt_labels": (nmax, -1), "gt_box_mask": (nmax, False),
              "gt_future": (nmax, 0), "gt_future_mask": (nmax, False), "map_polylines": (mmax, 0),
              "map_labels": (mmax, -1), "map_mask": (mmax, False), "depth_points": (pmax, 0),
              "depth_camera": (pmax, -1), "depth_semantics": (pmax, 0)}
    out = {}
    for f in fields(PackedBatch):
        name = f.name
        if name in _META_FIELDS:
            continue
        ts = [getattr(p, name) for p in parts]
        if name == "images":
            hd, wd = max(t.shape[2] for t in ts), max(t.shape[3] for t in ts)
            ts = [t if t.shape[2:4] == (hd, wd) else torch.nn.functional.pad(t, (0, 0, 0, wd - t.shape[3], 0, hd - t.shape[2]))
                  for t in ts]
        if name in padded:
            n, value = padded[name]
            ts = [pad(t, n, value) for t in ts]
        out[name] = torch.cat(ts, dim=0)
    sup = Supervision(**{n: torch.cat([getattr(p.supervision, n) for p in parts]) for n in SUPERVISION_FLAGS})
    return PackedBatch(**out, supervision=sup, tokens=[t for p in parts for t in p.tokens],
                       prev_tokens=[t for p in parts for t in p.prev_tokens],
                       scenes=[s for p in parts for s in p.scenes], out_size=parts[0].out_size)
