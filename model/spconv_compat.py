"""Make spconv's CPU wheel train: its backward asks CUDA for the current stream.

spconv 2.3's ops (``spconv.pytorch.ops``, ``spconv.pytorch.hash``) obtain a stream handle through
``spconv.pytorch.cppcore.get_current_stream``, which calls ``torch.cuda.current_stream()``; on a
CPU-only torch that raises, so every backward through a sparse convolution fails although the CPU
kernels themselves do not use a stream. :func:`ensure_spconv_cpu_backward` rebinds that getter, in
each module that imported it, to one that returns the CUDA stream when CUDA is available and ``0``
(the null stream, ignored by the CPU kernels) otherwise. It is idempotent and runs when this module is
imported; every module of the model that uses spconv imports ``spconv`` through here.
"""

from __future__ import annotations

import importlib

import torch

__all__ = ["ensure_spconv_cpu_backward", "spconv"]

_PATCHED = False
_MODULES = ("spconv.pytorch.cppcore", "spconv.pytorch.ops", "spconv.pytorch.hash")


def _current_stream_or_null() -> int:
    if torch.cuda.is_available():
        return torch.cuda.current_stream().cuda_stream
    return 0


def ensure_spconv_cpu_backward() -> None:
    """Install the stream getter in spconv (once)."""
    global _PATCHED
    if _PATCHED:
        return
    for name in _MODULES:
        mod = importlib.import_module(name)
        if hasattr(mod, "get_current_stream"):
            mod.get_current_stream = _current_stream_or_null
    _PATCHED = True


ensure_spconv_cpu_backward()

import spconv.pytorch as spconv  # noqa: E402  (after the patch, for readers: the patched package)
