"""Gaussian-to-voxel splatting, pure PyTorch, memory bounded by a chunk size.

For every voxel centre ``x_v`` of a grid and every value channel ``c``::

    field[v, c] = Σ_i  α_i · values[i, c] · exp(-½ dᵀ Σ_i⁻¹ d),   d = x_v - μ_i,

over the Gaussians ``i`` that *reach* ``v``. Gaussian ``i`` reaches ``v`` when both hold:

1. ``v`` lies in the Gaussian's box: ``|v_a - c_ia| <= r_ia`` on every axis ``a``, where ``c_i`` is
   the voxel holding ``μ_i`` and ``r_ia = min(floor(k·sqrt(Σ_i,aa) / voxel_a + ½), max_radius)``
   (the box of the k-σ ellipsoid, capped at ``max_radius`` voxels);
2. the Mahalanobis distance is within the cutoff: ``dᵀ Σ_i⁻¹ d <= k²``.

Without the cap, (1) never removes a pair that (2) keeps, so the sum is exactly "over Gaussians within
k σ". The cap bounds the work per Gaussian: Gaussians larger than ``max_radius`` voxels are cut at
their box.

Nothing of size Gaussians × voxels is materialised: each Gaussian enumerates the voxels of its own box;
Gaussians are grouped by box size, pairs are generated for a run of Gaussians at a time (at most
``chunk_pairs`` pairs; one Gaussian may exceed it) and reduced into the field with ``index_add_``. The backward pass recomputes the
pairs chunk by chunk instead of keeping them, so memory stays bounded by the chunk in both passes.
Gradients reach means, precisions (hence scales and rotations), opacities and values.
:func:`splat_dense_reference` is the naive all-pairs version used by the tests.
"""

from __future__ import annotations

import torch
from torch import Tensor

from datatools.grid import GridSpec
from model.nn.gaussians import GaussianSet

__all__ = ["splat", "splat_gaussians", "splat_dense_reference", "gaussian_boxes", "expected_pairs"]


def gaussian_boxes(means: Tensor, covariances: Tensor, grid: GridSpec, cutoff_sigma: float,
                   max_radius: int) -> tuple[Tensor, Tensor]:
    """Centre voxel and box half-widths of each Gaussian (no gradient: they are integers).

    Args:
        means: ``(..., 3)`` metres, grid frame.
        covariances: ``(..., 3, 3)`` m².
    Returns:
        ``centre`` ``(..., 3)`` int64 voxel index of the mean (may lie outside the grid) and
        ``radius`` ``(..., 3)`` int64 half-widths in voxels, in ``[0, max_radius]``.
    """
    with torch.no_grad():
        lo = torch.tensor(grid.range_min, dtype=means.dtype, device=means.device)
        vs = torch.tensor(grid.voxel_size, dtype=means.dtype, device=means.device)
        centre = torch.floor((means - lo) / vs).to(torch.int64)
        extent = cutoff_sigma * torch.sqrt(torch.diagonal(covariances, dim1=-2, dim2=-1).clamp_min(0))
        radius = torch.floor(extent / vs + 0.5).clamp(0, max_radius).to(torch.int64)
    return centre, radius


def splat(means: Tensor, scales: Tensor, rotations: Tensor, opacities: Tensor, values: Tensor,
          grid: GridSpec, cutoff_sigma: float = 3.0, max_radius: int = 4,
          chunk_pairs: int = 250_000) -> Tensor:
    """Splat Gaussians onto every voxel centre of ``grid``.

    Args:
        means: ``(B, N, 3)`` metres, grid frame.
        scales: ``(B, N, 3)`` standard deviations (m), > 0.
        rotations: ``(B, N, 4)`` quaternions (w, x, y, z), normalised here.
        opacities: ``(B, N)``.
        values: ``(B, N, C)`` per-Gaussian values (semantic probabilities for occupancy).
        grid: the voxel grid (fields are evaluated at voxel centres).
        cutoff_sigma: ``k``, the Mahalanobis cutoff.
        max_radius: cap (voxels) on a Gaussian's box half-width.
        chunk_pairs: pairs generated at once (memory bound).
    Returns:
        ``(B, X, Y, Z, C)`` field, dtype of ``values``.
    """
    gs = GaussianSet(means, scales, rotations, opacities, values, values)
    return _splat_impl(means, gs.precisions(), gs.covariances(), opacities, values, grid, cutoff_sigma,
                       max_radius, chunk_pairs)


