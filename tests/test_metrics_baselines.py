"""Input-free baselines: known answers on hand-made labels, and the evaluation table's verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from datatools.classes import OCC_EMPTY
from model.eval.evaluate import BaselineReport, EvalReport, format_table
from model.eval.metrics.baselines import (
    constant_velocity_plan,
    fit_command_mean,
    fit_occupancy_prior,
    fit_training_priors,
)
from model.eval.metrics.occupancy import occupancy_metrics
from model.eval.metrics.planning import PlanningAccumulator


def test_occupancy_prior_is_the_most_frequent_known_class_per_voxel():
    a = np.array([[[4, 17, 0, 255]]], np.uint8)
    b = np.array([[[4, 11, 0, 255]]], np.uint8)
    c = np.array([[[11, 11, 0, 7]]], np.uint8)
    prior = fit_occupancy_prior([a, b, c])
    assert prior.num_samples == 3
    # 4 twice beats 11 once; 11 twice beats 17; 0 is never counted (-> empty); 255 never, 7 once.
    assert prior.labels.tolist() == [[[4, 11, 17, 7]]]
    assert prior.labels.dtype == np.uint8
    assert fit_occupancy_prior([]) is None
    with pytest.raises(ValueError, match="different shapes"):
        fit_occupancy_prior([a, np.zeros((1, 1, 3), np.uint8)])


def test_prior_scores_perfectly_on_a_world_that_never_changes_and_worse_on_one_that_does():
    rng = np.random.default_rng(0)
    world = rng.choice([4, 11, 15, 17], size=(8, 8, 4)).astype(np.uint8)
    prior = fit_occupancy_prior([world] * 3)
    r = occupancy_metrics(prior.labels, world)
    assert r.iou == 1.0 and r.miou == 1.0
    moved = np.roll(world, 3, axis=0)
    assert occupancy_metrics(prior.labels, moved).iou < 1.0


def test_command_mean_averages_valid_waypoints_per_command_and_falls_back_to_the_overall_mean():
    t = 6
    straight1 = np.stack([np.arange(1, t + 1) * 2.0, np.zeros(t)], 1)
    straight2 = np.stack([np.arange(1, t + 1) * 4.0, np.zeros(t)], 1)
    left = np.stack([np.arange(1, t + 1) * 1.0, np.arange(1, t + 1) * 1.0], 1)
    v_all = np.ones(t, bool)
    v_half = np.array([1, 1, 1, 0, 0, 0], bool)
    planner = fit_command_mean([(straight1, v_all, 2), (straight2, v_half, 2), (left, v_all, 1)])
    assert planner.counts.tolist() == [0, 1, 2]
    s = planner.plan(2)
    assert s[:3, 0].tolist() == pytest.approx([3.0, 6.0, 9.0])      # mean of 2k and 4k
    assert s[3:, 0].tolist() == pytest.approx([8.0, 10.0, 12.0])    # only straight1 is valid there
    assert np.allclose(planner.plan(1), left)
    # No right-turn sample: the overall mean of the three.
    assert planner.plan(0)[0].tolist() == pytest.approx([(2 + 4 + 1) / 3, 1 / 3])
    with pytest.raises(ValueError):
        planner.plan(3)
    assert fit_command_mean([]) is None


def test_constant_velocity_continues_the_last_history_step_or_the_velocity():
    lidar = np.array([0.94, 0.0])
    hist = np.array([[-7.06, 0, 0], [-5.06, 0, 0], [-3.06, 0, 0], [-1.06, 0.5, 0]])
    plan = constant_velocity_plan(lidar, hist, np.ones(4, bool), np.array([99.0, 0, 0]))
    assert plan[:, 0].tolist() == pytest.approx([0.94 + 2.0 * k for k in range(1, 7)])
    assert plan[:, 1].tolist() == pytest.approx([-0.5 * k for k in range(1, 7)])
    # First frame of a scene: no history, the velocity (m/s) times 0.5 s per step.
    plan = constant_velocity_plan(lidar, np.zeros((4, 3)), np.zeros(4, bool), np.array([6.0, 0.0, 0.0]))
    assert plan[:, 0].tolist() == pytest.approx([0.94 + 3.0 * k for k in range(1, 7)])
    still = constant_velocity_plan(lidar, np.zeros((4, 3)), np.zeros(4, bool), np.full(3, np.nan))
    assert np.allclose(still, lidar)


def test_training_priors_come_from_real_shards(tmp_path):
    import train_data

    from shards.reader import open_shards

    shards = train_data.build_shards(tmp_path / "b", scenes=2, samples=4, flags_of=lambda i: train_data.ALL)
    samples = list(open_shards(shards))
    priors = fit_training_priors(samples)
    assert priors.occupancy.num_samples == len(samples)
    assert priors.occupancy.labels.shape == train_data.GRID.shape
    planned = [s for s in samples if s.supervision.planning]
    assert int(priors.planning.counts.sum()) == len(planned)
    # The ground layer is in every label, so the prior has it too.
    ground = samples[0].occupancy.semantics == 11
    assert (priors.occupancy.labels[ground] == 11).mean() > 0.9


def _plan(l2: float):
    acc = PlanningAccumulator()
    gt = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], 1)
    acc.add(gt + np.array([0.0, l2]), gt, np.ones(6, bool), None)
    return acc.result()


def _report(model_iou_voxels: int, model_l2: float) -> EvalReport:
    gt = np.full((4, 4, 2), OCC_EMPTY, np.uint8)
    gt[:, :, 0] = 11
    prior = gt.copy()
    prior[0, :, 0] = OCC_EMPTY                       # the prior misses 4 of 16 ground voxels
    model = np.full_like(gt, OCC_EMPTY)
    i, j = np.unravel_index(np.arange(model_iou_voxels), (4, 4))
    model[i, j, 0] = 11                       # the first ground voxels
    base = BaselineReport("train", 3, 3, occupancy_metrics(prior, gt), None, None, None, _plan(1.0), _plan(2.0))
    return EvalReport("ck", 10, 1, _plan(model_l2), occupancy_metrics(model, gt), None, None, None, None,
                      {"occupancy": 1, "planning": 1}, base)


def test_table_marks_model_rows_that_do_not_beat_their_prior():
    weak = format_table(_report(model_iou_voxels=4, model_l2=1.5))
    lines = weak.splitlines()
    model_plan = lines[lines.index(next(x for x in lines if x.strip().startswith("model")))]
    assert "not above the prior" in model_plan
    occ = next(x for x in lines if x.startswith("occupancy (all voxels)"))
    assert "not above the prior" in occ
    assert "prior: per-voxel class" in weak and "constant velocity (uses ego state)" in weak
    strong = format_table(_report(model_iou_voxels=16, model_l2=0.5))
    assert "not above the prior" not in strong
    doc = _report(16, 0.5).to_dict()
    assert doc["baselines"]["occupancy"]["prior"]["all"]["iou"] == pytest.approx(12 / 16)
    assert doc["baselines"]["planning"]["command_mean"]["l2"]["prefix_mean"]["avg"] == pytest.approx(1.0)
