"""Gaussian-to-voxel splatting: equality with the dense reference (values and gradients), chunk
invariance and bounds, rigid-transform equivariance, and the empty-class rule."""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from datatools.classes import OCC_EMPTY
from datatools.grid import GridSpec
from model.nn.gaussians import GaussianSet
from model.nn.occupancy import EMPTY_CHANNEL, occupancy_classes, occupancy_log_probs
from model.nn.quaternion import quaternion_multiply, yaw_to_quaternion
from model.nn.splat import _iter_pairs, gaussian_boxes, splat, splat_dense_reference

GRID = GridSpec((-4.0, -4.0, -2.0), (4.0, 4.0, 2.0), (0.5, 0.5, 0.5))


def _random_gaussians(b: int, n: int, c: int, smin: float, smax: float, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(GRID.range_min, dtype=dtype), torch.tensor(GRID.range_max, dtype=dtype)
    # Means may fall slightly outside the grid: boxes clipped at the border must still agree.
    means = lo - 0.5 + torch.rand(b, n, 3, generator=g, dtype=dtype) * (hi - lo + 1.0)
    scales = smin + (smax - smin) * torch.rand(b, n, 3, generator=g, dtype=dtype)
    rots = torch.randn(b, n, 4, generator=g, dtype=dtype)
    opac = torch.rand(b, n, generator=g, dtype=dtype)
    vals = torch.rand(b, n, c, generator=g, dtype=dtype)
    return [t.requires_grad_() for t in (means, scales, rots, opac, vals)]


@pytest.mark.parametrize("max_radius, chunk", [(8, 1_000_000), (2, 7), (3, 1)])
def test_splat_equals_dense_reference_values_and_gradients(max_radius, chunk):
    """``max_radius=2`` clips many boxes (the reference applies the same rule); chunks of 7 and 1 pairs
    force every Gaussian into its own chunk."""
    xs = _random_gaussians(2, 25, 4, 0.15, 1.0, seed=max_radius)
    out = splat(*xs, grid=GRID, cutoff_sigma=2.5, max_radius=max_radius, chunk_pairs=chunk)
    ref = splat_dense_reference(*xs, grid=GRID, cutoff_sigma=2.5, max_radius=max_radius)
    assert out.shape == (2, 16, 16, 8, 4)
    assert ref.abs().max() > 0.1
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)
    upstream = torch.randn_like(out)
    got = torch.autograd.grad((out * upstream).sum(), xs)
    want = torch.autograd.grad((ref * upstream).sum(), xs)
    for name, a, b in zip(("means", "scales", "rotations", "opacities", "values"), got, want):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10, msg=name)


def test_splat_gradcheck_small():
    xs = _random_gaussians(1, 3, 2, 0.4, 0.9, seed=11)
    grid = GridSpec((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (0.5, 0.5, 0.5))
    fn = lambda m, s, r, a, v: splat(m, s, r, a, v, grid, 2.0, 3, 50)   # noqa: E731
    # Keep the means away from the grid: gradcheck's finite differences would jump a box boundary.
    with torch.no_grad():
        xs[0].clamp_(-1.5, 1.5)
    assert torch.autograd.gradcheck(fn, xs, eps=1e-6, atol=1e-5, fast_mode=True)


def test_chunks_respect_the_pair_budget():
    m, s, r, a, v = (x.detach() for x in _random_gaussians(1, 40, 3, 0.2, 1.0, seed=5))
    gs = GaussianSet(m, s, r, a, v, v)
    cov = gs.covariances()[0]
    centre, radius = gaussian_boxes(m[0], cov, GRID, 3.0, 4)
    sizes = []
    for _ids, flat, _d, _g in _iter_pairs(m[0], gs.precisions()[0], centre, radius, torch.zeros(40, dtype=torch.long),
                                       GRID, 9.0, 300):
        k = flat.shape[1]
        assert flat.shape[0] * k <= max(300, k)
        assert flat.min() >= 0 and flat.max() < GRID.num_voxels
        sizes.append(flat.numel())
    assert len(sizes) > 3


def test_rigid_transform_exact_on_voxel_aligned_motion():
    """A 90° yaw about the grid centre maps voxel centres onto voxel centres: the splat of the
    rotated Gaussians equals the rotated field exactly, box clipping included."""
    m, s, r, a, v = (x.detach() for x in _random_gaussians(1, 30, 3, 0.2, 1.2, seed=2))
    yaw = torch.tensor(math.pi / 2, dtype=m.dtype)
    rot = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=m.dtype)
    m2 = m @ rot.T
    r2 = quaternion_multiply(yaw_to_quaternion(yaw).expand(1, 30, 4), r / r.norm(dim=-1, keepdim=True))
    f = splat(m, s, r, a, v, GRID, 3.0, 3)
    f2 = splat(m2, s, r2, a, v, GRID, 3.0, 3)
    # F2(x, y) = F(y, -x): index i <-> x, j <-> y, and -x <-> X - 1 - i.
    expected = f[0].permute(1, 0, 2, 3).flip(0)
    torch.testing.assert_close(f2[0], expected, rtol=1e-9, atol=1e-12)


