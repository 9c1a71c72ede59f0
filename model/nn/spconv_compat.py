"""The sparse-convolution backend behind one module: spconv 2.3 or spconv-triton, patched to train correctly.

Two backends give the same layer classes, parameter names and weight layouts (``SubMConv3d.weight``
is ``(out, k, k, k, in)`` in both), so a checkpoint trained with one loads into the other:

- **spconv** (``spconv.pytorch``): its CPU build (package ``spconv``) is the CPU path; its CUDA
  builds (``spconv-cu118`` ... ``spconv-cu126``) the GPU path where one fits torch's CUDA.
- **spconv-triton** (``spconv_triton.pytorch``): the same operators in Triton, for CUDA without a
  spconv build (13.x, 12.8+, GPUs newer than spconv's kernels) and ROCm. Its kernels run on GPU
  tensors only; it imports (and builds layers) wherever the ``triton`` package imports.

``cli.wheels`` decides which one ``make setup`` installs. When both import, spconv-triton serves
only where a GPU is visible and the installed spconv is the CPU-only build (the ``[triton]`` extra
installs that pair); otherwise spconv does. ``SPCONV_BACKEND=spconv|triton`` forces one.

Fixes installed on the backend's ops when it is loaded:

1. **Backward on a CPU-only torch (spconv).** spconv's ops (``spconv.pytorch.ops``, ``.hash``)
   obtain a stream handle through ``spconv.pytorch.cppcore.get_current_stream``, which calls
   ``torch.cuda.current_stream()``; on a CPU-only torch that raises, so every backward through a
   sparse convolution fails although the CPU kernels do not use a stream. The getter is rebound, in
   each module that imported it, to one that returns the CUDA stream when CUDA is available and ``0``
   (the null stream, ignored by the CPU kernels) otherwise.
2. **A data race on CPU (spconv).** With more than one torch thread, the CPU path of
   ``ops.indice_conv`` (gather, GEMM, scatter-add) returns wrong, non-repeatable results once a few
   thousand sites are active (identical inputs gave outputs differing by ~0.5; with one thread they
   are exact and match a dense convolution). The compute ops therefore run with one intra-op thread
   when their tensors are on the CPU (the thread count is restored afterwards); CUDA calls are
   untouched.
3. **A clear error for a device the backend cannot run.** spconv's CPU build given CUDA tensors,
   or spconv-triton given CPU tensors, fail deep inside their kernels; the wrapped ops raise
   :class:`SpconvBuildError` first, naming the fix. No backend installed raises the same error at
   import, naming the extra to install.

Every module of the model imports the backend through here (``from model.nn.spconv_compat import
spconv``) and looks layers up on it when it builds them, so no model file names a backend.
:func:`using_backend` builds (and runs) with another installed backend for comparisons.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import importlib.util
import os
import re
from importlib import metadata
from types import ModuleType
from typing import Any, Callable, Iterator, Optional, Sequence

import torch

__all__ = ["BACKENDS", "BACKEND_ENV", "SpconvBuildError", "spconv", "installed_backends", "select_backend",
           "load_backend", "using_backend", "backend_name", "describe_backend", "ensure_spconv_cpu_backward",
           "cpu_build_on_cuda_error"]

BACKEND_ENV = "SPCONV_BACKEND"
"""Environment variable that forces a backend (``spconv`` or ``triton``) when both are installed."""

BACKENDS: dict[str, tuple[str, str, str]] = {
    "spconv": ("spconv", "spconv.pytorch", "the spconv build for this torch"),
    "triton": ("spconv_triton", "spconv_triton.pytorch", "spconv-triton, the project's [triton] extra"),
}
"""Backend name -> (top-level module, PyTorch API module, what installs it)."""

_EXTRA_HINT = ("`python -m cli.wheels extra` names the extra for this torch ([cpu] on a CPU torch, [cu124] "
               "for CUDA 12.4, ..., [triton] for CUDA 13 or ROCm); `make setup` installs it")


class SpconvBuildError(RuntimeError):
    """The installed backend cannot run what it was given (or no backend is installed)."""


def cpu_build_on_cuda_error(torch_cuda: str | None) -> SpconvBuildError:
    """The error for CUDA tensors reaching spconv's CPU-only build under a torch with CUDA ``torch_cuda``."""
    return SpconvBuildError(
        f"spconv is its CPU-only build, but CUDA tensors reached it (torch {torch.__version__}, CUDA "
        f"{torch_cuda}): install the spconv build for this CUDA (`python -m cli.wheels check` names it; "
        f"`make setup` installs it, override SPCONV=spconv-cuXXX or SPCONV=triton)")


