"""Make spconv 2.3's CPU wheel train correctly. Two fixes, installed once on import:

1. **Backward on a CPU-only torch.** spconv's ops (``spconv.pytorch.ops``, ``spconv.pytorch.hash``)
   obtain a stream handle through ``spconv.pytorch.cppcore.get_current_stream``, which calls
   ``torch.cuda.current_stream()``; on a CPU-only torch that raises, so every backward through a
   sparse convolution fails although the CPU kernels do not use a stream. The getter is rebound, in
   each module that imported it, to one that returns the CUDA stream when CUDA is available and ``0``
   (the null stream, ignored by the CPU kernels) otherwise.
2. **A data race on CPU.** With more than one torch thread, the CPU path of ``ops.indice_conv``
   (gather, GEMM, scatter-add) returns wrong, non-repeatable results once a few thousand sites are
   active (identical inputs gave outputs differing by ~0.5; with one thread they are exact and match
   a dense convolution). spconv's CPU compute ops are therefore wrapped to run with one intra-op
   thread when their tensors are on the CPU (the thread count is restored afterwards); CUDA calls
   are untouched.

3. **A clear error for the wrong build.** spconv's CPU build (the ``spconv`` package) given CUDA
   tensors fails deep inside its kernels; the wrapped ops raise :class:`SpconvBuildError` first,
   naming the build that fits torch's CUDA (``python -m cli.wheels check`` says the same; ``make
   setup`` installs it). A missing spconv raises the same error at import.

Every module of the model that uses spconv imports it through here (``from model.nn.spconv_compat
import spconv``).
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, Callable

import torch

__all__ = ["ensure_spconv_cpu_backward", "spconv", "SpconvBuildError", "cpu_build_on_cuda_error"]


class SpconvBuildError(RuntimeError):
    """The installed spconv build cannot run what it was given (or spconv is missing)."""


def cpu_build_on_cuda_error(torch_cuda: str | None) -> SpconvBuildError:
    """The error for CUDA tensors reaching spconv's CPU-only build under a torch with CUDA ``torch_cuda``."""
    return SpconvBuildError(
        f"spconv is its CPU-only build, but CUDA tensors reached it (torch {torch.__version__}, CUDA "
        f"{torch_cuda}): install the spconv build for this CUDA (`python -m cli.wheels check` names it; "
        f"`make setup` installs it, override SPCONV=spconv-cuXXX)")

_PATCHED = False
_STREAM_MODULES = ("spconv.pytorch.cppcore", "spconv.pytorch.ops", "spconv.pytorch.hash")
_CPU_SERIAL_OPS = (
    "get_indice_pairs", "get_indice_pairs_implicit_gemm", "indice_conv", "fused_indice_conv",
    "indice_conv_backward", "implicit_gemm", "implicit_gemm_backward", "indice_maxpool",
    "indice_maxpool_backward", "indice_maxpool_implicit_gemm", "indice_maxpool_implicit_gemm_backward",
    "indice_avgpool_implicit_gemm", "indice_avgpool_implicit_gemm_backward",
)


def _current_stream_or_null() -> int:
    if torch.cuda.is_available():
        return torch.cuda.current_stream().cuda_stream
    return 0


def _on_cuda(args: tuple, kwargs: dict) -> bool:
    for v in (*args, *kwargs.values()):
        if isinstance(v, torch.Tensor):
            return v.is_cuda
    return False


def _serial_on_cpu(fn: Callable[..., Any], cpu_only_build: bool) -> Callable[..., Any]:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        threads = torch.get_num_threads()
        on_cuda = _on_cuda(args, kwargs)
        if on_cuda and cpu_only_build:
            raise cpu_build_on_cuda_error(torch.version.cuda)
        if threads == 1 or on_cuda:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    wrapper.__spconv_serial__ = True  # type: ignore[attr-defined]
    return wrapper


def ensure_spconv_cpu_backward() -> None:
    """Install both fixes in spconv (idempotent)."""
    global _PATCHED
    if _PATCHED:
        return
    try:
        importlib.import_module("spconv.pytorch")
    except ImportError as exc:
        raise SpconvBuildError(f"spconv is not installed ({exc}): `python -m cli.wheels extra` names the extra "
                               f"for this torch (pip install -e '.[cpu]' on CPU, '.[cu124]' for CUDA 12.4, ...); "
                               f"`make setup` installs it") from exc
    for name in _STREAM_MODULES:
        mod = importlib.import_module(name)
        if hasattr(mod, "get_current_stream"):
            mod.get_current_stream = _current_stream_or_null
    ops = importlib.import_module("spconv.pytorch.ops")
    cpu_only = bool(importlib.import_module("spconv.cppconstants").CPU_ONLY_BUILD)
    for name in _CPU_SERIAL_OPS:
        fn = getattr(ops, name, None)
        if fn is not None and not getattr(fn, "__spconv_serial__", False):
            setattr(ops, name, _serial_on_cpu(fn, cpu_only))
    _PATCHED = True


ensure_spconv_cpu_backward()

import spconv.pytorch as spconv  # noqa: E402  (after the patch, for readers: the patched package)
