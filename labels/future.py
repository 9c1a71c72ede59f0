"""Future-scene labels: the keyframes T+1 ... T+F, their poses relative to T, and their occupancy
resampled into T's ego frame.

- ``future_ego_from_ego[k-1]`` is ``ego_t_from_ego_{t+k}`` (maps points of the future keyframe's ego
  frame into the current one), from the two keyframes' LiDAR-timestamp ego poses.
- ``future_semantics[k-1]`` is the occupancy of keyframe ``t+k`` seen from the current ego frame,
  by nearest neighbour both ways: every current voxel takes the class of the future voxel holding
  its centre, and every occupied future voxel also marks the (otherwise empty) current voxel
  holding its centre. The second pass matters because the two grids are rotated against each
  other: pulling alone samples a rotated grid unevenly and can drop a one-voxel-thin pole or wall
  entirely. A voxel can be off by up to one voxel. Current voxels whose centre falls outside the
  future grid are 0 (ignore): the future label says nothing there.
- A step past the end of the scene, or whose keyframe has no occupancy, is invalid: token ``""``,
  validity 0, an identity pose (so batched transforms stay finite) and an all-0 (ignore) grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from datatools.classes import OCC_EMPTY, OCC_NOISE
from datatools.geometry import invert_transform
from datatools.grid import GridSpec
from datatools.horizons import FUTURE_STEPS
from datatools.label_groups import FutureOccupancy
from datatools.records import Keyframe

__all__ = ["FutureLabels", "resample_semantics", "future_labels"]


@dataclass(frozen=True)
class FutureLabels:
    """Future-scene labels of one keyframe.

    Attributes:
        tokens: ``(F,)`` ``<U32`` sample tokens, ``""`` where invalid.
        valid: ``(F,)`` uint8, 1 where the step has a keyframe with occupancy.
        ego_from_future: ``(F, 4, 4)`` float64 ``ego_t_from_ego_{t+k}``, identity where invalid.
        semantics: ``(F, X, Y, Z)`` uint8 future occupancy in the current ego frame, 0 where unknown.
        reasons: ``(F,)`` why each invalid step is invalid (``""`` for valid ones).
    """

    tokens: np.ndarray
    valid: np.ndarray
    ego_from_future: np.ndarray
    semantics: np.ndarray
    reasons: tuple[str, ...]

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``future.npz`` arrays, named as in the label store."""
        return FutureOccupancy(future_tokens=self.tokens, future_valid=self.valid,
                               future_ego_from_ego=self.ego_from_future, future_semantics=self.semantics).arrays()


def resample_semantics(semantics: np.ndarray, source_from_target: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Resample an occupancy grid into another frame by nearest neighbour, pulled and pushed.

    Args:
        semantics: ``grid.shape`` uint8, in the *source* frame (17 empty).
        source_from_target: ``(4, 4)`` maps target-frame points into the source frame.
        grid: the grid of both frames.
    Returns:
        ``grid.shape`` uint8 in the *target* frame: each voxel the class of the source voxel holding
        its centre (0, ignore, outside the source grid); then each occupied source voxel's class in
        the target voxel holding its centre where that one came out empty or ignored.
    """
    shape = grid.shape
    lo, vs = np.asarray(grid.range_min), np.asarray(grid.voxel_size)
    axes = [(lo[a] + (np.arange(shape[a]) + 0.5) * vs[a]) for a in range(3)]
    r, t = source_from_target[:3, :3], source_from_target[:3, 3]
    flat = np.zeros(shape, np.int32)
    ok = np.ones(shape, bool)
    stride = np.array([shape[1] * shape[2], shape[2], 1])
    for a in range(3):
        # The affine map is separable over the grid's axes: sum three broadcast 1D terms instead of
        # transforming every voxel centre (a third of the memory traffic).
        coord = ((r[a, 0] * axes[0])[:, None, None] + (r[a, 1] * axes[1])[None, :, None]
                 + (r[a, 2] * axes[2])[None, None, :] + (t[a] - lo[a]))
        coord /= vs[a]
        np.floor(coord, out=coord)
        # On the floored coordinate, 0 <= c < n is the index's range test; outside it the index is
        # clipped only so that int32 holds it (those voxels are not read).
        ok &= (coord >= 0) & (coord < shape[a])
        np.clip(coord, -1, shape[a], out=coord)
        flat += coord.astype(np.int32) * np.int32(stride[a])
    src = np.asarray(semantics).reshape(-1)
    out = np.where(ok, src[np.where(ok, flat, 0)], np.uint8(OCC_NOISE)).reshape(-1)
    occupied = np.flatnonzero(src != OCC_EMPTY)
    if len(occupied):
        q = grid.index_to_center(np.stack(np.unravel_index(occupied, shape), axis=1))
        target_from_source = invert_transform(source_from_target)
        idx = grid.points_to_index(q @ target_from_source[:3, :3].T + target_from_source[:3, 3])
        inside = grid.valid_index(idx)
        dest = idx[inside] @ stride
        free = np.isin(out[dest], (OCC_EMPTY, OCC_NOISE))
        out[dest[free]] = src[occupied[inside][free]]
    return out.reshape(shape)


def future_labels(keyframes: Sequence[Keyframe], index: int, semantics: Sequence[Optional[np.ndarray]],
                  grid: GridSpec, steps: int = FUTURE_STEPS) -> FutureLabels:
    """Future-scene labels of ``keyframes[index]``.

    Args:
        keyframes: the scene's keyframes, in time order.
        index: the current keyframe.
        semantics: per keyframe, its occupancy grid (its own ego frame), or None when it was not built.
        grid: the label grid.
        steps: F.
    """
    kf = keyframes[index]
    tokens = np.full(steps, "", dtype="<U32")
    valid = np.zeros(steps, np.uint8)
    poses = np.tile(np.eye(4), (steps, 1, 1))
    sem = np.zeros((steps, *grid.shape), np.uint8)
    reasons = []
    for k in range(1, steps + 1):
        j = index + k
        if j >= len(keyframes):
            reasons.append("past the end of the scene")
            continue
        if semantics[j] is None:
            reasons.append(f"keyframe {keyframes[j].token} has no occupancy")
            continue
        fut = keyframes[j]
        ego_from_fut = kf.ego_from_global @ fut.global_from_ego
        tokens[k - 1] = fut.token
        valid[k - 1] = 1
        poses[k - 1] = ego_from_fut
        sem[k - 1] = resample_semantics(semantics[j], invert_transform(ego_from_fut), grid)
        reasons.append("")
    return FutureLabels(tokens, valid, poses, sem, tuple(reasons))
