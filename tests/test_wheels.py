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
    SPCONV_TRITON,
    TRITON_TEST_EXTRA,
    WheelError,
    choose,
    conflicting_dists,
    setup_extras,
    spconv_mismatch,
    torchvision_spec,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("cuda, package", [
    (None, "spconv"), ("", "spconv"), ("11.8", "spconv-cu118"), ("12.0", "spconv-cu120"),
    ("12.1", "spconv-cu121"), ("12.3", "spconv-cu121"), ("12.4", "spconv-cu124"), ("12.5", "spconv-cu124"),
    ("12.6", "spconv-cu126"), ("12.4.1", "spconv-cu124"),
    ("12.8", "spconv-triton"), ("12.9", "spconv-triton"), ("13.0", "spconv-triton"),
])
def test_build_follows_torch_cuda(cuda, package):
    assert choose(cuda, torch_version="2.13.0").build.package == package


@pytest.mark.parametrize("cuda, hip, cap, package, why", [
    (None, None, None, "spconv", "CPU torch"),
    ("11.8", None, (8, 6), "spconv-cu118", "matches CUDA 11.8"),
    ("12.1", None, (9, 0), "spconv-cu121", "matches CUDA 12.1"),
    ("12.4", None, (8, 0), "spconv-cu124", "its kernels cover compute capability 8.0"),
    ("12.6", None, (9, 0), "spconv-cu126", "matches CUDA 12.6"),
    ("12.6", None, (10, 0), "spconv-triton", "compute capability 10.0 is newer than spconv-cu126's kernels (up to 9.0)"),
    ("12.4", None, (12, 0), "spconv-triton", "newer than spconv-cu124's kernels"),
    ("12.8", None, (9, 0), "spconv-triton", "no spconv build for CUDA 12.8"),
    ("13.0", None, (10, 0), "spconv-triton", "no spconv build for CUDA 13.0"),
    (None, "6.4.43484-123", (9, 4), "spconv-triton", "ROCm (HIP 6.4.43484-123)"),
])
def test_choice_and_reason_per_machine(cuda, hip, cap, package, why):
    choice = choose(cuda, torch_hip=hip, capability=cap, torch_version="2.13.0")
    assert choice.build.package == package and why in choice.reason
    assert choice.record()["backend"] == ("triton" if package == "spconv-triton" else "spconv")


@pytest.mark.parametrize("cuda", ["11.7", "10.2"])
def test_cuda_before_the_oldest_build_is_an_error_naming_it(cuda):
    with pytest.raises(WheelError, match=f"CUDA {cuda}"):
        choose(cuda)


def test_triton_needs_a_recent_torch_and_python():
    with pytest.raises(WheelError, match="torch >= 2.4"):
        choose("13.0", torch_version="2.3.1")
    with pytest.raises(WheelError, match="Python >= 3.10"):
        choose(None, torch_hip="6.4", python=(3, 9))


def test_unreadable_cuda_version_is_an_error():
    with pytest.raises(WheelError, match="cannot read"):
        choose("twelve")


def test_override_wins_and_unknown_override_lists_the_valid_names():
    assert choose("12.4", "cpu").build.package == "spconv"
    assert choose(None, "spconv-cu121").build.package == "spconv-cu121"
    assert choose("13.0", "spconv-cu126").build.package == "spconv-cu126"
    assert choose("12.4", "triton").build.package == "spconv-triton"
    assert choose("12.4", "triton").reason == "SPCONV=triton"
    assert choose("12.4", None).build.package == "spconv-cu124"
    with pytest.raises(WheelError, match="spconv-cu126"):
        choose("12.4", "spconv-cu999")


def test_setup_adds_the_triton_test_extra_only_beside_a_cpu_torch_on_linux():
    cpu = choose(None)
    assert setup_extras(cpu, None, None, "2.13.0+cpu", "Linux", (3, 11)) == ["cpu", TRITON_TEST_EXTRA]
    assert setup_extras(cpu, None, None, "2.13.0+cpu", "Darwin", (3, 11)) == ["cpu"]
    assert setup_extras(cpu, None, None, "2.3.0+cpu", "Linux", (3, 11)) == ["cpu"]
    assert setup_extras(cpu, None, None, "2.13.0+cpu", "Linux", (3, 9)) == ["cpu"]
    assert setup_extras(choose("12.4", "cpu"), "12.4", None, "2.5.1", "Linux", (3, 11)) == ["cpu"]
    assert setup_extras(choose("12.4"), "12.4", None, "2.5.1", "Linux", (3, 11)) == ["cu124"]
    assert setup_extras(choose(None, torch_hip="6.4"), None, "6.4", "2.9.0", "Linux", (3, 11)) == ["triton"]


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
    assert "CUDA 11.7" in spconv_mismatch("1.13.1+cu117", "11.7", [])


