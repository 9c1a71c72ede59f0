"""The future and history horizons, one number each for the labels, the shards and the model."""

from __future__ import annotations

__all__ = ["FUTURE_STEPS", "HISTORY_STEPS"]

FUTURE_STEPS = 6
"""Future keyframes T+1 ... T+6 (3 s at 2 Hz): future occupancy, agent trajectories and ego
waypoints all reach this far."""

HISTORY_STEPS = 4
"""Past keyframes T-4 ... T-1 (2 s) of the ego history waypoints."""
