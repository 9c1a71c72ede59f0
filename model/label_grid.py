"""The model's grids follow the label grid of the shards: one switch (the label build's grid) sets
the label grid, read from the shard manifest, and the prediction grid, which keeps the preset's
pooling of it (``tiny``: 2 x 2 x 1 label voxels per prediction voxel; ``paper``: 1 x 1 x 1)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Optional

from datatools.grid import GridSpec
from model.config import GaussianADConfig, OverrideValue, build_config, override_config

__all__ = ["follow_label_grid", "GRID_KEYS"]

GRID_KEYS = ("model.label_grid", "model.grid")
"""Override keys (and their sub-keys) that set a grid by hand; given any, the grids are left as set."""


def _pooled(label: GridSpec, pool: tuple[int, ...]) -> GridSpec:
    """``label``'s range at ``pool`` label voxels per prediction voxel, per axis; an axis whose extent
    is not a whole number of pooled voxels keeps the label voxel."""
    voxel = []
    for axis, k in enumerate(pool):
        extent = label.range_max[axis] - label.range_min[axis]
        size = label.voxel_size[axis] * k
        whole = abs(extent / size - round(extent / size)) < 1e-6
        voxel.append(size if whole else label.voxel_size[axis])
    return GridSpec(label.range_min, label.range_max, tuple(voxel))  # type: ignore[arg-type]


def follow_label_grid(cfg: GaussianADConfig, label_grid: Optional[GridSpec],
                      overrides: Mapping[str, OverrideValue] | None = None) -> GaussianADConfig:
    """``cfg`` rebuilt on the shards' label grid.

    Args:
        cfg: a preset's config, or a configuration file's, with ``overrides`` applied.
        label_grid: the grid the shards' manifest records (None: unknown, ``cfg`` is kept).
        overrides: the overrides ``cfg`` was built with; when they set a grid (:data:`GRID_KEYS`), or
            ``cfg``'s label grid is not its preset's (a configuration file set it), ``cfg`` is kept as
            the user set it (and the trainer refuses a mismatch).
    Returns:
        The config with ``model.label_grid = label_grid`` and ``model.grid`` the same range at the
        preset's pooling (prediction voxel / label voxel per axis), validated again.
    Raises:
        ValueError: the config is not valid on that grid (the message names the problem).
    """
    overrides = dict(overrides or {})
    m = cfg.model
    by_hand = any(k.startswith(GRID_KEYS) for k in overrides) or m.label_grid != build_config(cfg.name).model.label_grid
    if label_grid is None or label_grid == m.label_grid or by_hand:
        return cfg
    pool = tuple(max(1, round(g / lab)) for g, lab in zip(m.grid.voxel_size, m.label_grid.voxel_size))
    grid = _pooled(label_grid, pool)
    grids = {"model.label_grid.range_min": label_grid.range_min, "model.label_grid.range_max": label_grid.range_max,
             "model.label_grid.voxel_size": label_grid.voxel_size, "model.grid.range_min": grid.range_min,
             "model.grid.range_max": grid.range_max, "model.grid.voxel_size": grid.voxel_size}
    return override_config(cfg, grids)
