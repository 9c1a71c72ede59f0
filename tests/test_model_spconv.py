"""spconv on CPU: backward works (the stream fix) and matches dense convolution; duplicate merge rule."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from model.nn.sparse_voxels import gather_sites, scatter_mean, voxelize_sites
from model.nn.spconv_compat import ensure_spconv_cpu_backward, spconv


def test_subm_conv3d_backward_matches_dense_conv_at_active_sites():
    ensure_spconv_cpu_backward()   # idempotent
    g = torch.Generator().manual_seed(0)
    coords = torch.unique(torch.randint(0, 6, (40, 3), generator=g), dim=0)
    idx = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1).int()
    feats = torch.randn(len(coords), 3, generator=g, dtype=torch.float64, requires_grad=True)
    conv = spconv.SubMConv3d(3, 2, 3, padding=1, bias=False).double()
    out = conv(spconv.SparseConvTensor(feats, idx, [6, 6, 6], 1))
    upstream = torch.randn(out.features.shape, generator=g, dtype=torch.float64)
    (out.features * upstream).sum().backward()
    # Dense reference: zero everywhere but the active sites, conv3d, read back at the sites.
    dense_in = torch.zeros(1, 3, 6, 6, 6, dtype=torch.float64)
    feats_ref = feats.detach().clone().requires_grad_()
    dense_in[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats_ref.T
    w = conv.weight.detach().clone().requires_grad_()
    dense = F.conv3d(dense_in, w.permute(0, 4, 1, 2, 3), padding=1)
    ref = dense[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T
    torch.testing.assert_close(out.features.detach(), ref.detach())
    (ref * upstream).sum().backward()
    torch.testing.assert_close(feats.grad, feats_ref.grad)
    torch.testing.assert_close(conv.weight.grad, w.grad)


def test_subm_conv4d_and_pooling_backward_on_cpu():
    g = torch.Generator().manual_seed(1)
    coords = torch.unique(torch.randint(0, 5, (60, 4), generator=g), dim=0)
    idx = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1).int()
    feats = torch.randn(len(coords), 4, generator=g, requires_grad=True)
    st = spconv.SparseConvTensor(feats, idx, [5, 5, 5, 5], 1)
    out = spconv.SubMConv4d(4, 4, 3, padding=1)(st)
    out.features.square().sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all() and feats.grad.abs().sum() > 0
    f3 = torch.randn(len(coords), 4, generator=g, requires_grad=True)
    st3 = spconv.SparseConvTensor(f3, idx[:, [0, 1, 2, 3]].contiguous(), [5, 5, 5], 1)
    pooled = spconv.SparseMaxPool3d((1, 1, 5), (1, 1, 5))(spconv.SparseConv3d(4, 4, 3, 2, 1)(st3))
    pooled.features.sum().backward()
    assert f3.grad is not None and torch.isfinite(f3.grad).all()


def test_duplicate_sites_merge_by_mean_and_read_back():
    coords = torch.tensor([[1, 1, 1], [1, 1, 1], [2, 0, 1], [9, 9, 9], [1, 1, 1]])
    batch = torch.tensor([0, 0, 0, 0, 1])
    sites = voxelize_sites(coords, batch, (4, 4, 4), 2)
    assert sites.indices.tolist() == [[0, 1, 1, 1], [0, 2, 0, 1], [1, 1, 1, 1]]
    assert sites.inverse.tolist() == [0, 0, 1, -1, 2]
    feats = torch.tensor([[1.0], [3.0], [5.0], [7.0], [9.0]])
    merged = scatter_mean(feats, sites)
    assert merged[:, 0].tolist() == [2.0, 5.0, 9.0]
    assert gather_sites(merged, sites)[:, 0].tolist() == [2.0, 2.0, 5.0, 0.0, 9.0]


def test_cpu_results_do_not_depend_on_thread_count():
    """spconv's multi-threaded CPU conv path races (wrong, changing outputs); the shim serialises it."""
    g = torch.Generator().manual_seed(2)
    n = 3000
    coords = torch.stack([torch.zeros(n, dtype=torch.long)] + [torch.randint(0, s, (n,), generator=g)
                                                               for s in (50, 50, 4)], 1)
    idx = torch.unique(coords, dim=0).int()
    feats = torch.randn(len(idx), 64, generator=g)
    conv = spconv.SubMConv3d(64, 64, 3, padding=1, bias=False)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with torch.no_grad():
            outs = [conv(spconv.SparseConvTensor(feats, idx, [50, 50, 4], 1)).features for _ in range(3)]
        assert torch.get_num_threads() == 2           # restored after each op
        torch.set_num_threads(1)
        with torch.no_grad():
            serial = conv(spconv.SparseConvTensor(feats, idx, [50, 50, 4], 1)).features
    finally:
        torch.set_num_threads(threads)
    for o in outs:
        assert torch.equal(o, serial)


def test_installed_build_is_what_the_setup_table_says_and_the_cuda_error_names_the_fix():
    from spconv.cppconstants import CPU_ONLY_BUILD

    from cli.wheels import SPCONV_BUILDS, installed_spconv
    from model.nn.spconv_compat import cpu_build_on_cuda_error

    (name,) = [n for n in installed_spconv() if n != "spconv-triton"]   # spconv-triton has its own module
    build = next(b for b in SPCONV_BUILDS if b.package == name)
    assert CPU_ONLY_BUILD == (build.cuda is None)
    msg = str(cpu_build_on_cuda_error("12.4"))
    assert "CPU-only build" in msg and "CUDA 12.4" in msg and "cli.wheels check" in msg
