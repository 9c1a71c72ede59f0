"""The training batch: the typed contract between the shard reader and the model.

``B`` samples, ``C`` cameras (order ``datatools.records.CAMERA_CHANNELS``), label grid ``(X, Y, Z)``
(the label store's ``GridSpec.shape``), ``F = 6`` future keyframes. All tensors are torch tensors;
frames are the current keyframe's ego frame unless a field says otherwise.

Fields (dtype, shape):

- ``images`` float32 ``(B, C, 3, H, W)``: RGB, ImageNet-normalised.
- ``img_from_ego`` float32 ``(B, C, 4, 4)``: pixel-from-ego projection after augmentation
  (``K'`` padded to 4x4 @ ``cam_from_ego``); pixel ``(u, v)`` = column, row, pixel centres at integers.
- ``intrinsics`` float32 ``(B, C, 3, 3)`` after augmentation; ``ego_from_cam`` float32 ``(B, C, 4, 4)``.
- ``ego_from_lidar`` float32 ``(B, 4, 4)``: the LiDAR extrinsics (waypoints are LiDAR-origin positions).
- ``prev_ego_from_ego`` float32 ``(B, 4, 4)``: previous keyframe's ego <- current ego (identity at a
  scene start); ``is_first`` bool ``(B,)``: first keyframe of its scene (temporal state reset).
- ``occ_semantics`` int64 ``(B, X, Y, Z)``: 0 ignore, 1..16, 17 empty, 255 occupied of unknown class.
- ``mask_camera`` bool ``(B, X, Y, Z)`` (all True when absent); ``flow`` float32 ``(B, X, Y, Z, 3)``
  (m/s, ego frame).
- ``future_semantics`` int64 ``(B, F, X, Y, Z)``; ``future_valid`` bool ``(B, F)``;
  ``future_ego_from_ego`` float32 ``(B, F, 4, 4)`` (``ego_t <- ego_t+k``).
- ``gt_boxes`` float32 ``(B, Nmax, 7)`` ``[x, y, z, l, w, h, yaw]``; ``gt_velocity`` ``(B, Nmax, 2)`` m/s;
  ``gt_labels`` int64 ``(B, Nmax)`` detection class (-1 pad/ignore); ``gt_box_mask`` bool ``(B, Nmax)``;
  ``gt_future`` float32 ``(B, Nmax, 6, 2)`` absolute xy; ``gt_future_mask`` bool ``(B, Nmax, 6)``.
- ``map_polylines`` float32 ``(B, Mmax, 20, 2)``; ``map_labels`` int64 ``(B, Mmax)`` (-1 pad);
  ``map_mask`` bool ``(B, Mmax)``.
- ``ego_future`` float32 ``(B, 6, 3)`` ``[x, y, yaw]``; ``ego_future_mask`` bool ``(B, 6)``;
  ``ego_history`` float32 ``(B, 4, 3)``; ``ego_history_mask`` bool ``(B, 4)``; ``ego_velocity`` float32
  ``(B, 2)`` m/s, ego frame (0 where unknown).
- ``command`` int64 ``(B,)``: 0 right, 1 left, 2 straight.
- ``depth_points`` float32 ``(B, Pmax, 3)`` ``[u, v, depth]``: the keyframe's LiDAR returns in the
  batch's images (``u`` column, ``v`` row, pixels after the same resize / crop / flip as the images,
  so ``img_from_ego @ [x, y, z, 1]`` of the return gives ``(u·d, v·d, d)``), ``depth`` metres along
  the camera's optical axis; ``depth_camera`` int64 ``(B, Pmax)``: camera index (``CAMERA_CHANNELS``),
  -1 for padding and for points the augmentation moved out of the image; ``depth_semantics`` int64
  ``(B, Pmax)``: occupancy id of the point (0 ignore, 1..16, 255 class unknown; 0 for padding).
  A point is valid where ``depth_camera >= 0``; ``supervision.camera_depth`` says which samples have it.
- ``supervision``: :class:`Supervision`, one bool ``(B,)`` per flag of
  ``datatools.supervision.SUPERVISION_FLAGS``.
- ``tokens``, ``scenes``: ``list[str]`` sample tokens and scene names; ``prev_tokens``: ``list[str]``
  each sample's previous keyframe in its scene ('' at a scene start): a temporal state continues
  only into the sample whose ``prev_tokens`` entry is the token it was made from.

``Nmax``, ``Mmax`` and ``Pmax`` are at least 1 even when nobody has boxes, map elements or depth points.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from datatools.errors import DataError
from datatools.horizons import FUTURE_STEPS
from datatools.supervision import SUPERVISION_FLAGS

__all__ = ["Batch", "Supervision", "TENSOR_FIELDS"]


@dataclass(frozen=True)
class Supervision:
    """Which label groups each sample has: one bool ``(B,)`` tensor per supervision flag."""

    occupancy: Tensor
    occupancy_semantics: Tensor
    mask_lidar: Tensor
    mask_camera: Tensor
    flow: Tensor
    future_occupancy: Tensor
    detection: Tensor
    motion: Tensor
    planning: Tensor
    map: Tensor
    camera_depth: Tensor

    @classmethod
    def all_true(cls, batch_size: int, device: torch.device | str = "cpu") -> Supervision:
        """Every flag set for every sample."""
        return cls(**{n: torch.ones(batch_size, dtype=torch.bool, device=device) for n in SUPERVISION_FLAGS})

    @classmethod
    def from_flags(cls, flags: list[dict[str, bool]], device: torch.device | str = "cpu") -> Supervision:
        """From one ``{flag: bool}`` mapping per sample (missing flags are False)."""
        unknown = {k for f in flags for k in f} - set(SUPERVISION_FLAGS)
        if unknown:
            raise ValueError(f"unknown supervision flags {sorted(unknown)}; known: {SUPERVISION_FLAGS}")
        return cls(**{n: torch.tensor([bool(f.get(n, False)) for f in flags], dtype=torch.bool, device=device)
                      for n in SUPERVISION_FLAGS})

    def with_flag(self, name: str, values: Tensor) -> Supervision:
        """A copy with flag ``name`` replaced by ``values`` ``(B,)`` bool."""
        if name not in SUPERVISION_FLAGS:
            raise ValueError(f"unknown supervision flag {name!r}; known: {SUPERVISION_FLAGS}")
        return dataclasses.replace(self, **{name: values.to(torch.bool)})

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Supervision:
        return Supervision(**{n: getattr(self, n).to(device, non_blocking=non_blocking) for n in SUPERVISION_FLAGS})

    def pin_memory(self) -> Supervision:
        return Supervision(**{n: getattr(self, n).pin_memory() for n in SUPERVISION_FLAGS})


TENSOR_FIELDS: tuple[str, ...] = (
    "images", "img_from_ego", "intrinsics", "ego_from_cam", "ego_from_lidar", "prev_ego_from_ego", "is_first",
    "occ_semantics", "mask_camera", "flow", "future_semantics", "future_valid", "future_ego_from_ego",
    "gt_boxes", "gt_velocity", "gt_labels", "gt_box_mask", "gt_future", "gt_future_mask",
    "map_polylines", "map_labels", "map_mask", "ego_future", "ego_future_mask", "ego_history",
    "ego_history_mask", "ego_velocity", "command", "depth_points", "depth_camera", "depth_semantics",
)
"""The tensor fields of :class:`Batch`, in declaration order."""


@dataclass(frozen=True)
class Batch:
    """A training batch (see the module docstring for every field's dtype, shape, unit and frame)."""

    images: Tensor
    img_from_ego: Tensor
    intrinsics: Tensor
    ego_from_cam: Tensor
    ego_from_lidar: Tensor
    prev_ego_from_ego: Tensor
    is_first: Tensor
    occ_semantics: Tensor
    mask_camera: Tensor
    flow: Tensor
    future_semantics: Tensor
    future_valid: Tensor
    future_ego_from_ego: Tensor
    gt_boxes: Tensor
    gt_velocity: Tensor
    gt_labels: Tensor
    gt_box_mask: Tensor
    gt_future: Tensor
    gt_future_mask: Tensor
    map_polylines: Tensor
    map_labels: Tensor
    map_mask: Tensor
    ego_future: Tensor
    ego_future_mask: Tensor
    ego_history: Tensor
    ego_history_mask: Tensor
    ego_velocity: Tensor
    command: Tensor
    depth_points: Tensor
    depth_camera: Tensor
    depth_semantics: Tensor
    supervision: Supervision
    tokens: list[str]
    scenes: list[str]
    prev_tokens: list[str]

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """``(X, Y, Z)`` of the label grid."""
        return tuple(int(s) for s in self.occ_semantics.shape[1:])  # type: ignore[return-value]

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """A copy on ``device`` (tokens and scenes unchanged)."""
        moved: dict[str, Any] = {n: getattr(self, n).to(device, non_blocking=non_blocking) for n in TENSOR_FIELDS}
        return Batch(**moved, supervision=self.supervision.to(device, non_blocking), tokens=list(self.tokens),
                     scenes=list(self.scenes), prev_tokens=list(self.prev_tokens))

    def pin_memory(self) -> Batch:
        """A copy in pinned host memory (for ``non_blocking`` transfers; DataLoader calls this)."""
        pinned: dict[str, Any] = {n: getattr(self, n).pin_memory() for n in TENSOR_FIELDS}
        return Batch(**pinned, supervision=self.supervision.pin_memory(), tokens=list(self.tokens),
                     scenes=list(self.scenes), prev_tokens=list(self.prev_tokens))

    def with_supervision(self, supervision: Supervision) -> Batch:
        return dataclasses.replace(self, supervision=supervision)

    def validate(self, num_future: int = FUTURE_STEPS, map_points: int = 20) -> None:
        """Check every shape and dtype against the contract.

        Raises:
            DataError: naming the field and the batch's sample tokens.
        """
        b = self.batch_size
        if self.images.dim() != 5 or self.images.shape[2] != 3:
            self._fail(f"images must be (B, C, 3, H, W), got {tuple(self.images.shape)}")
        c = int(self.images.shape[1])
        x, y, z = self.occ_semantics.shape[1:] if self.occ_semantics.dim() == 4 else (0, 0, 0)
        nmax = int(self.gt_boxes.shape[1]) if self.gt_boxes.dim() == 3 else 0
        mmax = int(self.map_polylines.shape[1]) if self.map_polylines.dim() == 4 else 0
        pmax = int(self.depth_points.shape[1]) if self.depth_points.dim() == 3 else 0
        expect: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "img_from_ego": ((b, c, 4, 4), torch.float32), "intrinsics": ((b, c, 3, 3), torch.float32),
            "ego_from_cam": ((b, c, 4, 4), torch.float32), "prev_ego_from_ego": ((b, 4, 4), torch.float32),
            "ego_from_lidar": ((b, 4, 4), torch.float32),
            "is_first": ((b,), torch.bool), "occ_semantics": ((b, x, y, z), torch.int64),
            "mask_camera": ((b, x, y, z), torch.bool), "flow": ((b, x, y, z, 3), torch.float32),
            "future_semantics": ((b, num_future, x, y, z), torch.int64),
            "future_valid": ((b, num_future), torch.bool),
            "future_ego_from_ego": ((b, num_future, 4, 4), torch.float32),
            "gt_boxes": ((b, nmax, 7), torch.float32), "gt_velocity": ((b, nmax, 2), torch.float32),
            "gt_labels": ((b, nmax), torch.int64), "gt_box_mask": ((b, nmax), torch.bool),
            "gt_future": ((b, nmax, FUTURE_STEPS, 2), torch.float32),
            "gt_future_mask": ((b, nmax, FUTURE_STEPS), torch.bool),
            "map_polylines": ((b, mmax, map_points, 2), torch.float32), "map_labels": ((b, mmax), torch.int64),
            "map_mask": ((b, mmax), torch.bool), "ego_future": ((b, FUTURE_STEPS, 3), torch.float32),
            "ego_future_mask": ((b, FUTURE_STEPS), torch.bool), "ego_history": ((b, 4, 3), torch.float32),
            "ego_history_mask": ((b, 4), torch.bool), "ego_velocity": ((b, 2), torch.float32),
            "command": ((b,), torch.int64), "depth_points": ((b, pmax, 3), torch.float32),
            "depth_camera": ((b, pmax), torch.int64), "depth_semantics": ((b, pmax), torch.int64),
        }
        if self.images.dtype != torch.float32:
            self._fail(f"images must be float32, got {self.images.dtype}")
        if nmax < 1 or mmax < 1:
            self._fail(f"Nmax and Mmax must be >= 1 (got {nmax}, {mmax})")
        if pmax < 1:
            self._fail(f"Pmax (depth points) must be >= 1 (got {pmax})")
        for name, (shape, dtype) in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape or t.dtype != dtype:
                self._fail(f"{name} must be {dtype} {shape}, got {t.dtype} {tuple(t.shape)}")
        for name in SUPERVISION_FLAGS:
            t = getattr(self.supervision, name)
            if tuple(t.shape) != (b,) or t.dtype != torch.bool:
                self._fail(f"supervision.{name} must be bool ({b},), got {t.dtype} {tuple(t.shape)}")
        if len(self.tokens) != b or len(self.scenes) != b or len(self.prev_tokens) != b:
            self._fail(f"tokens, scenes and prev_tokens need {b} entries, got {len(self.tokens)}, "
                       f"{len(self.scenes)} and {len(self.prev_tokens)}")

    def _fail(self, message: str) -> None:
        raise DataError(f"batch does not follow the training batch contract: {message}",
                        sample=",".join(self.tokens), kind="bad_batch")
