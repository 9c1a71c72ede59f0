"""Agent labels: every box of a keyframe in its ego frame with its future trajectory.

- Boxes: centre ``(x, y, z)``, size ``(l, w, h)``, yaw (about +z from +x), velocity ``(vx, vy)``
  in m/s relative to the ground in ego axes (NaN when the annotation's neighbours cannot give one),
  detection class (-1 when not one of the 10), occupancy class, instance token, LiDAR point count
  and visibility level, all from the keyframe's annotations.
- Future: for each of the next 6 keyframes, the centre ``(x, y)`` of the same instance's box there,
  in the *current* ego frame (absolute positions, not offsets); validity 0 (and zeros) where the
  instance has no annotation at that keyframe or the scene has ended. A gap (an instance missing
  at one keyframe and back at the next) leaves only that step invalid.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from datatools.geometry import transform_points
from datatools.horizons import FUTURE_STEPS
from datatools.label_groups import Agents
from datatools.records import Annotations

__all__ = ["AgentLabels", "agent_labels"]


class AgentLabels(Agents):
    """The ``agents.npz`` group of one keyframe (:class:`datatools.label_groups.Agents`; N boxes, T steps)."""

    def __len__(self) -> int:
        return len(self.boxes)


def agent_labels(annotations: Sequence[Annotations], index: int, ego_from_global: np.ndarray,
                 steps: int = FUTURE_STEPS) -> AgentLabels:
    """Agent labels of keyframe ``index``.

    Args:
        annotations: the scene's keyframe annotations, in time order, in the *global* frame.
        index: the current keyframe.
        ego_from_global: ``(4, 4)`` the current keyframe's ego pose, inverted.
        steps: T.
    """
    now = annotations[index].transformed(ego_from_global, "ego")
    b = now.boxes
    n = len(b)
    boxes = np.concatenate([b.center, b.size, b.yaw[:, None]], axis=1).astype(np.float32).reshape(n, 7)
    future = np.zeros((n, steps, 2), np.float32)
    valid = np.zeros((n, steps), np.uint8)
    row = {tok: i for i, tok in enumerate(b.instance)}
    for k in range(1, steps + 1):
        j = index + k
        if j >= len(annotations) or n == 0:
            break
        later = annotations[j]
        if len(later) == 0:
            continue
        rows = np.array([row.get(tok, -1) for tok in later.boxes.instance], np.int64)
        hit = rows >= 0
        xy = transform_points(ego_from_global, later.boxes.center[hit])[:, :2]
        future[rows[hit], k - 1] = xy
        valid[rows[hit], k - 1] = 1
    instance = np.asarray([str(t) for t in b.instance], dtype=str) if n else np.zeros(0, "<U32")
    return AgentLabels(
        boxes=boxes,
        velocity=b.velocity.astype(np.float32).reshape(n, 2),
        det_label=now.detection_label.astype(np.int64),
        occ_label=b.label.astype(np.uint8),
        instance=instance,
        num_lidar_pts=now.num_lidar_pts.astype(np.int64),
        visibility=now.visibility.astype(np.int64),
        future=future,
        future_valid=valid,
    )
