"""Shared fixtures: the real nuScenes data beside the repository and a small synthetic dataroot."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REALDATA = REPO_ROOT.parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    """``shared/realdata`` next to the repository (real nuScenes keyframe and sequence)."""
    if not (REALDATA / "nuscenes-keyframe").is_dir():
        pytest.skip(f"real nuScenes fixtures not found at {REALDATA}")
    return REALDATA