def _triton_on_cpu_error() -> SpconvBuildError:
    return SpconvBuildError(
        "spconv-triton's kernels run on GPU tensors only, but CPU tensors reached it: on the CPU use "
        f"spconv's CPU build ({BACKEND_ENV}=spconv; the [triton] extra installs it beside spconv-triton)")


# ------------------------------------------------------------------------------------- choosing
def installed_backends() -> list[str]:
    """The backends whose top-level module is on the path (without importing them), in BACKENDS order."""
    return [name for name, (top, _, _) in BACKENDS.items() if importlib.util.find_spec(top) is not None]


def _spconv_cpu_only() -> bool:
    """Whether the installed spconv distribution is the CPU-only build (from the package metadata)."""
    try:
        metadata.version("spconv")
    except metadata.PackageNotFoundError:
        return False
    return True


def select_backend(installed: Sequence[str], override: Optional[str], gpu_visible: bool,
                   spconv_cpu_only: bool) -> tuple[str, str]:
    """Which backend to load, and why.

    Args:
        installed: names of :data:`BACKENDS` present (:func:`installed_backends`).
        override: ``SPCONV_BACKEND`` (``spconv`` / ``triton``), or None/empty.
        gpu_visible: ``torch.cuda.is_available()`` (True on ROCm too).
        spconv_cpu_only: the installed spconv is the CPU-only build.
    Returns:
        ``(name, reason)``.
    Raises:
        SpconvBuildError: none installed, or the override names one that is not (or is unknown).
    """
    if override:
        name = override.strip().lower()
        if name not in BACKENDS:
            raise SpconvBuildError(f"{BACKEND_ENV}={override!r} is not a backend; valid: {', '.join(BACKENDS)}")
        if name not in installed:
            raise SpconvBuildError(f"{BACKEND_ENV}={name} but {BACKENDS[name][2]} is not installed: {_EXTRA_HINT}")
        return name, f"{BACKEND_ENV}={name}"
    if not installed:
        raise SpconvBuildError(f"no sparse-convolution backend is installed (neither spconv nor spconv-triton): "
                               f"{_EXTRA_HINT}")
    if len(installed) == 1:
        return installed[0], "the only backend installed"
    if gpu_visible and spconv_cpu_only:
        return "triton", "both installed, a GPU is visible and spconv is its CPU-only build"
    return "spconv", ("both installed and no GPU is visible" if not gpu_visible
                      else "both installed and spconv is a CUDA build")


# -------------------------------------------------------------------------------------- patching
def _current_stream_or_null() -> int:
    if torch.cuda.is_available():
        return torch.cuda.current_stream().cuda_stream
    return 0


def _on_cuda(args: tuple, kwargs: dict) -> Optional[bool]:
    """Whether the first tensor argument is on a GPU; None without a tensor argument."""
    for v in (*args, *kwargs.values()):
        if isinstance(v, torch.Tensor):
            return v.is_cuda
    return None


def _guarded(fn: Callable[..., Any], refuse: Callable[[bool], Optional[SpconvBuildError]]) -> Callable[..., Any]:
    """``fn`` raising ``refuse(on_cuda)`` when that is an error, and run with one torch thread on the CPU."""
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        on_cuda = _on_cuda(args, kwargs)
        if on_cuda is not None:
            err = refuse(on_cuda)
            if err is not None:
                raise err
        threads = torch.get_num_threads()
        if threads == 1 or on_cuda is not False:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    wrapper.__spconv_guarded__ = True  # type: ignore[attr-defined]
    return wrapper


_STREAM_MODULES = ("spconv.pytorch.cppcore", "spconv.pytorch.ops", "spconv.pytorch.hash")
_COMPUTE_OPS = (
    "get_indice_pairs", "get_indice_pairs_implicit_gemm", "indice_conv", "fused_indice_conv",
    "indice_conv_backward", "implicit_gemm", "implicit_gemm_backward", "indice_maxpool",
    "indice_maxpool_backward", "indice_maxpool_implicit_gemm", "indice_maxpool_implicit_gemm_backward",
    "indice_avgpool_implicit_gemm", "indice_avgpool_implicit_gemm_backward",
)
"""The ops both backends' layers call through their ``ops`` module (same names in both)."""

_LOADED: dict[str, ModuleType] = {}


