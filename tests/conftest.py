"""Shared fixtures: the real nuScenes data beside the repository and a small synthetic dataroot."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REALDATA = REPO_ROOT.parent / "shared" / "realdata"

SYNTH_VERSION = "v1.0-synth"
"""Table folder of the synthetic dataroot (``NuScenes(version=SYNTH_VERSION, dataroot=synth_root)``)."""


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    """``shared/realdata`` next to the repository (real nuScenes keyframe and sequence)."""
    if not (REALDATA / "nuscenes-keyframe").is_dir():
        pytest.skip(f"real nuScenes fixtures not found at {REALDATA}")
    return REALDATA


@pytest.fixture(scope="session")
def synth_config():
    """The configuration of :func:`synth_root`: 2 scenes x 6 keyframes, 9 sweeps between keyframes,
    400x225 cameras, seed 0; scene ``synth-0001`` turns left; both scenes have lidarseg."""
    from datatools.synth import SynthConfig

    return SynthConfig(scenes=2, samples=6, seed=0)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory, synth_config) -> Path:
    """A small synthetic nuScenes dataroot, generated once per test session (about 10 s).

    Layout: ``<root>/v1.0-synth/`` tables, ``samples/``, ``sweeps/``, ``lidarseg/``, ``maps/`` (raster and
    ``expansion/singapore-onenorth.json``), ``synth_splits.json`` and ``truth/`` (analytic occupancy per
    keyframe, ``truth/world.json``). Treat it as read-only: every test of the session shares it.
    """
    from datatools.synth import generate

    root = tmp_path_factory.mktemp("synth") / "dataroot"
    generate(synth_config, root, progress=False)
    return root


@pytest.fixture(scope="module")
def one_intra_op_thread():
    """Pin torch to one intra-op thread for a module, restored after: the small models of the tests
    gain little from a second thread, and on a busy 2-core machine OpenMP barriers stall (a step
    measured 10x slower with 2 threads than with 1)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
