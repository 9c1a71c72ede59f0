"""`gaussianad-data score` on hand-made label and truth folders with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.data import app
from datatools.classes import OCC_EMPTY
from datatools.errors import DataError
from labels.score_store import score_store


def _write(tmp_path, shape=(4, 4, 2)):
    truth = np.full(shape, OCC_EMPTY, np.uint8)
    truth[0, :, 0] = 11  # 4 road voxels
    truth[1, 0, 1] = 4   # one car voxel
    pred = truth.copy()
    pred[0, 3, 0] = OCC_EMPTY   # one road voxel missed
    pred[2, 2, 1] = 4    # one false car voxel
    for scene, tok in (("s0", "a" * 32), ("s0", "b" * 32)):
        (tmp_path / "labels" / scene / tok).mkdir(parents=True)
        np.savez_compressed(tmp_path / "labels" / scene / tok / "labels.npz", semantics=pred)
        (tmp_path / "truth" / scene).mkdir(parents=True, exist_ok=True)
        np.savez_compressed(tmp_path / "truth" / scene / f"{tok}.npz", semantics=truth)
    return tmp_path / "labels", tmp_path / "truth"


def test_score_store_sums_counts_over_keyframes(tmp_path):
    labels, truth = _write(tmp_path)
    result = score_store(labels, truth, progress=False)
    assert result.samples == 2
    s = result.score
    # per keyframe: 5 true occupied, 5 predicted occupied, 4 in common
    assert s.iou == pytest.approx(8 / 12) and s.precision == pytest.approx(0.8) and s.recall == pytest.approx(0.8)
    assert s.per_class_iou["driveable_surface"] == pytest.approx(3 / 4)
    assert s.per_class_iou["car"] == pytest.approx(1 / 2)
    assert s.miou == pytest.approx((3 / 4 + 1 / 2) / 2)


def test_score_cli_prints_and_writes_json(tmp_path):
    labels, truth = _write(tmp_path)
    out = tmp_path / "score.json"
    res = CliRunner().invoke(app, ["score", "--labels", str(labels), "--truth", str(truth), "--json", str(out),
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "IoU 0.667" in res.output
    assert json.loads(out.read_text())["samples"] == 2


def test_score_errors_name_the_file(tmp_path):
    labels, truth = _write(tmp_path)
    bad = truth / "s0" / f"{'a' * 32}.npz"
    np.savez_compressed(bad, semantics=np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(DataError, match="differs") as e:
        score_store(labels, truth, progress=False)
    assert str(bad) in str(e.value)
    with pytest.raises(DataError, match="no labels.npz"):
        score_store(tmp_path / "truth", truth, progress=False)
