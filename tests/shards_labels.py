"""A label store written by hand for the shard tests, in the layout ``build-occ`` writes.

Arrays follow the label-store contract (dtypes, shapes, frames) with seeded, compressible values,
so the tests can compare what comes out of a shard with exactly what went in.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from datatools.supervision import SUPERVISION_FLAGS

ALL_GROUPS = ("labels", "future", "trajectory", "agents", "map", "depth")


def label_arrays(token: str, grid: GridSpec, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """File stem -> arrays of one sample, every group and every optional array present."""
    rng = np.random.default_rng([seed, int(token[:8], 16) if token[:8].isalnum() else 0])
    shape = grid.shape
    sem = np.full(shape, OCC_EMPTY, np.uint8)
    sem[:, :, 0] = 11
    blocks = rng.integers(0, [shape[0], shape[1]], size=(20, 2))
    for x, y in blocks:
        sem[x:x + 3, y:y + 3, 1:4] = rng.integers(1, OCC_EMPTY)
    flow = np.zeros((*shape, 3), np.float16)
    flow[sem == 4] = np.float16(0.75)
    n, m, f, p = 5, 3, 6, 40
    return {
        "labels": {"semantics": sem, "mask_lidar": (sem != OCC_EMPTY).astype(np.uint8),
                   "mask_camera": (sem == 11).astype(np.uint8), "flow": flow},
        "future": {"future_tokens": np.array([f"{token[:8]}{k:024d}" for k in range(f)], dtype="<U32"),
                   "future_valid": np.array([1, 1, 1, 1, 0, 0], np.uint8),
                   "future_ego_from_ego": np.tile(np.eye(4), (f, 1, 1)) + rng.normal(0, 1e-3, (f, 4, 4)),
                   "future_semantics": np.stack([np.roll(sem, k, axis=0) for k in range(f)])},
        "trajectory": {"ego_future": rng.normal(size=(6, 3)).astype(np.float32),
                       "ego_future_valid": np.ones(6, np.uint8),
                       "ego_history": rng.normal(size=(4, 3)).astype(np.float32),
                       "ego_history_valid": np.array([0, 1, 1, 1], np.uint8),
                       "ego_velocity": rng.normal(size=3).astype(np.float32),
                       "ego_acceleration": rng.normal(size=3).astype(np.float32),
                       "command": np.array(2, np.int64)},
        "agents": {"boxes": rng.normal(size=(n, 7)).astype(np.float32),
                   "velocity": np.array([[1.0, np.nan]] * n, np.float32),
                   "det_label": np.array([0, 1, -1, 8, 9], np.int64),
                   "occ_label": np.array([4, 10, 0, 7, 8], np.uint8),
                   "instance": np.array([f"inst{i:028d}" for i in range(n)], dtype="<U32"),
                   "num_lidar_pts": rng.integers(0, 100, n).astype(np.int64),
                   "visibility": np.array([1, 2, 3, 4, 0], np.int64),
                   "future": rng.normal(size=(n, 6, 2)).astype(np.float32),
                   "future_valid": rng.integers(0, 2, (n, 6)).astype(np.uint8)},
        "map": {"polylines": rng.normal(size=(m, 20, 2)).astype(np.float32),
                "labels": np.array([0, 1, 2], np.int64)},
        "depth": {"points": np.column_stack([rng.uniform(0, 1600, p), rng.uniform(0, 900, p),
                                             np.sort(rng.uniform(1, 60, p))]).astype(np.float32),
                  "camera": np.zeros(p, np.uint8), "semantics": rng.integers(0, 17, p).astype(np.uint8),
                  "image_hw": np.tile(np.array([900, 1600], np.int32), (6, 1))},
    }


def write_label_store(root: Path, samples: list[tuple[str, str]], grid: GridSpec,
                      groups: Optional[dict[str, tuple[str, ...]]] = None,
                      flags: Optional[dict[str, dict[str, bool]]] = None,
                      unlisted: tuple[str, ...] = ()) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Write a label store for ``(scene, token)`` samples.

    Args:
        root: the store folder.
        samples: the samples, in scene and time order.
        grid: the store's grid.
        groups: token -> file stems to write (default: all of ``ALL_GROUPS``); ``()`` writes no file.
        flags: token -> flag overrides (default: a flag is True when its group was written).
        unlisted: tokens whose files are written but which the manifest does not list.
    Returns:
        token -> stem -> arrays written.
    """
    groups = groups or {}
    flags = flags or {}
    written = {}
    entries = []
    for index, (scene, token) in enumerate(samples):
        arrays = label_arrays(token, grid)
        stems = groups.get(token, ALL_GROUPS)
        folder = root / scene / token
        folder.mkdir(parents=True, exist_ok=True)
        for stem in stems:
            np.savez_compressed(folder / f"{stem}.npz", **arrays[stem])
        written[token] = {s: arrays[s] for s in stems}
        has = set(stems)
        f = {"occupancy": "labels" in has, "occupancy_semantics": "labels" in has, "mask_lidar": "labels" in has,
             "mask_camera": "labels" in has, "flow": "labels" in has, "future_occupancy": "future" in has,
             "detection": "agents" in has, "motion": "agents" in has, "planning": "trajectory" in has,
             "map": "map" in has, "camera_depth": "depth" in has}
        f.update(flags.get(token, {}))
        if token not in unlisted:
            entries.append({"token": token, "scene": scene, "index": index, "timestamp": 0,
                            "path": f"{scene}/{token}/labels.npz" if "labels" in has else "",
                            "flags": {k: f[k] for k in SUPERVISION_FLAGS},
                            "reasons": {k: "not built" for k in SUPERVISION_FLAGS if not f[k]}})
    manifest = {"format": "gaussianad-labels", "format_version": 1,
                "code_version": {"package": "test", "git": None}, "config": {"poisson_depth": 10},
                "grid": grid.to_dict(), "supervision_flags": list(SUPERVISION_FLAGS), "samples": entries}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return written
