"""Camera depth from the label store to the training batch: build-occ -> shard -> decode gives the
label's arrays, and packing (with and without augmentation) keeps every point on ``img_from_ego``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from datatools.records import CAMERA_CHANNELS
from model.data.packed import concat_packed, pack_samples

TOKEN = "e93e98b63d3b40209056d129dc53ceee"
IMAGE_HW = (256, 448)


@pytest.fixture(scope="module")
def built(realdata_dir, tmp_path_factory):
    """The real keyframe's label store and shards (built by build-occ and shard), and its decoded sample."""
    from labels.build import BuildOptions, build_occ
    from labels.config import OccConfig
    from shards.build import ShardConfig, write_shards
    from shards.reader import open_shards

    tmp = tmp_path_factory.mktemp("depth")
    root = realdata_dir / "nuscenes-keyframe"
    assert build_occ(OccConfig(), root, "v1.0-mini", tmp / "labels", BuildOptions(workers=1), progress=False).ok
    write_shards(ShardConfig(root, "v1.0-mini", tmp / "labels", tmp / "shards", split="train", progress=False))
    (sample,) = list(open_shards(tmp / "shards"))
    return tmp, sample


@pytest.mark.slow
def test_build_shard_decode_round_trip_keeps_the_depth_arrays(built):
    from shards.inspect import inspect_shards
    from shards.verify import verify_shards

    tmp, sample = built
    assert sample.supervision.camera_depth and sample.depth is not None
    with np.load(tmp / "labels" / "scene-0001" / TOKEN / "depth.npz", allow_pickle=False) as z:
        stored = {k: z[k] for k in z.files}
    assert list(stored) == ["points", "camera", "semantics", "image_hw"]
    for name, value in stored.items():
        got = getattr(sample.depth, name)
        assert got.dtype == value.dtype and got.tobytes() == value.tobytes(), name
    assert len(stored["points"]) > 10_000
    assert verify_shards(tmp / "shards", progress=False).ok
    assert "camera_depth" in inspect_shards(tmp / "shards").describe()


def _ego_points(sample) -> np.ndarray:
    """The label's points back in the keyframe ego frame, through the original cameras' geometry."""
    d, calib = sample.depth, sample.calib
    out = np.zeros((len(d.camera), 3))
    for k in np.unique(d.camera):
        sel = d.camera == k
        uvd = d.points[sel].astype(np.float64)
        ray = np.column_stack([uvd[:, :2], np.ones(sel.sum())]) @ np.linalg.inv(calib.intrinsics[k]).T
        cam = ray * uvd[:, 2:3]
        out[sel] = cam @ calib.ego_from_cam[k][:3, :3].T + calib.ego_from_cam[k][:3, 3]
    return out


def _check_on_projection(batch, i: int, sample) -> int:
    """Every valid point of sample ``i`` is its ego point projected by the batch's ``img_from_ego``;
    returns how many points left the image."""
    ego = _ego_points(sample)
    cam = batch.depth_camera[i].numpy()
    n = len(sample.depth.camera)
    assert (cam[n:] == -1).all() and (batch.depth_semantics[i, n:] == 0).all()
    valid = np.flatnonzero(cam[:n] >= 0)
    assert (cam[valid] == sample.depth.camera[valid]).all()
    assert (batch.depth_semantics[i].numpy()[valid] == sample.depth.semantics[valid]).all()
    proj = batch.img_from_ego[i].double().numpy()[cam[valid]]  # (V, 4, 4)
    p = np.einsum("vij,vj->vi", proj, np.column_stack([ego[valid], np.ones(len(valid))]))
    uv = p[:, :2] / p[:, 2:3]
    pts = batch.depth_points[i].double().numpy()[valid]
    assert np.abs(uv - pts[:, :2]).max() < 0.02
    assert np.abs(p[:, 2] - pts[:, 2]).max() < 1e-3
    h, w = IMAGE_HW
    assert ((pts[:, 0] >= -0.5) & (pts[:, 0] < w - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] < h - 0.5)).all()
    return n - len(valid)


@pytest.mark.slow
def test_packed_depth_points_agree_with_img_from_ego_with_and_without_augmentation(built):
    _, sample = built
    plain = pack_samples([sample], IMAGE_HW, None).to("cpu")
    plain.validate()
    left = _check_on_projection(plain, 0, sample)
    assert left < 0.02 * len(sample.depth.camera)  # the evaluation crop keeps the bottom rows only
    rngs = [np.random.default_rng(s) for s in (3, 4)]
    augmented = pack_samples([sample, sample], IMAGE_HW, rngs, aug_scale=(0.9, 1.3), aug_flip=0.5).to("cpu")
    augmented.validate()
    assert not torch.equal(augmented.img_from_ego[0], augmented.img_from_ego[1])
    lost = [_check_on_projection(augmented, i, sample) for i in range(2)]
    assert max(lost) > 0  # a zoom crops points away: they are marked, not kept at wrong pixels


