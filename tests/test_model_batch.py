"""The training batch contract and the synthetic batch builder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from datatools.boxes import points_in_boxes
from datatools.classes import OCC_EMPTY
from datatools.errors import DataError
from datatools.supervision import SUPERVISION_FLAGS
from model.config import build_config
from model.data.batch import TENSOR_FIELDS, Batch, Supervision
from model.data.synthetic import make_synthetic_batch


@pytest.fixture(scope="module")
def cfg():
    return build_config("tiny", {"model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2"})


@pytest.fixture(scope="module")
def batch(cfg):
    return make_synthetic_batch(cfg, batch_size=2, seed=3)


def test_supervision_fields_are_the_flags():
    assert tuple(f.name for f in dataclasses.fields(Supervision)) == SUPERVISION_FLAGS
    assert tuple(f.name for f in dataclasses.fields(Batch))[:len(TENSOR_FIELDS)] == TENSOR_FIELDS
    sup = Supervision.from_flags([{"occupancy": True}, {"map": True, "planning": True}])
    assert sup.occupancy.tolist() == [True, False] and sup.map.tolist() == [False, True]
    with pytest.raises(ValueError, match="unknown supervision flags"):
        Supervision.from_flags([{"occupancy_sem": True}])


def test_synthetic_batch_follows_the_contract(cfg, batch):
    batch.validate()
    assert batch.grid_shape == cfg.model.label_grid.shape
    assert batch.images.shape == (2, 6, 3, *cfg.model.image_size)
    moved = batch.to("cpu")
    assert torch.equal(moved.occ_semantics, batch.occ_semantics) and moved.tokens == batch.tokens
    assert all(getattr(moved, n).dtype == getattr(batch, n).dtype for n in TENSOR_FIELDS)


def test_validate_names_the_field_and_samples(batch):
    bad = dataclasses.replace(batch, gt_labels=batch.gt_labels.to(torch.int32))
    with pytest.raises(DataError, match="gt_labels") as err:
        bad.validate()
    assert batch.tokens[0] in str(err.value)
    with pytest.raises(DataError, match="Nmax and Mmax"):
        dataclasses.replace(batch, gt_boxes=batch.gt_boxes[:, :0]).validate()


def test_synthetic_labels_agree_with_boxes_and_poses(cfg, batch):
    grid = cfg.model.label_grid
    for b in range(2):
        valid = batch.gt_box_mask[b]
        boxes = batch.gt_boxes[b][valid].numpy()
        occ = batch.occ_semantics[b].numpy()
        centres = grid.voxel_centers().reshape(-1, 3)
        inside = points_in_boxes(centres, boxes[:, :3], boxes[:, 3:6], boxes[:, 6])
        labels = batch.gt_labels[b][valid].numpy()
        hit = inside >= 0
        expect = np.where(labels[inside[hit]] == 0, 4, 7)
        assert hit.sum() > 0 and np.array_equal(occ.reshape(-1)[hit], expect)
        # future step 2: boxes moved by their velocity, labelled in the current ego frame (as the
        # label store resamples future occupancy); the pose ego_t <- ego_t+k carries the LiDAR to the waypoint.
        k = 2
        pose = batch.future_ego_from_ego[b, k - 1].double().numpy()
        moved = boxes.copy()
        moved[:, :2] += batch.gt_velocity[b][valid].numpy() * 0.5 * k
        inside = points_in_boxes(centres, moved[:, :3], moved[:, 3:6], moved[:, 6])
        hit = inside >= 0
        fut = batch.future_semantics[b, k - 1].numpy().reshape(-1)
        assert hit.sum() > 0 and np.array_equal(fut[hit], np.where(labels[inside[hit]] == 0, 4, 7))
        lidar = pose @ batch.ego_from_lidar[b].double().numpy()       # waypoints track the LiDAR origin
        np.testing.assert_allclose(batch.ego_future[b, k - 1, :2].numpy(), lidar[:2, 3], atol=1e-5)
        lateral = float(batch.ego_future[b, -1, 1])
        expect = 1 if lateral > 2 else (0 if lateral < -2 else 2)
        assert int(batch.command[b]) == expect
    assert (batch.occ_semantics == 0).any() and (batch.occ_semantics == OCC_EMPTY).any()
    assert not batch.mask_camera.all() and batch.mask_camera.any()


def test_pin_memory_round_trip(batch):
    if not torch.cuda.is_available():
        pytest.skip("pinned memory needs a CUDA device")
    pinned = batch.pin_memory()
    assert pinned.images.is_pinned() and pinned.supervision.occupancy.is_pinned()
