"""How many worker processes a parallel job starts when it is not told (``--workers``)."""

from __future__ import annotations

import os

__all__ = ["default_workers"]


def default_workers() -> int:
    """All cores this process may use (its CPU affinity where the platform has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)
