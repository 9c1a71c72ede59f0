"""The sparse-convolution shim (model.nn.spconv_compat) with spconv, spconv-triton, both or neither, and
checkpoints moving between the two backends.

spconv-triton builds its layers wherever the ``triton`` package imports (a CPU torch needs the
project's ``triton-test`` extra, which ``make setup`` installs beside a CPU torch on Linux); its
kernels need a GPU, so on the CPU only construction, state dicts and the CPU-tensor error run.
A backend is made absent in a child process by ``sys.modules[name] = None`` (Python's own way to
block an import), not by replacing any of spconv's code.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from model.nn.spconv_compat import (
    BACKEND_ENV,
    SpconvBuildError,
    backend_name,
    describe_backend,
    installed_backends,
    load_backend,
    select_backend,
    spconv,
    using_backend,
)

REPO = Path(__file__).resolve().parents[1]


def _triton_missing() -> str | None:
    """Why spconv-triton cannot be loaded here, or None when it can."""
    try:
        load_backend("triton")
    except SpconvBuildError as exc:
        return str(exc)
    return None


_NO_TRITON = _triton_missing()
needs_triton = pytest.mark.skipif(_NO_TRITON is not None, reason=f"spconv-triton does not load: {_NO_TRITON}")


@pytest.mark.parametrize("installed, override, gpu, cpu_only, want", [
    (["spconv"], None, False, True, "spconv"),
    (["spconv"], None, True, False, "spconv"),
    (["triton"], None, True, False, "triton"),
    (["triton"], None, False, False, "triton"),          # builds layers; its forward then names the fix
    (["spconv", "triton"], None, False, True, "spconv"),  # CPU machine: spconv's CPU build is the CPU path
    (["spconv", "triton"], None, True, True, "triton"),   # the [triton] extra on a GPU machine
    (["spconv", "triton"], None, True, False, "spconv"),  # a CUDA build of spconv is there: it serves
    (["spconv", "triton"], "triton", False, True, "triton"),
    (["spconv", "triton"], "spconv", True, True, "spconv"),
])
def test_backend_selection(installed, override, gpu, cpu_only, want):
    name, reason = select_backend(installed, override, gpu, cpu_only)
    assert name == want and reason


def test_selection_errors_name_the_extra_or_the_valid_names():
    with pytest.raises(SpconvBuildError, match=r"\[cpu\].*\[triton\]"):
        select_backend([], None, False, False)
    with pytest.raises(SpconvBuildError, match="spconv-triton, the project's \\[triton\\] extra"):
        select_backend(["spconv"], "triton", True, True)
    with pytest.raises(SpconvBuildError, match="valid: spconv, triton"):
        select_backend(["spconv"], "cuda", True, True)


def _child(code: str, block: tuple[str, ...] = (), **env: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter with the modules ``block`` made unimportable."""
    pre = "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in block)
    environ = {k: v for k, v in os.environ.items() if k != BACKEND_ENV}
    return subprocess.run([sys.executable, "-c", pre + code], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **env})


def test_no_backend_is_a_clear_error_naming_the_extras():
    proc = _child("import model.nn.spconv_compat", block=("spconv", "spconv_triton"))
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "SpconvBuildError" in last and "no sparse-convolution backend is installed" in last
    assert "[cpu]" in last and "[triton]" in last and "make setup" in last


def test_spconv_alone_serves_when_spconv_triton_is_absent():
    proc = _child("from model.nn.spconv_compat import spconv, backend_name\n"
                  "print(backend_name(), type(spconv.SubMConv3d(2, 2, 3)).__module__)", block=("spconv_triton",))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["spconv", "spconv.pytorch.conv"]