@pytest.mark.slow
def test_a_batch_mixing_samples_with_and_without_depth(built):
    _, sample = built
    without = dataclasses.replace(sample, depth=None,
                                  supervision=dataclasses.replace(sample.supervision, camera_depth=False))
    mixed = pack_samples([without, sample], IMAGE_HW, None).to("cpu")
    mixed.validate()
    assert mixed.supervision.camera_depth.tolist() == [False, True]
    assert mixed.supervision.occupancy.tolist() == [True, True]
    assert mixed.depth_points.shape == (2, len(sample.depth.camera), 3)
    assert (mixed.depth_camera[0] == -1).all() and (mixed.depth_semantics[0] == 0).all()
    assert (mixed.depth_points[0] == 0).all()
    _check_on_projection(mixed, 1, sample)

    none = pack_samples([without], IMAGE_HW, None)
    assert none.depth_points.shape == (1, 1, 3) and none.depth_camera.tolist() == [[-1]]
    joined = concat_packed([none, pack_samples([sample], IMAGE_HW, None)]).to("cpu")
    joined.validate()
    for name in ("depth_points", "depth_camera", "depth_semantics"):
        assert torch.equal(getattr(joined, name), getattr(mixed, name)), name
    assert joined.supervision.camera_depth.tolist() == [False, True]
    moved = joined.to("cpu")
    assert moved.depth_camera.dtype == torch.int64 and torch.equal(moved.depth_points, joined.depth_points)


def test_synthetic_batch_depth_points_lie_on_its_occupied_voxels():
    from model.config import build_config
    from model.data.synthetic import make_synthetic_batch

    cfg = build_config("tiny", {"model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2"})
    batch = make_synthetic_batch(cfg, batch_size=2, seed=1)
    batch.validate()
    assert batch.supervision.camera_depth.all()
    grid = cfg.model.label_grid
    for i in range(2):
        cam = batch.depth_camera[i]
        valid = cam >= 0
        assert valid.sum() > 100 and set(cam[valid].tolist()) == set(range(len(CAMERA_CHANNELS)))
        pts = batch.depth_points[i][valid].double()
        k = batch.intrinsics[i].double()[cam[valid]]
        ray = torch.linalg.solve(k, torch.cat([pts[:, :2], torch.ones(len(pts), 1, dtype=torch.float64)], 1)[..., None])
        p_cam = ray[..., 0] * pts[:, 2:3]
        e = batch.ego_from_cam[i].double()[cam[valid]]
        ego = (e[:, :3, :3] @ p_cam[..., None])[..., 0] + e[:, :3, 3]
        idx = torch.as_tensor(grid.points_to_index(ego.numpy()))
        sem = batch.occ_semantics[i][idx[:, 0], idx[:, 1], idx[:, 2]]
        assert torch.equal(sem, batch.depth_semantics[i][valid])
        assert (pts[:, 2] >= 1.0).all()


def test_validate_refuses_a_batch_without_depth_slots():
    from datatools.errors import DataError
    from model.config import build_config
    from model.data.synthetic import make_synthetic_batch

    cfg = build_config("tiny", {"model.label_grid.voxel_size": "1,1,1", "model.grid.voxel_size": "2,2,2"})
    batch = make_synthetic_batch(cfg, batch_size=1)
    empty = dataclasses.replace(batch, depth_points=batch.depth_points[:, :0], depth_camera=batch.depth_camera[:, :0],
                                depth_semantics=batch.depth_semantics[:, :0])
    with pytest.raises(DataError, match="Pmax"):
        empty.validate()
    with pytest.raises(DataError, match="depth_camera must be torch.int64"):
        dataclasses.replace(batch, depth_camera=batch.depth_camera.int()).validate()


@pytest.mark.slow
def test_the_eval_scores_the_lifter_cell_by_cell_against_the_nearest_points(built):
    """The lifter's report: its depth and class at each cell that holds a point, per the point's class,
    with the cells in camera order (cameras 0-2 told the right class, 3-5 a wrong one)."""
    from datatools.grid import DEFAULT_GRID
    from model.eval.scores import PassScores
    from model.losses.depth_loss import nearest_cell_points
    from model.nn.lifter import LiftOutput

    _, sample = built
    car = np.full_like(sample.depth.semantics, 4)                         # occupancy id 4: car
    sample = dataclasses.replace(sample, depth=dataclasses.replace(sample.depth, semantics=car))
    packed = pack_samples([sample], IMAGE_HW, None).to("cpu")
    cams, h, w, stride = len(CAMERA_CHANNELS), IMAGE_HW[0] // 8, IMAGE_HW[1] // 8, (8.0, 8.0)
    semantic = torch.zeros(1, cams, 16, h, w)
    semantic[0, :3, 3] = 1.0                                              # channel 3 = id 4
    semantic[0, 3:, 0] = 1.0
    lift = LiftOutput(torch.zeros(1, cams, 4, h, w), semantic, torch.full((1, cams, h, w), 10.0), stride)
    scores = PassScores(DEFAULT_GRID)
    scores.add_lifter(packed, lift)
    got = scores.lifter.result()
    near = nearest_cell_points(packed.depth_points[0], packed.depth_camera[0], packed.depth_semantics[0], (h, w),
                               stride, cams)
    assert got.cells == near.cell.numel() > 1000
    assert set(got.per_class) == {"car"}
    first_three = (near.cell // (h * w) < 3).float().mean().item()
    assert got.per_class["car"].class_accuracy == pytest.approx(first_three)
    assert 0 < first_three < 1
    assert got.median_error_m == pytest.approx(float(np.median(np.abs(10.0 - near.depth.numpy()))), rel=1e-6)
