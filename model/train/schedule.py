"""Learning-rate schedule: linear warm-up then cosine decay, as a pure function of the step.

A pure function (no scheduler object with hidden state) means a resumed run gets exactly the
learning rate an uninterrupted one would have, from the step counter alone, and the schedule can
be plotted or tested without an optimizer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["CosineSchedule", "lr_factor", "bounded_warmup"]


def bounded_warmup(total_steps: int, warmup_steps: int, max_fraction: float) -> int:
    """The warm-up a run of ``total_steps`` gets: ``warmup_steps``, at most ``max_fraction`` of the run.

    So a short run (a demo, a probe) never spends its budget warming up: 500 asked warm-up steps
    in a 600-step run with ``max_fraction`` 0.1 become 60.

    Args:
        total_steps: optimizer steps of the run (>= 1).
        warmup_steps: the warm-up asked for (>= 0).
        max_fraction: the largest share of the run spent warming up, in ``[0, 1]``.
    Returns:
        ``min(warmup_steps, floor(max_fraction * total_steps))``, an int in ``[0, total_steps]``.
    """
    if total_steps < 1 or warmup_steps < 0 or not 0 <= max_fraction <= 1:
        raise ValueError(f"bounded_warmup needs total_steps >= 1, warmup_steps >= 0, max_fraction in [0, 1]; got "
                         f"{total_steps}, {warmup_steps}, {max_fraction}")
    return min(warmup_steps, int(math.floor(max_fraction * total_steps + 1e-9)))


def lr_factor(step: int, total_steps: int, warmup_steps: int, warmup_start: float, min_ratio: float) -> float:
    """Multiplier of the base learning rate at optimizer step ``step`` (0-based).

    - ``step < warmup_steps``: linear from ``warmup_start`` (at step 0) towards 1;
    - afterwards: cosine from 1 (at ``warmup_steps``) to ``min_ratio`` (at ``total_steps``), and
      ``min_ratio`` beyond.

    Args:
        step: optimizer steps taken so far.
        total_steps: length of the run in optimizer steps.
        warmup_steps: warm-up length (0 disables it).
        warmup_start: factor at step 0, in ``(0, 1]``.
        min_ratio: final factor, in ``[0, 1]``.
    Returns:
        The factor, a float in ``[min(warmup_start, min_ratio), 1]``.
    """
    if step < warmup_steps:
        return warmup_start + (1.0 - warmup_start) * step / warmup_steps
    decay_steps = max(total_steps - warmup_steps, 1)
    progress = min(max(step - warmup_steps, 0) / decay_steps, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class CosineSchedule:
    """The schedule's parameters (recorded in checkpoints); :meth:`factor` evaluates it."""

    total_steps: int
    warmup_steps: int
    warmup_start: float
    min_ratio: float

    def __post_init__(self) -> None:
        if self.total_steps < 1 or self.warmup_steps < 0:
            raise ValueError(f"schedule needs total_steps >= 1 and warmup_steps >= 0, got {self}")
        if not 0 < self.warmup_start <= 1 or not 0 <= self.min_ratio <= 1:
            raise ValueError(f"schedule needs warmup_start in (0, 1] and min_ratio in [0, 1], got {self}")

    def factor(self, step: int) -> float:
        """See :func:`lr_factor`."""
        return lr_factor(step, self.total_steps, self.warmup_steps, self.warmup_start, self.min_ratio)