def splat_gaussians(gaussians: GaussianSet, grid: GridSpec, cutoff_sigma: float = 3.0, max_radius: int = 4,
                    chunk_pairs: int = 250_000) -> Tensor:
    """Splat the softmax semantics of a :class:`GaussianSet`: ``(B, X, Y, Z, 16)`` field whose channel
    sum is the density ``Σ α g`` (see :mod:`model.nn.occupancy` for the class probabilities)."""
    return _splat_impl(gaussians.means, gaussians.precisions(), gaussians.covariances(), gaussians.opacities,
                       gaussians.semantic_probs(), grid, cutoff_sigma, max_radius, chunk_pairs)


def _splat_impl(means: Tensor, precisions: Tensor, covariances: Tensor, opacities: Tensor, values: Tensor,
                grid: GridSpec, cutoff_sigma: float, max_radius: int, chunk_pairs: int) -> Tensor:
    b, n, _ = means.shape
    c = values.shape[-1]
    # Fields are accumulated in at least float32 (half-precision sums over many Gaussians drift, and
    # autocast may hand us fp16 means).
    dtype = torch.promote_types(values.dtype, torch.float32)
    centre, radius = gaussian_boxes(means.to(dtype), covariances.to(dtype), grid, cutoff_sigma, max_radius)
    num_vox = grid.num_voxels
    batch_offset = (torch.arange(b, device=means.device, dtype=torch.int64) * num_vox)[:, None].expand(b, n)
    out = _SplatFunction.apply(
        means.reshape(b * n, 3).to(dtype), precisions.reshape(b * n, 3, 3).to(dtype),
        opacities.reshape(b * n).to(dtype), values.reshape(b * n, c).to(dtype),
        centre.reshape(b * n, 3), radius.reshape(b * n, 3), batch_offset.reshape(b * n),
        grid, float(cutoff_sigma) ** 2, int(chunk_pairs), b * num_vox,
    )
    return out.reshape(b, *grid.shape, c)