@needs_triton
def test_spconv_triton_alone_builds_layers_on_cpu_and_its_cpu_forward_names_the_fix():
    code = ("import torch\nfrom model.nn.spconv_compat import spconv, backend_name, SpconvBuildError\n"
            "conv = spconv.SubMConv3d(2, 3, 3, bias=False)\n"
            "print(backend_name(), type(conv).__module__, tuple(conv.weight.shape))\n"
            "x = spconv.SparseConvTensor(torch.ones(2, 2), torch.tensor([[0, 0, 0, 0], [0, 1, 1, 1]]).int(), [4, 4, 4], 1)\n"
            "try:\n    conv(x)\nexcept SpconvBuildError as e:\n    print('ERR', e)\n")
    proc = _child(code, block=("spconv",))
    assert proc.returncode == 0, proc.stderr
    first, err = proc.stdout.splitlines()[:2]
    assert first == "triton spconv_triton.pytorch.conv (3, 3, 3, 3, 2)"
    assert err.startswith("ERR spconv-triton's kernels run on GPU tensors only") and "SPCONV_BACKEND=spconv" in err


def test_override_naming_an_absent_backend_is_refused_at_import():
    proc = _child("import model.nn.spconv_compat", block=("spconv_triton",), SPCONV_BACKEND="triton")
    assert proc.returncode != 0 and "SPCONV_BACKEND=triton but spconv-triton" in proc.stderr


def test_the_default_here_and_its_record_for_config_json():
    assert backend_name() in installed_backends()
    rec = describe_backend()
    assert rec["backend"] == backend_name() and rec["module"] == spconv._module.__name__ and rec["reason"]
    assert rec["distributions"] and all(rec["distributions"].values())
    assert ("spconv-triton" in rec["distributions"]) == (rec["backend"] == "triton")
    assert rec["torch"] == torch.__version__ and rec["torch_cuda"] == torch.version.cuda
    if not torch.cuda.is_available():
        assert rec["backend"] == "spconv" and rec["gpu_capability"] is None
        assert rec["reason"] in ("the only backend installed", "both installed and no GPU is visible")


def _tiny_model(seed: int) -> torch.nn.Module:
    from model.config import build_config
    from model.nn.gaussianad import build_model

    torch.manual_seed(seed)
    return build_model(build_config("tiny"))


def _sparse_layers(model: torch.nn.Module) -> dict[str, str]:
    """Dotted name -> module of the class, for every sparse layer (module path under a backend package)."""
    return {n: type(m).__module__ for n, m in model.named_modules()
            if type(m).__module__.split(".")[0] in ("spconv", "spconv_triton")}


@needs_triton
def test_checkpoints_load_across_backends_key_for_key_and_shape_for_shape():
    with using_backend("spconv"):
        on_spconv = _tiny_model(0)
    with using_backend("triton"):
        on_triton = _tiny_model(1)
    spconv_layers, triton_layers = _sparse_layers(on_spconv), _sparse_layers(on_triton)
    # the same sparse layers at the same places, from the two packages
    assert spconv_layers.keys() == triton_layers.keys() and len(spconv_layers) >= 10
    assert {m.split(".")[0] for m in spconv_layers.values()} == {"spconv"}
    assert {m.split(".")[0] for m in triton_layers.values()} == {"spconv_triton"}
    assert {n: type(m).__name__ for n, m in on_spconv.named_modules()} == {
        n: type(m).__name__ for n, m in on_triton.named_modules()}
    a, b = on_spconv.state_dict(), on_triton.state_dict()
    assert list(a) == list(b)
    assert {k: tuple(v.shape) for k, v in a.items()} == {k: tuple(v.shape) for k, v in b.items()}
    # a checkpoint saved from the CPU backend loads (strictly) into the module spconv-triton builds, and back
    buf = io.BytesIO()
    torch.save(a, buf)
    buf.seek(0)
    on_triton.load_state_dict(torch.load(buf, weights_only=True), strict=True)
    sparse_weights = [k for k in a if k.rsplit(".", 1)[0] in spconv_layers]
    assert sparse_weights and all(torch.equal(a[k], on_triton.state_dict()[k]) for k in a)
    fresh = _tiny_model(2)
    fresh.load_state_dict(on_triton.state_dict(), strict=True)
    assert all(torch.equal(a[k], fresh.state_dict()[k]) for k in sparse_weights)


@needs_triton
def test_using_backend_returns_to_the_previous_backend():
    before = backend_name()
    with using_backend("triton") as mod:
        assert backend_name() == "triton" and mod.__name__ == "spconv_triton.pytorch"
        assert list(describe_backend()["distributions"]) == ["spconv-triton"]
    assert backend_name() == before
