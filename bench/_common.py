"""Pieces the benchmarks share: peak memory of this process and a full set of label groups."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (``VmHWM``, which ``clear_refs`` can reset;
    ``ru_maxrss`` where /proc is missing)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def label_groups(rng: np.random.Generator, sem: np.ndarray, flow: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """One sample's label files (the label store's names, dtypes and shapes) around ``sem``/``flow``."""
    # Imported here: bench/model.py imports this module before the repository is on sys.path.
    from datatools.classes import OCC_EMPTY

    shape = sem.shape
    n, m = 40, 30
    return {
        "labels": {"semantics": sem, "mask_lidar": (rng.random(shape) < 0.4).astype(np.uint8),
                   "mask_camera": (sem != OCC_EMPTY).astype(np.uint8), "flow": flow},
        "future": {"future_tokens": np.array(["f" * 32] * 6, "<U32"), "future_valid": np.ones(6, np.uint8),
                   "future_ego_from_ego": np.tile(np.eye(4), (6, 1, 1)),
                   "future_semantics": np.stack([np.roll(sem, 2 * k, 0) for k in range(6)])},
        "trajectory": {"ego_future": rng.normal(size=(6, 3)).astype(np.float32), "ego_future_valid": np.ones(6, np.uint8),
                       "ego_history": rng.normal(size=(4, 3)).astype(np.float32),
                       "ego_history_valid": np.ones(4, np.uint8), "ego_velocity": np.zeros(3, np.float32),
                       "ego_acceleration": np.zeros(3, np.float32), "command": np.array(2, np.int64)},
        "agents": {"boxes": rng.normal(size=(n, 7)).astype(np.float32), "velocity": np.zeros((n, 2), np.float32),
                   "det_label": np.zeros(n, np.int64), "occ_label": np.full(n, 4, np.uint8),
                   "instance": np.array(["i" * 32] * n, "<U32"), "num_lidar_pts": np.ones(n, np.int64),
                   "visibility": np.full(n, 4, np.int64), "future": rng.normal(size=(n, 6, 2)).astype(np.float32),
                   "future_valid": np.ones((n, 6), np.uint8)},
        "map": {"polylines": rng.normal(size=(m, 20, 2)).astype(np.float32), "labels": np.zeros(m, np.int64)},
    }
