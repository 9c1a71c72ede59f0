"""Deterministic nuScenes tokens: 32 hex characters derived from the seed and a readable name."""

from __future__ import annotations

import hashlib

__all__ = ["make_token"]


def make_token(seed: int, name: str) -> str:
    """Token of the record called ``name`` (e.g. ``sample/synth-0000/3``) in the world of ``seed``."""
    return hashlib.md5(f"gaussianad-synth/{seed}/{name}".encode()).hexdigest()
