"""The objective: per-sample gating by supervision flags, empty batches, gradients reaching the plan
through the future-scene transform, and the pieces (Lovász, pooling, matching, map orders, ...)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

from datatools.classes import OCC_EMPTY
from datatools.supervision import OCC_UNKNOWN
from model.config import build_config
from model.data.synthetic import make_synthetic_batch
from model.losses.detection_loss import detection_loss_sample, match_boxes
from model.losses.label_pool import pool_labels
from model.losses.map_loss import polyline_orders
from model.losses.matching import hungarian_match
from model.losses.motion_loss import motion_loss_sample
from model.losses.occupancy_loss import lovasz_softmax, lovasz_softmax_reference, occupancy_loss
from model.losses.planning_loss import planning_loss_sample
from model.nn.detection import DetectionOutput
from model.nn.gaussianad import build_model, compute_losses
from model.nn.motion import MotionOutput
from model.nn.occupancy import NUM_OCC_CHANNELS, occupancy_log_probs

# flag -> the terms it gates
_GATES = {
    "occupancy": ("occupancy", "occupancy_lovasz", "occupancy_aux"),
    "detection": ("detection_cls", "detection_box", "detection_tokens"),
    "camera_depth": ("depth", "depth_semantics"),
    "map": ("map_cls", "map_points"),
    "motion": ("motion", "motion_cls"),
    "planning": ("planning",),
    "future_occupancy": ("future_occupancy", "future_lovasz"),
}


pytestmark = pytest.mark.usefixtures("one_intra_op_thread")


@pytest.fixture(scope="module")
def run():
    cfg = build_config("tiny", {"model.num_gaussians": "1024", "model.label_grid.voxel_size": "1,1,1",
                                "model.grid.voxel_size": "2,2,2", "model.image_size": "64,96",
                                "loss.flow_weight": "0.1", "loss.future_lovasz_weight": "0.5",
                                "model.lifter.enabled": "true", "loss.occ_aux_weight": "0.5",
                                "model.heads.det_queries_from_tokens": "true", "loss.det_token_weight": "1",
                                "loss.depth_weight": "1", "loss.depth_semantic_weight": "1"})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = make_synthetic_batch(cfg, batch_size=2, seed=7)
    out = model(batch)
    return cfg, batch, out, model


@pytest.fixture(scope="module")
def both(run):
    cfg, batch, out, _ = run
    return compute_losses(out, batch, cfg)


def _with_flags(batch, name, values):
    return batch.with_supervision(batch.supervision.with_flag(name, torch.tensor(values)))


@pytest.mark.parametrize("flag", sorted(_GATES))
def test_removing_a_supervision_removes_exactly_its_share(run, both, flag):
    cfg, batch, out, _ = run
    only0 = compute_losses(out, _with_flags(batch, flag, [True, False]), cfg)
    only1 = compute_losses(out, _with_flags(batch, flag, [False, True]), cfg)
    gated = _GATES[flag]
    for name, term in both.terms():
        a, b = getattr(only0, name), getattr(only1, name)
        if name in gated:
            assert term.samples == 2 and a.samples == 1 and b.samples == 1, name
            torch.testing.assert_close(term.value, (a.value + b.value) / 2, msg=name)
            assert not torch.isclose(a.value, b.value), name      # the two samples really differ
        else:
            assert a.samples == term.samples and torch.equal(a.value, term.value), name
    delta = sum(float(getattr(both, n).weighted.detach() - getattr(only0, n).weighted.detach()) for n in gated)
    assert math.isclose(float(both.total - only0.total), delta, rel_tol=1e-4, abs_tol=1e-5)


def test_a_batch_without_labels_contributes_nothing(run):
    cfg, batch, out, _ = run
    sup = batch.supervision
    for name in (*_GATES, "flow"):
        sup = sup.with_flag(name, torch.tensor([False, False]))
    none = compute_losses(out, batch.with_supervision(sup), cfg)
    assert all(t.samples == 0 and float(t.value) == 0.0 for _, t in none.terms())
    assert float(none.total) == 0.0 and none.total.requires_grad
    with_flow = compute_losses(out, batch.with_supervision(sup.with_flag("flow", torch.tensor([True, True]))), cfg)
    assert with_flow.flow.samples >= 1 and float(with_flow.total) > 0     # the flow gate opens on its own
    grads = torch.autograd.grad(none.total, out.waypoints, retain_graph=True)
    assert all(torch.isfinite(g).all() for g in grads)


def test_future_scene_loss_reaches_the_waypoints(run):
    cfg, batch, out, _ = run
    losses = compute_losses(out, batch, cfg)
    assert losses.future_occupancy.samples == 2
    g, = torch.autograd.grad(losses.future_occupancy.value, out.plan.waypoints, retain_graph=True)
    steps = [k - 1 for k in cfg.loss.future_loss_steps]
    assert g[:, steps].abs().sum() > 0 and torch.isfinite(g).all()
    other = [k for k in range(6) if k not in steps]
    assert g[:, other].abs().sum() == 0      # unsupervised steps get nothing from this term


def test_unknown_class_voxels_supervise_geometry_only():
    g = torch.Generator().manual_seed(0)
    field = torch.rand(1, 4, 4, 2, 16, generator=g)
    lp = occupancy_log_probs(field)
    labels = torch.full((1, 4, 4, 2), 255)
    labels[0, 0, 0, 0] = 0                          # ignore
    valid = torch.ones(1, 4, 4, 2, dtype=torch.bool)
    res = occupancy_loss(lp, labels, valid)
    geom = labels[0] == 255
    expected = -torch.logsumexp(lp[0][geom][:, :16], dim=-1).mean()
    torch.testing.assert_close(res.ce[0], expected)
    assert float(res.lovasz[0]) == 0.0 and bool(res.has[0])
    # Permuting the semantic channels changes nothing for geometry-only labels.
    res2 = occupancy_loss(occupancy_log_probs(field.flip(-1)), labels, valid)
    torch.testing.assert_close(res2.ce, res.ce)
    empty = occupancy_loss(lp, labels, torch.zeros_like(valid))
    assert not bool(empty.has[0]) and float(empty.ce[0]) == 0.0


def test_lovasz_matches_reference_and_is_zero_when_perfect():
    g = torch.Generator().manual_seed(1)
    probs = torch.softmax(torch.randn(60, 6, generator=g, dtype=torch.float64), -1)
    target = torch.randint(0, 5, (60,), generator=g)
    torch.testing.assert_close(lovasz_softmax(probs, target), lovasz_softmax_reference(probs, target))
    perfect = torch.nn.functional.one_hot(target, 6).to(torch.float64)
    assert float(lovasz_softmax(perfect, target)) == 0.0


def test_label_pooling_rule_brute_force():
    g = torch.Generator().manual_seed(2)
    lab = torch.randint(0, 18, (2, 8, 6, 4), generator=g)
    lab[lab == 5] = 255
    val = torch.rand(2, 8, 6, 4, generator=g) > 0.2
    out, pv = pool_labels(lab, val, (2, 2, 2))
    for b, i, j, k in itertools.product(range(2), range(4), range(3), range(2)):
        blk = lab[b, 2 * i:2 * i + 2, 2 * j:2 * j + 2, 2 * k:2 * k + 2]
        vb = val[b, 2 * i:2 * i + 2, 2 * j:2 * j + 2, 2 * k:2 * k + 2]
        vals = blk[vb].tolist()
        occ = [x for x in vals if 1 <= x <= 16]
        if occ:
            most = max(occ.count(c) for c in occ)
            want = min(c for c in occ if occ.count(c) == most)
        else:
            want = OCC_UNKNOWN if OCC_UNKNOWN in vals else (OCC_EMPTY if OCC_EMPTY in vals else 0)
        assert int(out[b, i, j, k]) == want and bool(pv[b, i, j, k]) == bool(vb.any())


def test_hungarian_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    cost = torch.rand(5, 3, generator=g)
    rows, cols = hungarian_match(cost)
    best = min(itertools.permutations(range(5), 3), key=lambda p: sum(float(cost[p[c], c]) for c in range(3)))
    assert sorted(zip(cols.tolist(), rows.tolist())) == sorted(enumerate(best))
    e_rows, e_cols = hungarian_match(torch.zeros(4, 0))
    assert e_rows.numel() == 0 and e_cols.numel() == 0


def test_map_orders_are_permutation_invariant():
    xs = torch.linspace(0, 19, 20)
    open_line = torch.stack([xs, 0.5 * xs], -1)
    square = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    t = torch.linspace(0, 4, 20)
    a = torch.minimum(t.floor().long(), torch.tensor(3))
    ring = square[a] + (t - a)[:, None] * (square[(a + 1) % 4] - square[a])
    orders = polyline_orders(torch.stack([open_line, ring]))
    assert orders.shape == (2, 38, 20, 2)
    def min_l1(pred, k):
        return float((orders[k] - pred).abs().mean(dim=(-1, -2)).min())
    assert min_l1(open_line.flip(0), 0) == 0.0
    shifted = torch.cat([ring[5:-1], ring[:6]])           # start elsewhere on the ring, still closed
    assert min_l1(shifted, 1) < 1e-6 and min_l1(shifted.flip(0), 1) < 1e-6
    assert min_l1(torch.roll(open_line, 3, 0), 0) > 0.1   # an open polyline is not cyclic


def test_detection_loss_zero_box_error_for_perfect_boxes():
    boxes = torch.tensor([[5.0, 2.0, 0.8, 4.5, 1.9, 1.6, 0.3], [-8.0, 1.0, 0.9, 0.7, 0.7, 1.8, -2.0]])
    vel = torch.tensor([[3.0, 1.0], [0.0, 0.5]])
    labels = torch.tensor([0, 8])
    q = 4
    centers = torch.zeros(1, q, 3)
    centers[0, 1], centers[0, 3] = boxes[0, :3], boxes[1, :3]
    log_sizes = torch.zeros(1, q, 3)
    log_sizes[0, 1], log_sizes[0, 3] = boxes[0, 3:6].log(), boxes[1, 3:6].log()
    sincos = torch.zeros(1, q, 2)
    sincos[0, :, 1] = 1.0
    sincos[0, 1] = torch.stack([boxes[0, 6].sin(), boxes[0, 6].cos()])
    sincos[0, 3] = torch.stack([boxes[1, 6].sin(), boxes[1, 6].cos()])
    velo = torch.zeros(1, q, 2)
    velo[0, 1], velo[0, 3] = vel[0], vel[1]
    logits = torch.full((1, q, 10), -5.0)
    det = DetectionOutput(logits, centers, log_sizes, sincos, velo, torch.zeros(1, q, 8))
    valid = torch.tensor([True, True])
    match = match_boxes(det, 0, boxes, vel, labels, valid, 2.0, 0.25, 0.25, 2.0)
    assert sorted(zip(match.query.tolist(), match.target.tolist())) == [(1, 0), (3, 1)]
    cls, box = detection_loss_sample(det, 0, match, boxes, vel, labels, 0.2, 0.25, 2.0)
    assert float(box) < 1e-5 and float(cls) > 0


def test_motion_winner_takes_all_and_planning_wraps_yaw():
    from model.losses.detection_loss import BoxMatch

    gt_boxes = torch.zeros(1, 7)
    gt_future = torch.stack([torch.arange(1, 7.0), torch.zeros(6)], -1)[None]       # (1, 6, 2)
    mask = torch.ones(1, 6, dtype=torch.bool)
    rel = torch.zeros(1, 2, 3, 6, 2)
    rel[0, 1, 2] = gt_future[0]                                                       # mode 2 is exact
    motion = MotionOutput(torch.zeros(1, 2, 8), torch.zeros(1, 2, 3), rel, rel)
    match = BoxMatch(torch.tensor([1]), torch.tensor([0]), 1)
    reg, cls = motion_loss_sample(motion, 0, match, gt_boxes, gt_future, mask)
    assert float(reg) == 0.0 and math.isclose(float(cls), math.log(3), rel_tol=1e-6)
    pred = torch.tensor([[1.0, 0.0, math.pi - 0.01]] * 6)
    target = torch.tensor([[1.0, 0.0, -math.pi + 0.01]] * 6)
    loss = planning_loss_sample(pred, target, torch.ones(6, dtype=torch.bool), 1.0)
    assert float(loss) < 0.03


def test_flow_target_is_constant_velocity_of_the_label_voxel():
    from datatools.grid import GridSpec
    from model.losses.flow_loss import flow_loss_sample

    grid = GridSpec((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (1.0, 1.0, 1.0))
    sem = torch.full(grid.shape, OCC_EMPTY)
    sem[2, 2, 1] = 4                                         # a car voxel around (0.5, 0.5, 0.5)
    flow = torch.zeros(*grid.shape, 3)
    flow[2, 2, 1] = torch.tensor([2.0, -1.0, 0.0])
    means = torch.tensor([[0.4, 0.6, 0.5], [-1.5, -1.5, 0.0]])
    disp = (torch.tensor([2.0, -1.0, 0.0]) * 0.5 * torch.arange(1, 7.0)[:, None])[None].repeat(2, 1, 1)
    assert float(flow_loss_sample(means, disp, sem, flow, grid, 0.5)) == 0.0
    assert float(flow_loss_sample(means, disp + 1.0, sem, flow, grid, 0.5)) == pytest.approx(1.0)
    assert flow_loss_sample(means[1:], disp[1:], sem, flow, grid, 0.5) is None


def test_future_representation_term_is_off_by_default_and_runs_when_weighted(run):
    cfg, batch, out, model = run
    assert cfg.loss.future_repr_weight == 0.0    # the shards carry no future images (docs/model.md)
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, future_repr_weight=0.5))
    images = batch.images[:, None].repeat(1, 2, 1, 1, 1, 1)          # two future keyframes' images
    proj = batch.img_from_ego[:, None].repeat(1, 2, 1, 1, 1)
    ref = model.future_reference(images, proj, torch.tensor([[True, True], [False, True]]))
    assert len(ref.gaussians) == 2 and not ref.gaussians[0].means.requires_grad
    losses = compute_losses(out, batch, cfg, future_reference=ref)
    term = losses.future_representation
    assert term.samples == 2 and torch.isfinite(term.value) and term.value.requires_grad   # step 2 is supervised
    g, = torch.autograd.grad(term.value, out.plan.waypoints, retain_graph=True)
    assert g[:, 1].abs().sum() > 0
    ref1 = type(ref)(ref.gaussians, torch.tensor([[False, False], [True, True]]))
    assert compute_losses(out, batch, cfg, future_reference=ref1).future_representation.samples == 1


def test_class_weights_from_counts():
    from model.losses.occupancy_loss import class_weights_from_counts

    counts = [10] * 16 + [10_000]
    w = class_weights_from_counts(counts)
    assert len(w) == NUM_OCC_CHANNELS and abs(sum(w) / NUM_OCC_CHANNELS - 1) < 1e-9
    assert w[16] < w[0] and w[0] == w[5]                 # frequent empty weighs less than rare classes
    cfg = build_config("tiny", {"loss.occ_class_weights": ",".join(f"{x:.6f}" for x in w)})
    assert len(cfg.loss.occ_class_weights) == NUM_OCC_CHANNELS
    with pytest.raises(ValueError, match="17 counts"):
        class_weights_from_counts([1, 2])


def test_the_term_table_names_the_output_fields_and_the_weights():
    from model.config import LossConfig
    from model.losses.total import LOSS_TERMS, LossOutput
    from model.train.loop import LOSS_TERMS as LOGGED_TERMS

    names = tuple(t.name for t in LOSS_TERMS)
    assert len(set(names)) == len(names)
    assert tuple(f.name for f in dataclasses.fields(LossOutput)) == ("total",) + names
    out = LossOutput(total=torch.zeros(()), **{n: object() for n in names})
    assert tuple(n for n, _ in out.terms()) == names == LOGGED_TERMS
    weights = {f.name for f in dataclasses.fields(LossConfig)}
    assert all(t.weight in weights for t in LOSS_TERMS)
    flags = {n for ts in _GATES.values() for n in ts}
    assert {t.name for t in LOSS_TERMS if t.flag is not None} == flags | {"flow"}
    assert all(t.name in _GATES[t.flag] for t in LOSS_TERMS if t.flag in _GATES)
