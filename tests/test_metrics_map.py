"""Map AP (Chamfer thresholds, MapTR's protocol) on hand-built polylines with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from model.eval.metrics.map_ap import MapAPAccumulator, average_precision, chamfer_distance, resample_polyline

DIVIDER, CROSSING, BOUNDARY = 0, 1, 2


def _line(y: float, n: int = 20, x0: float = 0.0, x1: float = 10.0) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


def test_chamfer_of_a_parallel_shift_is_the_shift_whatever_the_vertex_count():
    a = resample_polyline(_line(0.0, n=20))[None]
    b = resample_polyline(_line(0.75, n=3))[None]
    assert chamfer_distance(a, b)[0, 0] == pytest.approx(0.75)
    assert chamfer_distance(a, resample_polyline(_line(0.0, n=2))[None])[0, 0] == pytest.approx(0.0, abs=1e-9)


def test_shift_between_thresholds_gives_ap_only_at_the_looser_ones():
    acc = MapAPAccumulator()
    acc.add(_line(0.75)[None], np.array([DIVIDER]), np.array([0.9]), _line(0.0)[None], np.array([DIVIDER]))
    res = acc.result()
    assert res.ap["divider"] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
    assert res.class_ap["divider"] == pytest.approx(2 / 3)
    assert res.map == pytest.approx(2 / 3)  # the only class with GT


def test_duplicates_are_false_positives_and_misses_lower_recall():
    acc = MapAPAccumulator()
    preds = np.stack([_line(0.0), _line(0.1)])
    gts = np.stack([_line(0.0), _line(20.0)])
    acc.add(preds, np.array([BOUNDARY, BOUNDARY]), np.array([0.9, 0.8]), gts, np.array([BOUNDARY, BOUNDARY]))
    res = acc.result()
    # First prediction hits GT 0 (recall 0.5, precision 1); the duplicate finds GT 0 taken.
    assert res.ap["boundary"]["0.5"] == pytest.approx(0.5)


def test_wrong_class_does_not_match_and_padding_labels_are_ignored():
    acc = MapAPAccumulator()
    acc.add(_line(0.0)[None], np.array([CROSSING]), np.array([0.9]),
            np.stack([_line(0.0), _line(5.0)]), np.array([DIVIDER, -1]))
    res = acc.result()
    assert res.num_gt == {"divider": 1, "ped_crossing": 0, "boundary": 0}
    assert res.class_ap["divider"] == 0.0 and res.class_ap["ped_crossing"] == 0.0
    assert res.map == 0.0


def test_average_precision_area_mode():
    assert average_precision(np.array([True, False, True]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.array([], bool), 3) == 0.0
    assert np.isnan(average_precision(np.array([], bool), 0))
