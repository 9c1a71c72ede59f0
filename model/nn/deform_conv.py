"""Modulated deformable convolution (DCNv2) in plain PyTorch: no compiled extension.

Parameter names follow mmcv's ``ModulatedDeformConv2dPack`` (``weight``, optional ``bias``, and the
offset/mask predictor ``conv_offset``), so ResNet-DCN checkpoints (FCOS3D's, GaussianFormer's) load by
key. The predictor's 3·K output channels split into thirds ``(o1, o2, mask)``; ``cat(o1, o2)`` holds
``(dy, dx)`` for kernel position ``k`` (row-major over the kernel) at channels ``2k, 2k+1``; the mask
is ``sigmoid``-ed. It is zero-initialised, so a fresh layer is a plain convolution scaled by 0.5.

How it runs: the K shifted sampling grids are built at once and read with one bilinear
``grid_sample`` (zero outside the image, like mmcv), giving a ``(B, C, K, H', W')`` column tensor that
is contracted with the weight. Cost: about ``K = 9`` times the input's memory per layer (the column
tensor is kept for backward) and one extra 3x3 convolution for the offsets; compute is a few times a
cuDNN convolution on GPU and about 2-4x a plain convolution on CPU. ``with_cp`` in the backbone
trades that memory for recomputation.

Two implementations of the same operation, chosen per layer by ``impl`` (the backbone's
``model.backbone.dcn_impl``): ``torchvision`` runs ``torchvision.ops.deform_conv2d`` (maintained CPU
and CUDA kernels, same offset layout and zero padding, no column tensor kept across layers);
``torch`` runs :func:`deform_conv2d` below, the plain PyTorch version that needs no extension and is
the reference the tests hold torchvision to; ``auto`` takes torchvision when it imports and runs
beside the installed torch (a torchvision built for another torch fails at import or at its first
call), else the plain version. The backbone logs its choice when built (logger ``model.nn.deform_conv``).
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Callable, Optional

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from model.config import DCN_IMPLS

__all__ = ["ModulatedDeformConv2d", "deform_conv2d", "DCN_IMPLS", "resolve_dcn_impl", "log_dcn_choice",
           "torchvision_status"]

_log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=1)
def _torchvision_op() -> tuple[Optional[Callable[..., Tensor]], str]:
    """``(torchvision.ops.deform_conv2d, description)`` when it works with this torch, else ``(None, why)``."""
    try:
        import torchvision
        from torchvision.ops import deform_conv2d as tv_deform_conv2d

        # A CPU-only torchvision beside a CUDA torch imports and runs on the CPU: try every device kind.
        for dev in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
            x = torch.zeros(1, 1, 3, 3, device=dev)
            tv_deform_conv2d(x, torch.zeros(1, 2, 3, 3, device=dev), torch.zeros(1, 1, 1, 1, device=dev),
                             mask=torch.ones(1, 1, 3, 3, device=dev))
    except Exception as exc:  # a torchvision built for another torch raises RuntimeError / OSError, not only ImportError
        return None, f"torchvision unusable beside torch {torch.__version__}: {type(exc).__name__}: {exc}"[:300]
    return tv_deform_conv2d, f"torchvision {torchvision.__version__}"


def torchvision_status() -> str:
    """Why torchvision's kernel is or is not available (for logs and benchmark reports)."""
    return _torchvision_op()[1]


def resolve_dcn_impl(impl: str) -> str:
    """``"auto"`` -> ``"torchvision"`` when usable, else ``"torch"``; the others as given.

    Raises:
        ValueError: ``impl`` is not one of :data:`DCN_IMPLS`.
        RuntimeError: ``"torchvision"`` was asked for and is not usable (the message says why).
    """
    if impl not in DCN_IMPLS:
        raise ValueError(f"deformable convolution impl must be one of {DCN_IMPLS}, got {impl!r}")
    op, why = _torchvision_op()
    if impl == "torchvision" and op is None:
        raise RuntimeError(f"model.backbone.dcn_impl=torchvision, but {why}; use dcn_impl=auto or torch")
    return impl if impl != "auto" else ("torchvision" if op is not None else "torch")