def _patch_spconv() -> Callable[[bool], Optional[SpconvBuildError]]:
    for name in _STREAM_MODULES:
        mod = importlib.import_module(name)
        if hasattr(mod, "get_current_stream"):
            mod.get_current_stream = _current_stream_or_null
    cpu_only = bool(importlib.import_module("spconv.cppconstants").CPU_ONLY_BUILD)
    return lambda on_cuda: cpu_build_on_cuda_error(torch.version.cuda) if on_cuda and cpu_only else None


def load_backend(name: str) -> ModuleType:
    """Import backend ``name``'s PyTorch API (``spconv.pytorch`` / ``spconv_triton.pytorch``) with the
    fixes above installed (once). Raises SpconvBuildError when it does not import."""
    if name in _LOADED:
        return _LOADED[name]
    if name not in BACKENDS:
        raise SpconvBuildError(f"unknown sparse-convolution backend {name!r}; valid: {', '.join(BACKENDS)}")
    top, api, what = BACKENDS[name]
    try:
        module = importlib.import_module(api)
    except ImportError as exc:
        need = (" (spconv-triton needs the triton compiler: CUDA and ROCm builds of torch bring it; beside a CPU "
                "torch the [triton-test] extra installs it)" if name == "triton" and exc.name == "triton" else "")
        raise SpconvBuildError(f"{what} does not import ({exc}){need}: {_EXTRA_HINT}") from exc
    refuse = _patch_spconv() if name == "spconv" else (lambda on_cuda: None if on_cuda else _triton_on_cpu_error())
    ops = importlib.import_module(f"{api}.ops")
    for op in _COMPUTE_OPS:
        fn = getattr(ops, op, None)
        if fn is not None and not getattr(fn, "__spconv_guarded__", False):
            setattr(ops, op, _guarded(fn, refuse))
    _LOADED[name] = module
    return module


def ensure_spconv_cpu_backward() -> None:
    """Install the fixes in spconv (idempotent; spconv is loaded if it is not)."""
    load_backend("spconv")


# -------------------------------------------------------------------------------------- the module
class _Backend:
    """The active backend's ``pytorch`` module: attribute lookups go to it (``spconv.SubMConv3d``)."""

    def __init__(self) -> None:
        self._name: Optional[str] = None
        self._module: Optional[ModuleType] = None
        self._reason = ""

    def _activate(self, name: str, reason: str) -> None:
        self._module, self._name, self._reason = load_backend(name), name, reason

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self._module, attr)

    def __repr__(self) -> str:
        return f"<sparse-convolution backend {self._name}: {self._module.__name__ if self._module else None}>"


spconv = _Backend()
"""The active backend (``spconv.SparseConvTensor``, ``spconv.SubMConv3d``, ...)."""


def backend_name() -> str:
    """``spconv`` or ``triton``: the backend the model's layers are built with now."""
    assert spconv._name is not None
    return spconv._name


@contextlib.contextmanager
def using_backend(name: str) -> Iterator[ModuleType]:
    """Build (and run) layers with backend ``name`` inside the block, then return to the previous one.

    Layers built inside keep their classes after the block, but the model's forward looks up
    ``spconv.SparseConvTensor`` when it runs, so run them inside a block of the same backend too.
    """
    previous = (spconv._name, spconv._reason)
    spconv._activate(name, f"using_backend({name!r})")
    try:
        yield spconv._module
    finally:
        if previous[0] is not None:
            spconv._activate(*previous)


def describe_backend() -> dict:
    """The backend the model is built with and why, for a run's ``config.json``: its distribution and
    version, why it was loaded, and the torch and GPU that the setup's choice (``python -m cli.wheels
    extra``, which prints its reason) was made for."""
    name = backend_name()
    pattern = re.compile(r"spconv-triton" if name == "triton" else r"spconv(-cu\d+)?")
    dists = {n: d.version for d in metadata.distributions()
             if pattern.fullmatch(n := (d.metadata["Name"] or "").lower().replace("_", "-"))}
    gpu = torch.cuda.is_available()
    return {"backend": name, "module": spconv._module.__name__, "reason": spconv._reason, "distributions": dists,
            "torch": torch.__version__, "torch_cuda": torch.version.cuda,
            "torch_hip": getattr(torch.version, "hip", None),
            "gpu_capability": list(torch.cuda.get_device_capability(0)) if gpu else None}


spconv._activate(*select_backend(installed_backends(), os.environ.get(BACKEND_ENV), torch.cuda.is_available(),
                                 _spconv_cpu_only()))
