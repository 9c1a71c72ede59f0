"""Occupancy cross-entropy weights from the label counts of the training shards.

``loss.occ_class_weights_from_labels`` (on by default) makes the trainer weight the occupancy
cross-entropy by :func:`model.losses.occupancy_loss.class_weights_from_counts` of the voxel counts of the
shards it trains on, unless ``loss.occ_class_weights`` gives weights. The counts are those the loss
supervises: classes 1..16 and empty (17), inside ``mask_camera`` where the sample has one and
``loss.use_camera_mask`` is set, at label resolution. The weights are written into the run's
configuration (``config.json`` and every checkpoint), so resuming and evaluation use the same ones.

Counting reads only each sample's ``occ.npz`` member: the tar headers are walked and every other
member (the JPEGs) is skipped by seeking, and only ``semantics`` and ``mask_camera`` are inflated.
"""

from __future__ import annotations

import tarfile
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from datatools.errors import DataError
from datatools.npz import npz_arrays
from model.config import GaussianADConfig
from model.losses.occupancy_loss import class_weights_from_counts

__all__ = ["occupancy_label_counts", "wants_label_class_weights", "with_class_weights_from_counts"]

_OCC_MEMBER = ".occ.npz"


def occupancy_label_counts(urls: Sequence[str], use_camera_mask: bool = True) -> tuple[int, ...]:
    """Voxel counts of occupancy ids 1..17 over every sample of the shards that has occupancy.

    Args:
        urls: local shard files.
        use_camera_mask: count only inside ``mask_camera`` where a sample has one.
    Returns:
        17 counts, ids 1..16 then empty (17).
    Raises:
        DataError: a shard that is missing or not a tar, or an ``occ.npz`` that cannot be read
            (naming the shard and the sample).
    """
    total = np.zeros(18, np.int64)
    for url in urls:
        try:
            with tarfile.open(url, mode="r:") as tar:
                for member in tar:
                    if not member.name.endswith(_OCC_MEMBER):
                        continue
                    key = member.name[:-len(_OCC_MEMBER)]
                    data = tar.extractfile(member).read()
                    try:
                        arrays = npz_arrays(data, ("semantics", "mask_camera"))   # not the flow
                        sem = arrays["semantics"]
                    except (ValueError, KeyError) as exc:
                        raise DataError(f"occ.npz cannot be read for the class counts ({exc})", url, key,
                                        kind="corrupt_shard") from None
                    mask = arrays.get("mask_camera")
                    # Ids 0..255; voxels outside the mask are counted apart (+256) and dropped.
                    code = sem.reshape(-1).astype(np.intp)
                    if use_camera_mask and mask is not None:
                        code = code + (mask.reshape(-1) == 0) * 256
                    total += np.bincount(code, minlength=512)[:18]
        except (OSError, tarfile.TarError) as exc:
            raise DataError(f"shard cannot be read for the class counts ({type(exc).__name__}: {exc}); counting "
                            "needs local shard files, else give loss.occ_class_weights or set "
                            "loss.occ_class_weights_from_labels=false", url, kind="corrupt_shard") from None
    return tuple(int(c) for c in total[1:])


def wants_label_class_weights(cfg: GaussianADConfig) -> bool:
    """True when the trainer must derive ``loss.occ_class_weights`` from label counts: none are
    given, ``loss.occ_class_weights_from_labels`` is on, and an occupancy cross-entropy term is."""
    lc = cfg.loss
    return not lc.occ_class_weights and lc.occ_class_weights_from_labels and bool(lc.occ_weight or lc.future_occ_weight)


def with_class_weights_from_counts(cfg: GaussianADConfig, counts: Sequence[int], source: str = "") -> GaussianADConfig:
    """``cfg`` with ``loss.occ_class_weights`` = ``class_weights_from_counts(counts)`` (6 decimals, so
    the recorded configuration reads back equal).

    Raises:
        DataError: every count is 0 (the shards hold no occupancy label), naming ``source``.
    """
    if sum(counts) == 0:
        raise DataError("no occupancy label to derive class weights from; give loss.occ_class_weights or set "
                        "loss.occ_class_weights_from_labels=false", source or None, kind="missing_labels")
    weights = tuple(round(w, 6) for w in class_weights_from_counts([int(c) for c in counts]))
    return replace(cfg, loss=replace(cfg.loss, occ_class_weights=weights))
