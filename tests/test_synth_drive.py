"""The synthetic ego drives differently in every scene: speed, stops, lane changes and turns."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.synth.scenario import plan_route
from datatools.synth.town import TownLayout
from datatools.synth.trajectory import EgoPath

_T = np.arange(16) * 0.5  # 16 keyframes
_TOWN = TownLayout()


def _paths(seed: int, n: int = 24) -> list[tuple[int, EgoPath]]:
    """(turn, path) of n scenes, every other one turning (as the world builds them)."""
    out = []
    for i in range(n):
        turn = 0 if i % 2 == 0 else (1 if (i // 2) % 2 == 0 else -1)
        out.append((turn, plan_route(_TOWN, float(_T[-1]), turn, np.random.default_rng([seed, 1, i]))))
    return out


def _lateral(path: EgoPath, t: np.ndarray) -> np.ndarray:
    """Offset (m, + left) of the ego from its starting line, in the start heading's frame."""
    p = path.pose(t)
    d = np.array([np.cos(path.start_yaw), np.sin(path.start_yaw)])
    rel = p[:, :2] - np.asarray(path.start)
    return d[0] * rel[:, 1] - d[1] * rel[:, 0]


def test_speed_stops_and_lanes_vary_between_scenes():
    scenes = _paths(0)
    mean_speed = np.array([p.speed_at(_T).mean() for _, p in scenes])
    assert mean_speed.std() > 1.0                        # not one speed for every scene
    assert any(p.speed_at(_T).min() < 0.05 for turn, p in scenes if turn == 0)   # some stop or start
    changes = [abs(_lateral(p, _T)[-1]) for turn, p in scenes if turn == 0]
    assert any(abs(c - _TOWN.lane_width) < 0.05 for c in changes)    # a full lane change
    assert any(c < 0.05 for c in changes)                            # and lane keeping
    for turn, p in scenes:
        if turn != 0:
            yaw = p.pose(_T)[:, 2]
            assert abs(np.rad2deg(yaw[-1] - yaw[0])) > 60.0  # turning scenes still turn


def test_lane_change_is_a_smooth_s_curve_back_to_the_start_heading():
    for turn, path in _paths(1):
        if turn == 0 and len(path.segments) == 4:
            p = path.pose(np.linspace(0, 7.5, 400))
            assert np.allclose(np.angle(np.exp(1j * (p[-1, 2] - path.start_yaw))), 0.0, atol=1e-9)
            step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
            assert step.max() < 0.5                 # continuous position
            return
    pytest.fail("no lane change in 12 straight scenes")


def test_drive_is_deterministic_per_seed_and_differs_between_seeds():
    a, b, c = _paths(3, 6), _paths(3, 6), _paths(4, 6)
    assert a == b and a != c


def test_piecewise_speed_profile_integrates_to_the_arc_length():
    path = EgoPath((0.0, 0.0), 0.0, ((100.0, 0.0),), 5.0, speed_knots=((0.0, 4.0), (2.0, 0.0), (3.0, 0.0), (5.0, 6.0)))
    t = np.linspace(-1.0, 7.0, 801)
    s = path.arc_length(t)
    numeric = np.concatenate([[0.0], np.cumsum(np.diff(t) * (path.speed_at(t[:-1]) + path.speed_at(t[1:])) / 2)])
    assert np.allclose(s - s[t.searchsorted(0.0)], numeric - numeric[t.searchsorted(0.0)], atol=1e-9)
    assert path.arc_length(np.array([0.0]))[0] == 0.0
    assert path.arc_length(np.array([3.0]))[0] == pytest.approx(4.0)   # braked 4 m, then stood
    assert np.all(np.diff(s) >= 0)
    with pytest.raises(ValueError, match="speed_knots"):
        EgoPath((0.0, 0.0), 0.0, ((1.0, 0.0),), 1.0, speed_knots=((1.0, 2.0),))
