"""Planning L2 / collision on hand-built trajectories with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from model.eval.metrics.planning import (
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    BevGrid,
    PlanningAccumulator,
    ego_collisions,
    future_obstacles,
    rasterise_footprints,
)

CAR, BARRIER, PEDESTRIAN = 0, 5, 8


def _straight(y: float = 0.0) -> np.ndarray:
    """Six waypoints 2 m apart along +x at lateral offset ``y``, (6, 3) [x, y, yaw]."""
    return np.stack([2.0 * np.arange(1, 7), np.full(6, y), np.zeros(6)], axis=1)


def _no_obstacles() -> np.ndarray:
    return np.zeros((6, 200, 200), bool)


def test_constant_offset_gives_that_l2_in_both_conventions():
    acc = PlanningAccumulator()
    acc.add(_straight(1.0), _straight(0.0), np.ones(6, bool), _no_obstacles())
    res = acc.result()
    for table in (res.l2_prefix_mean, res.l2_at_time):
        assert table == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0})


def test_growing_offset_separates_prefix_mean_from_at_time():
    gt = _straight()
    pred = gt.copy()
    pred[:, 1] = 0.1 * np.arange(1, 7)  # 0.1 m more lateral error per waypoint
    acc = PlanningAccumulator()
    acc.add(pred, gt, np.ones(6, bool), _no_obstacles())
    res = acc.result()
    assert res.l2_prefix_mean["1s"] == pytest.approx(0.15)  # mean(0.1, 0.2)
    assert res.l2_prefix_mean["2s"] == pytest.approx(0.25)  # mean(0.1 .. 0.4)
    assert res.l2_prefix_mean["3s"] == pytest.approx(0.35)
    assert res.l2_at_time == pytest.approx({"1s": 0.2, "2s": 0.4, "3s": 0.6, "avg": 0.4})


def test_rasterised_footprint_covers_the_cells_whose_centres_are_inside():
    bev = BevGrid()
    grid = rasterise_footprints(np.array([[0.0, 0.0]]), np.array([[4.0, 2.0]]), np.array([0.0]), bev)
    assert grid.sum() == 8 * 4
    xs, ys = np.nonzero(grid)
    assert bev.centers(0)[xs].min() == pytest.approx(-1.75) and bev.centers(0)[xs].max() == pytest.approx(1.75)
    turned = rasterise_footprints(np.array([[0.0, 0.0]]), np.array([[4.0, 2.0]]), np.array([np.pi / 2]), bev)
    assert turned.sum() == 32 and np.array_equal(turned, grid.T)


def test_gt_box_on_the_planned_path_collides_until_the_ego_has_passed_it():
    # A parked car 5 m to the left at x = 6; the GT drives straight, the plan swerves onto the car's lane.
    boxes = np.array([[6.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    obstacles = future_obstacles(boxes, np.array([CAR]), np.tile([[6.0, 5.0]], (1, 6, 1)), np.ones((1, 6), bool))
    acc = PlanningAccumulator()
    acc.add(_straight(5.0), _straight(0.0), np.ones(6, bool), obstacles)
    res = acc.result()
    # Footprints at x = 2, 4, 6, 8 reach the car (x in [4, 8]); at x = 10, 12 they have passed it.
    assert ego_collisions(_straight(5.0), obstacles).tolist() == [True] * 4 + [False] * 2
    assert res.collision_at_time == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 0.0, "avg": 2 / 3})
    assert res.collision_prefix_mean == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 4 / 6, "avg": (2 + 4 / 6) / 3})
    assert res.gt_collision_steps == 0


def test_barriers_are_not_obstacles_and_pedestrians_are():
    boxes = np.array([[6.0, 0.0, 0.0, 0.6, 0.6, 1.7, 0.0]])
    fut, mask = np.tile([[6.0, 0.0]], (1, 6, 1)), np.ones((1, 6), bool)
    assert not future_obstacles(boxes, np.array([BARRIER]), fut, mask).any()
    assert future_obstacles(boxes, np.array([PEDESTRIAN]), fut, mask).any()


def test_footprint_is_centred_ahead_of_the_waypoint_and_not_rotated():
    bev = BevGrid()
    front = np.zeros((1, 200, 200), bool)
    front[0, 104, 100] = True  # cell centre x = 2.25 m, y = 0.25 m
    rear = np.zeros((1, 200, 200), bool)
    rear[0, 96, 100] = True  # cell centre x = -1.75 m
    at_origin = np.zeros((1, 3))
    assert 2.25 <= EGO_CENTER_AHEAD + EGO_LENGTH / 2
    assert ego_collisions(at_origin, front, bev).tolist() == [True]
    # A footprint centred on the waypoint would reach -2.04 m; ahead by 0.5 m it stops at -1.54 m.
    assert ego_collisions(at_origin, rear, bev).tolist() == [False]
    turned = np.array([[0.0, 0.0, np.pi / 2]])  # heading is ignored: translated, not rotated
    assert ego_collisions(turned, front, bev).tolist() == [True]


def test_steps_where_the_gt_collides_are_excluded():
    boxes = np.array([[6.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])  # on the GT path itself
    obstacles = future_obstacles(boxes, np.array([CAR]), np.tile([[6.0, 0.0]], (1, 6, 1)), np.ones((1, 6), bool))
    acc = PlanningAccumulator()
    acc.add(_straight(0.3), _straight(0.0), np.ones(6, bool), obstacles)
    res = acc.result()
    assert res.gt_collision_steps == 4
    assert res.collision_prefix_mean["3s"] == 0.0 and res.collision_at_time["1s"] == 0.0


def test_samples_without_a_valid_future_are_left_out_of_that_horizon():
    acc = PlanningAccumulator()
    acc.add(_straight(1.0), _straight(0.0), np.ones(6, bool), _no_obstacles())
    partial = np.array([True, True, True, True, False, False])
    acc.add(_straight(3.0), _straight(0.0), partial, _no_obstacles())
    res = acc.result()
    assert res.num_samples == {"1s": 2, "2s": 2, "3s": 1}
    assert res.l2_at_time["1s"] == pytest.approx(2.0) and res.l2_at_time["3s"] == pytest.approx(1.0)


def test_samples_without_agent_futures_count_for_l2_only():
    acc = PlanningAccumulator()
    acc.add(_straight(1.0), _straight(0.0), np.ones(6, bool), None)
    res = acc.result()
    assert res.l2_at_time["3s"] == pytest.approx(1.0)
    assert res.num_collision_samples == {"1s": 0, "2s": 0, "3s": 0} and np.isnan(res.collision_at_time["1s"])