def test_triton_machines_need_spconv_triton_and_accept_the_cpu_build_beside_it():
    msg = spconv_mismatch("2.9.0+cu130", "13.0", [])
    assert "spconv-triton is not installed" in msg and "CUDA 13.0" in msg and ".[triton]" in msg
    assert spconv_mismatch("2.9.0+cu130", "13.0", ["spconv", "spconv-triton"]) is None
    assert spconv_mismatch("2.9.0+rocm6.4", None, ["spconv", "spconv-triton"], torch_hip="6.4") is None
    assert spconv_mismatch("2.5.1+cu124", "12.4", ["spconv-cu124"], capability=(10, 0)).startswith(
        "spconv-triton is not installed")
    msg = spconv_mismatch("2.9.0+cu130", "13.0", ["spconv-cu126", "spconv-triton"])
    assert "spconv-cu126 is installed beside spconv-triton" in msg
    # forcing spconv's last build onto CUDA 13 is still another CUDA major: reported
    assert "another CUDA major" in spconv_mismatch("2.9.0+cu130", "13.0", ["spconv-cu126"], override="spconv-cu126")
    assert spconv_mismatch("2.8.0+cu128", "12.8", ["spconv-cu126"], override="spconv-cu126") is None
    assert "runs on GPUs only" in spconv_mismatch("2.13.0+cpu", None, ["spconv-triton"], override="triton")
    # spconv-triton beside a CPU torch's spconv (the triton-test extra) is no mismatch
    assert spconv_mismatch("2.13.0+cpu", None, ["spconv", "spconv-triton"]) is None


def test_conflicts_are_the_other_builds_and_their_cumm():
    chosen = choose("12.4").build
    assert conflicting_dists(chosen, ["spconv", "cumm", "spconv-cu124", "cumm-cu124"]) == ["cumm", "spconv"]
    assert conflicting_dists(chosen, ["spconv-cu124", "cumm-cu124", "spconv-triton"]) == []
    # spconv-triton keeps spconv's CPU build (the CPU path) and drops the CUDA ones
    assert conflicting_dists(SPCONV_TRITON, ["spconv", "cumm", "spconv-cu126", "cumm-cu126", "spconv-triton"]) == [
        "cumm-cu126", "spconv-cu126"]


def test_torchvision_pairs_with_torch_minor():
    assert torchvision_spec("2.5.1+cu124") == "torchvision==0.20.*"
    assert torchvision_spec("2.13.0+cpu") == "torchvision==0.28.*"
    assert torchvision_spec("1.13.1") is None


def test_pyproject_extras_are_the_known_builds():
    tomllib = pytest.importorskip("tomllib")
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for build in SPCONV_BUILDS:
        assert extras[build.extra] == [build.requirement]
    assert extras[SPCONV_TRITON.extra] == [SPCONV_TRITON.requirement, SPCONV_BUILDS[0].requirement]
    assert extras[TRITON_TEST_EXTRA][0] == SPCONV_TRITON.requirement and extras[TRITON_TEST_EXTRA][1].startswith("triton")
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


@pytest.mark.parametrize("args, extra, reason", [
    (["--torch-cuda", "13.0", "--torch-version", "2.13.0+cu130"], "triton", "no spconv build for CUDA 13.0"),
    (["--torch-cuda", "12.8"], "triton", "no spconv build for CUDA 12.8"),
    (["--torch-cuda", "12.6", "--capability", "10.0"], "triton", "compute capability 10.0 is newer"),
    (["--torch-cuda", "12.6", "--capability", "9.0"], "cu126", "spconv-cu126 matches CUDA 12.6"),
    (["--torch-hip", "6.4"], "triton", "spconv has no ROCm build"),
])
def test_cli_prints_the_choice_and_its_reason(args, extra, reason):
    proc = _wheels("extra", *args)
    assert proc.returncode == 0 and proc.stdout.strip() == extra, proc.stderr
    assert reason in proc.stderr


@pytest.mark.slow
def test_cli_check_accepts_this_environment_and_refuses_a_contradicting_override():
    import torch

    proc = _wheels("check")
    assert proc.returncode == 0, proc.stderr
    other = "spconv-cu124" if torch.version.cuda is None else "cpu"
    proc = _wheels("check", SPCONV=other)
    assert proc.returncode == 1 and "MISMATCH" in proc.stderr
