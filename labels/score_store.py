"""Score a whole label store against a truth folder laid out like it (the synthetic world's truth)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.label_groups import Occupancy
from labels.manifest import MANIFEST_NAME
from labels.quality import QualityCounts, QualityScore, count_labels

__all__ = ["StoreScore", "score_store"]


@dataclass(frozen=True)
class StoreScore:
    """Scores summed over every keyframe that has both labels and truth.

    Attributes:
        score: precision / recall / IoU / mIoU / per-class IoU over all scored keyframes.
        samples: keyframes scored.
        missing_truth: sample tokens with labels but no truth file (not scored).
    """

    score: QualityScore
    samples: int
    missing_truth: tuple

    def table(self) -> str:
        s = self.score
        lines = [f"label quality over {self.samples} keyframes (labels vs analytic truth):",
                 f"  precision {s.precision:.3f}  recall {s.recall:.3f}  IoU {s.iou:.3f}  mIoU {s.miou:.3f}"]
        present = [(k, v) for k, v in s.per_class_iou.items() if not np.isnan(v)]
        lines += [f"  {k:<22s} IoU {v:.3f}" for k, v in present]
        if self.missing_truth:
            lines.append(f"  {len(self.missing_truth)} labelled keyframes have no truth file (not scored)")
        return "\n".join(lines)


def score_store(labels: Path | str, truth: Path | str, progress: bool = True) -> StoreScore:
    """Score ``labels/<scene>/<token>/labels.npz`` against ``truth/<scene>/<token>.npz``.

    Both hold ``semantics`` uint8 grids of the same shape in the keyframe's ego frame.
    Raises:
        DataError: no labelled keyframe at all, or a truth grid of another shape (names the file), or
            of the same shape on another range or voxel (the default and Occ3D's grids are both
            200 x 200 x 16): the label store's ``manifest.json`` and the truth's ``world.json``
            record them.
    """
    labels, truth = Path(labels), Path(truth)
    _check_same_grid(labels, truth)
    files = sorted(labels.glob(f"*/*/{Occupancy.GROUP.file}"))
    if not files:
        raise DataError(f"no {Occupancy.GROUP.file} found in the label store", labels, kind="empty_label_store")
    total = QualityCounts.zero()
    missing: list[str] = []
    scored = 0
    for path in tqdm(files, desc="score", unit="keyframe", disable=not progress):
        scene, token = path.parent.parent.name, path.parent.name
        truth_path = truth / scene / f"{token}.npz"
        if not truth_path.is_file():
            missing.append(token)
            continue
        with np.load(path, allow_pickle=False) as f:
            pred = f["semantics"]
        with np.load(truth_path, allow_pickle=False) as f:
            true = f["semantics"]
        if pred.shape != true.shape:
            raise DataError(f"truth grid {true.shape} differs from the label grid {pred.shape}", truth_path, token,
                            kind="grid_mismatch")
        total = total + count_labels(pred, true)
        scored += 1
    return StoreScore(total.score(), scored, tuple(missing))


def _grid_of(path: Path) -> GridSpec | None:
    """The ``grid`` a label-store manifest or a truth ``world.json`` records, or None without one."""
    try:
        doc = json.loads(path.read_text())
        return GridSpec.from_dict(doc["grid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _check_same_grid(labels: Path, truth: Path) -> None:
    built, true = _grid_of(labels / MANIFEST_NAME), _grid_of(truth / "world.json")
    if built is not None and true is not None and built != true:
        raise DataError(f"the truth is on the grid {true.point_cloud_range} m at {true.voxel_size} m, the labels on "
                        f"{built.point_cloud_range} m at {built.voxel_size} m: generate the truth on the label grid "
                        "(SynthConfig.truth_grid) or build on the truth's", truth / "world.json", kind="grid_mismatch")