class _SplatFunction(torch.autograd.Function):
    """Chunked splat with a hand-written backward that regenerates the pairs per chunk.

    Per pair (Gaussian i, voxel v): ``q = dᵀ P d``, ``g = exp(-q/2)``, ``w = α g``,
    ``field[v] += w · s_i``. With ``G_v`` the incoming gradient and ``a = G_v · s_i``, ``t = w a``:
    ``∂s_i += Σ_v w G_v``, ``∂α_i += Σ_v g a``, ``∂μ_i += P_i Σ_v t d``, ``∂P_i += -½ Σ_v t d dᵀ``
    (the sums over a Gaussian's voxels are moments, so the 3x3 matrices never go per pair).
    """

    @staticmethod
    def forward(ctx, means, precisions, opacities, values, centre, radius, batch_offset, grid, cutoff_sq,
                chunk_pairs, total_voxels):
        ctx.save_for_backward(means, precisions, opacities, values, centre, radius, batch_offset)
        ctx.grid, ctx.cutoff_sq, ctx.chunk_pairs = grid, cutoff_sq, chunk_pairs
        c = values.shape[1]
        out = values.new_zeros(total_voxels, c)
        for ids, flat, _, g in _iter_pairs(means, precisions, centre, radius, batch_offset, grid, cutoff_sq,
                                           chunk_pairs):
            # Forward compacts the reaching pairs (fewer C-wide rows to add); the backward keeps
            # the dense (n, K) layout, which measured faster there.
            rows, cols = torch.nonzero(g, as_tuple=True)
            w = opacities[ids[rows]] * g[rows, cols]
            out.index_add_(0, flat[rows, cols], w[:, None] * values[ids[rows]])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        means, precisions, opacities, values, centre, radius, batch_offset = ctx.saved_tensors
        need_mu, need_p, need_a, need_s = ctx.needs_input_grad[:4]
        grad_out = grad_out.contiguous()
        g_mu = torch.zeros_like(means) if need_mu else None
        g_p = torch.zeros_like(precisions) if need_p else None
        g_a = torch.zeros_like(opacities) if need_a else None
        g_s = torch.zeros_like(values) if need_s else None
        for ids, flat, d, g in _iter_pairs(means, precisions, centre, radius, batch_offset, ctx.grid,
                                           ctx.cutoff_sq, ctx.chunk_pairs):
            w = opacities[ids][:, None] * g                                             # (n, K)
            gv = grad_out[flat]                                                         # (n, K, C)
            if need_s:
                g_s.index_add_(0, ids, torch.bmm(w[:, None, :], gv)[:, 0])
            if not (need_mu or need_p or need_a):
                continue
            a = torch.bmm(gv, values[ids][:, :, None])[:, :, 0]                         # (n, K)
            if need_a:
                g_a.index_add_(0, ids, (g * a).sum(dim=1))
            t = w * a
            dx, dy, dz = d
            first = torch.stack([(t * dx).sum(1), (t * dy).sum(1), (t * dz).sum(1)], dim=1)   # (n, 3)
            if need_mu:
                g_mu.index_add_(0, ids, torch.bmm(precisions[ids], first[:, :, None])[:, :, 0])
            if need_p:
                tx, ty, tz = t * dx, t * dy, t * dz
                sxy, sxz, syz = (tx * dy).sum(1), (tx * dz).sum(1), (ty * dz).sum(1)
                second = torch.stack([(tx * dx).sum(1), sxy, sxz, sxy, (ty * dy).sum(1), syz,
                                      sxz, syz, (tz * dz).sum(1)], dim=1).reshape(-1, 3, 3)
                g_p.index_add_(0, ids, -0.5 * second)
        return g_mu, g_p, g_a, g_s, None, None, None, None, None, None, None


