"""The setup's choice of CPU / CUDA builds (cli.wheels): from torch.version.cuda, the override, the mismatch
messages, and agreement with pyproject.toml's extras."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli.wheels import (
    SPCONV_BUILDS,
    WheelError,
    choose_spconv,
    conflicting_dists,
    spconv_for_cuda,
    spconv_mismatch,
    torchvision_spec,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("cuda, package", [
    (None, "spconv"), ("", "spconv"), ("11.8", "spconv-cu118"), ("12.0", "spconv-cu120"),
    ("12.1", "spconv-cu121"), ("12.3", "spconv-cu121"), ("12.4", "spconv-cu124"), ("12.5", "spconv-cu124"),
    ("12.6", "spconv-cu126"), ("12.8", "spconv-cu126"), ("12.4.1", "spconv-cu124"),
])
def test_spconv_follows_torch_cuda(cuda, package):
    assert spconv_for_cuda(cuda).package == package


@pytest.mark.parametrize("cuda", ["13.0", "11.7", "10.2"])
def test_no_build_for_that_cuda_major_is_an_error_naming_it(cuda):
    with pytest.raises(WheelError, match=f"CUDA {cuda}"):
        spconv_for_cuda(cuda)


def test_unreadable_cuda_version_is_an_error():
    with pytest.raises(WheelError, match="cannot read"):
        spconv_for_cuda("twelve")


def test_override_wins_and_unknown_override_lists_the_valid_names():
    assert choose_spconv("12.4", "cpu").package == "spconv"
    assert choose_spconv(None, "spconv-cu121").package == "spconv-cu121"
    assert choose_spconv("12.4", None).package == "spconv-cu124"
    with pytest.raises(WheelError, match="spconv-cu126"):
        choose_spconv("12.4", "spconv-cu999")


def test_matching_builds_have_no_mismatch():
    assert spconv_mismatch("2.13.0+cpu", None, ["spconv"]) is None
    assert spconv_mismatch("2.5.1+cu124", "12.4", ["spconv-cu124"]) is None
    assert spconv_mismatch("2.5.1+cu124", "12.4", ["spconv-cu121"]) is None  # same major: compatible


def test_cuda_build_beside_cpu_torch_is_reported_with_the_fix():
    msg = spconv_mismatch("2.13.0+cpu", None, ["spconv-cu124"])
    assert "spconv-cu124" in msg and "no CUDA" in msg and "pip install 'spconv>=2.3.8'" in msg
    assert "pip uninstall -y spconv-cu124 cumm-cu124" in msg


def test_cpu_build_beside_cuda_torch_is_reported():
    msg = spconv_mismatch("2.5.1+cu124", "12.4", ["spconv"])
    assert "CPU build" in msg and "spconv-cu124" in msg


def test_other_cuda_major_is_reported():
    msg = spconv_mismatch("2.5.1+cu124", "12.4", ["spconv-cu118"])
    assert "another CUDA major" in msg and "spconv-cu124" in msg


def test_two_builds_or_none_are_reported():
    assert "several" in spconv_mismatch("2.5.1+cu124", "12.4", ["spconv", "spconv-cu124"])
    assert "no spconv" in spconv_mismatch("2.13.0+cpu", None, [])
    assert "CUDA 13.0" in spconv_mismatch("2.9.0+cu130", "13.0", [])


def test_conflicts_are_the_other_builds_and_their_cumm():
    chosen = choose_spconv("12.4")
    assert conflicting_dists(chosen, ["spconv", "cumm", "spconv-cu124", "cumm-cu124"]) == ["cumm", "spconv"]
    assert conflicting_dists(chosen, ["spconv-cu124", "cumm-cu124"]) == []


def test_torchvision_pairs_with_torch_minor():
    assert torchvision_spec("2.5.1+cu124") == "torchvision==0.20.*"
    assert torchvision_spec("2.13.0+cpu") == "torchvision==0.28.*"
    assert torchvision_spec("1.13.1") is None


def test_pyproject_extras_are_the_known_builds():
    tomllib = pytest.importorskip("tomllib")
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for build in SPCONV_BUILDS:
        assert extras[build.extra] == [build.requirement]
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in deps if d.startswith("spconv")]  # never a plain dependency: it would be the CPU build


def _wheels(*args: str, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k not in ("SPCONV", "TORCHVISION")}
    return subprocess.run([sys.executable, "-m", "cli.wheels", *args], cwd=REPO, capture_output=True, text=True,
                          env={**environ, **env}, timeout=120)


def test_cli_prints_the_extra_and_takes_the_override_from_the_environment():
    proc = _wheels("extra", "--torch-cuda", "12.4")
    assert proc.returncode == 0 and proc.stdout.strip() == "cu124", proc.stderr
    assert "spconv-cu124" in proc.stderr
    proc = _wheels("extra", "--torch-cuda", "12.4", SPCONV="cpu")
    assert proc.stdout.strip() == "cpu" and "SPCONV=cpu" in proc.stderr
    proc = _wheels("extra", "--torch-cuda", "12.4", SPCONV="bogus")
    assert proc.returncode == 2 and "not a known spconv build" in proc.stderr


@pytest.mark.slow
def test_cli_check_accepts_this_environment_and_refuses_a_contradicting_override():
    import torch

    proc = _wheels("check")
    assert proc.returncode == 0, proc.stderr
    other = "spconv-cu124" if torch.version.cuda is None else "cpu"
    proc = _wheels("check", SPCONV=other)
    assert proc.returncode == 1 and "MISMATCH" in proc.stderr