def test_rigid_transform_general_within_interpolation_tolerance():
    """30° yaw and a 1.3 m shift: the splat of the moved Gaussians matches the original field
    resampled (trilinear) at the inverse-moved voxel centres, for smooth (σ >= 3 voxels) Gaussians
    (measured: 1.2 % relative L1)."""
    g = torch.Generator().manual_seed(4)
    n = 12
    m = (torch.rand(1, n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([3.0, 3.0, 1.0], dtype=torch.float64)
    s = 1.5 + 0.5 * torch.rand(1, n, 3, generator=g, dtype=torch.float64)
    r = torch.randn(1, n, 4, generator=g, dtype=torch.float64)
    a = torch.rand(1, n, generator=g, dtype=torch.float64)
    v = torch.rand(1, n, 2, generator=g, dtype=torch.float64)
    yaw = math.radians(30.0)
    rot = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]],
                       dtype=torch.float64)
    shift = torch.tensor([1.3, -0.4, 0.2], dtype=torch.float64)
    r2 = quaternion_multiply(yaw_to_quaternion(torch.tensor(yaw, dtype=torch.float64)).expand(1, n, 4),
                             r / r.norm(dim=-1, keepdim=True))
    big = GridSpec((-8.0, -8.0, -4.0), (8.0, 8.0, 4.0), (0.5, 0.5, 0.5))
    f = splat(m, s, r, a, v, big, 3.0, 32)[0]
    f2 = splat(m @ rot.T + shift, s, r2, a, v, big, 3.0, 32)[0]
    centres = torch.as_tensor(big.voxel_centers(), dtype=torch.float64)          # (X, Y, Z, 3)
    back = (centres - shift) @ rot                                                # R^T (x - t)
    lo, hi = torch.tensor(big.range_min, dtype=torch.float64), torch.tensor(big.range_max, dtype=torch.float64)
    norm = 2 * (back - lo) / (hi - lo) - 1                                        # align_corners=False
    # grid_sample's (x, y, z) order indexes (W, H, D): the field is stored (X, Y, Z) -> as (D=X, H=Y, W=Z).
    sample = F.grid_sample(f.permute(3, 0, 1, 2)[None], norm.flip(-1)[None], mode="bilinear",
                           padding_mode="zeros", align_corners=False)[0].permute(1, 2, 3, 0)
    inner = (back.abs() < torch.tensor([7.0, 7.0, 3.0], dtype=torch.float64)).all(-1)
    err = (sample - f2)[inner].abs().sum() / f2[inner].abs().sum()
    assert f2.abs().sum() > 1.0
    assert err < 0.03, float(err)


def test_empty_rule():
    field = torch.zeros(4, 16)
    field[1, 3] = 5.0                       # dense, one class
    field[2, 3], field[2, 7] = 0.02, 0.02   # faint, two classes
    lp = occupancy_log_probs(field)
    p = lp.exp()
    torch.testing.assert_close(p.sum(-1), torch.ones(4))
    assert p[0, EMPTY_CHANNEL] > 0.999 and occupancy_classes(lp)[0] == OCC_EMPTY
    assert occupancy_classes(lp)[1] == 4 and p[1, EMPTY_CHANNEL] < 0.01
    torch.testing.assert_close(p[2, 3], p[2, 7])
    assert torch.isfinite(lp).all()