def log_dcn_choice(impl: str) -> str:
    """Resolve ``impl`` and log the choice and why (INFO, logger ``model.nn.deform_conv``); returns it."""
    chosen = resolve_dcn_impl(impl)
    _log.info("deformable convolution: %s (asked %s; %s)", chosen, impl, torchvision_status())
    return chosen


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: ``y(p) = Σ_k w_k · x(p + p_k + Δp_k) · m_k``.

    Args:
        in_channels, out_channels: channel counts.
        kernel_size, stride, padding, dilation: as ``nn.Conv2d`` (square, ints).
        bias: learnable output bias.
        impl: ``auto``, ``torchvision`` or ``torch`` (see the module docstring); resolved here, so
            ``self.impl`` is the implementation this layer runs.
    Shapes: ``(B, in, H, W) -> (B, out, H', W')`` with ``H'`` as for ``nn.Conv2d``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 padding: int = 1, dilation: int = 1, bias: bool = False, impl: str = "auto") -> None:
        super().__init__()
        self.impl = resolve_dcn_impl(impl)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.padding, self.dilation = kernel_size, stride, padding, dilation
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        k = kernel_size * kernel_size
        self.conv_offset = nn.Conv2d(in_channels, 3 * k, kernel_size, stride, padding, dilation, bias=True)
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv_offset(x)
        o1, o2, mask = torch.chunk(out, 3, dim=1)
        offset = torch.cat([o1, o2], dim=1)
        if self.impl == "torchvision":
            op = _torchvision_op()[0]
            s, p, d = self.stride, self.padding, self.dilation
            return op(x, offset, self.weight, self.bias, (s, s), (p, p), (d, d), torch.sigmoid(mask))
        return deform_conv2d(x, offset, torch.sigmoid(mask), self.weight, self.bias, self.stride, self.padding,
                             self.dilation)


def deform_conv2d(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None, stride: int,
                  padding: int, dilation: int) -> Tensor:
    """Functional DCNv2 in plain PyTorch (the ``torch`` implementation and the reference).

    Args:
        x: ``(B, C, H, W)``.
        offset: ``(B, 2K, H', W')`` pixel offsets, ``(dy, dx)`` per kernel position.
        mask: ``(B, K, H', W')`` modulation in [0, 1].
        weight: ``(O, C, kh, kw)``.
    Returns:
        ``(B, O, H', W')``.
    """
    b, c, h, w = x.shape
    o, _, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offset.shape[-2:]
    dtype, device = x.dtype, x.device
    ky, kx = torch.meshgrid(torch.arange(kh, device=device, dtype=dtype),
                            torch.arange(kw, device=device, dtype=dtype), indexing="ij")
    oy = torch.arange(ho, device=device, dtype=dtype) * stride - padding
    ox = torch.arange(wo, device=device, dtype=dtype) * stride - padding
    base_y = oy[None, :, None] + (ky.reshape(k) * dilation)[:, None, None]            # (K, H', 1)
    base_x = ox[None, None, :] + (kx.reshape(k) * dilation)[:, None, None]            # (K, 1, W')
    off = offset.reshape(b, k, 2, ho, wo)
    py = base_y[None] + off[:, :, 0]                                                 # (B, K, H', W')
    px = base_x[None] + off[:, :, 1]
    # align_corners=False: pixel i's centre sits at normalised (2i + 1) / size - 1.
    grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], dim=-1)          # (B, K, H', W', 2)
    cols = F.grid_sample(x, grid.reshape(b, k * ho, wo, 2), mode="bilinear", padding_mode="zeros",
                         align_corners=False)                                        # (B, C, K*H', W')
    cols = cols.reshape(b, c, k, ho, wo) * mask[:, None]
    y = torch.einsum("bckhw,ock->bohw", cols, weight.reshape(o, c, k))
    if bias is not None:
        y = y + bias[None, :, None, None]
    return y