def _iter_pairs(means: Tensor, precisions: Tensor, centre: Tensor, radius: Tensor, batch_offset: Tensor,
                grid: GridSpec, cutoff_sq: float, chunk_pairs: int):
    """Yield ``(gaussian_ids (n,), flat_voxel (n, K), (dx, dy, dz) each (n, K), g (n, K))`` per chunk.

    Gaussians are grouped by their box half-widths, so within a chunk every Gaussian tests the same
    ``K`` offsets: per-axis quantities are sums of a per-Gaussian ``(n, 1)`` and a per-offset
    ``(1, K)`` term and nothing per-Gaussian is gathered per pair. Pairs that do not reach (outside
    the grid or beyond the cutoff) have ``g = 0`` and a valid dummy ``flat_voxel`` (the sample's
    first voxel); ``flat_voxel`` indexes the ``(B * X * Y * Z)`` field; ``d`` is voxel centre minus
    mean; ``g = exp(-q / 2)``.
    """
    device = means.device
    if means.shape[0] == 0:
        return
    sx, sy, sz = grid.shape
    rmax = int(radius.max())
    side = rmax + 1
    key = (radius[:, 0] * side + radius[:, 1]) * side + radius[:, 2]
    order = torch.argsort(key)
    uniq, counts = torch.unique_consecutive(key[order], return_counts=True)
    lo = torch.tensor(grid.range_min, dtype=means.dtype, device=device)
    vs = torch.tensor(grid.voxel_size, dtype=means.dtype, device=device)
    # Offset of the mean from its voxel's centre, per axis: d = (centre voxel - mean) + offset * v.
    base_d = lo + (centre.to(means.dtype) + 0.5) * vs - means                            # (N, 3)
    base_flat = (centre[:, 0] * sy + centre[:, 1]) * sz + centre[:, 2] + batch_offset   # (N,)
    start = 0
    for kval, cnt in zip(uniq.tolist(), counts.tolist()):
        r = (kval // (side * side), (kval // side) % side, kval % side)
        axes = [torch.arange(-ra, ra + 1, device=device) for ra in r]
        ox, oy, oz = (a.reshape(-1) for a in torch.meshgrid(*axes, indexing="ij"))       # (K,) each
        off_flat = (ox * sy + oy) * sz + oz
        offd = [ox.to(means.dtype) * vs[0], oy.to(means.dtype) * vs[1], oz.to(means.dtype) * vs[2]]
        per_chunk = max(1, chunk_pairs // ox.shape[0])
        for s0 in range(start, start + cnt, per_chunk):
            ids = order[s0:min(s0 + per_chunk, start + cnt)]
            c = centre[ids]
            inside = None
            for a, (o, size) in enumerate(zip((ox, oy, oz), (sx, sy, sz))):
                v = c[:, a:a + 1] + o[None]
                ok = (v >= 0) & (v < size)
                inside = ok if inside is None else inside & ok
            bd = base_d[ids]
            dx, dy, dz = (bd[:, a:a + 1] + offd[a][None] for a in range(3))              # (n, K) each
            p = precisions[ids]
            q = (p[:, 0, 0, None] * dx * dx + p[:, 1, 1, None] * dy * dy + p[:, 2, 2, None] * dz * dz
                 + 2 * (p[:, 0, 1, None] * dx * dy + p[:, 0, 2, None] * dx * dz + p[:, 1, 2, None] * dy * dz))
            reach = inside & (q <= cutoff_sq)
            g = torch.exp(-0.5 * q) * reach
            flat = torch.where(reach, base_flat[ids][:, None] + off_flat[None], batch_offset[ids][:, None])
            yield ids, flat, (dx, dy, dz), g
        start += cnt


def splat_dense_reference(means: Tensor, scales: Tensor, rotations: Tensor, opacities: Tensor, values: Tensor,
                          grid: GridSpec, cutoff_sigma: float = 3.0, max_radius: int = 4) -> Tensor:
    """The same field as :func:`splat`, by evaluating every (Gaussian, voxel) pair densely.

    For tests on small grids only: memory is ``B × N × X·Y·Z``. Gradients come from autograd.
    """
    gs = GaussianSet(means, scales, rotations, opacities, values, values)
    prec, cov = gs.precisions(), gs.covariances()
    centre, radius = gaussian_boxes(means, cov, grid, cutoff_sigma, max_radius)
    idx = torch.stack(torch.meshgrid(*[torch.arange(s, device=means.device) for s in grid.shape],
                                     indexing="ij"), dim=-1).reshape(-1, 3)
    lo = torch.tensor(grid.range_min, dtype=means.dtype, device=means.device)
    vs = torch.tensor(grid.voxel_size, dtype=means.dtype, device=means.device)
    centres = lo + (idx.to(means.dtype) + 0.5) * vs                                 # (V, 3)
    d = centres[None, None] - means[:, :, None]                                    # (B, N, V, 3)
    q = torch.einsum("bnvi,bnij,bnvj->bnv", d, prec, d)
    in_box = ((idx[None, None] - centre[:, :, None]).abs() <= radius[:, :, None]).all(-1)
    reach = in_box & (q <= cutoff_sigma ** 2)
    w = torch.where(reach, opacities[..., None] * torch.exp(-0.5 * q), torch.zeros_like(q))
    field = torch.einsum("bnv,bnc->bvc", w, values)
    return field.reshape(means.shape[0], *grid.shape, values.shape[-1])


def expected_pairs(radius: Tensor) -> int:
    """Number of box pairs before clipping (for benchmarks): ``Σ_i Π_a (2 r_ia + 1)``."""
    return int((2 * radius + 1).prod(dim=-1).sum())

