"""A problem met while building labels: what was wrong (a :class:`DataError`'s fields) and what the
builder did about it. Problems travel from the worker processes to the manifest and the summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from datatools.errors import DataError

__all__ = ["Problem", "ACTIONS"]

ACTIONS: tuple[str, ...] = ("skipped_scene", "skipped_sample", "skipped_sweep", "degraded", "noted")
"""What the builder did: dropped the whole scene, one sample, one scan from aggregation, built the
sample with less information (documented per kind), or only noted a condition."""


@dataclass(frozen=True)
class Problem:
    """One problem, naming the file and the sample.

    Attributes:
        kind: machine-readable tag (:attr:`DataError.kind`, e.g. ``truncated_points``).
        message: what is wrong, in words.
        path: the offending file, when there is one.
        sample: the sample token (or scene name) concerned.
        action: one of :data:`ACTIONS`.
    """

    kind: str
    message: str
    path: Optional[str]
    sample: Optional[str]
    action: str

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"Problem.action must be one of {ACTIONS}, got {self.action!r}")

    @classmethod
    def from_error(cls, error: DataError, action: str, sample: Optional[str] = None) -> Problem:
        """Wrap a :class:`DataError`; ``sample`` overrides its sample when the error did not know it."""
        return cls(error.kind, error.message, error.path, sample or error.sample, action)

    def to_dict(self) -> dict:
        """The :meth:`DataError.to_dict` fields plus ``action``."""
        return {"kind": self.kind, "message": self.message, "path": self.path, "sample": self.sample,
                "action": self.action}

    @classmethod
    def from_dict(cls, d: dict) -> Problem:
        return cls(d["kind"], d["message"], d.get("path"), d.get("sample"), d["action"])

    def __str__(self) -> str:
        where = " | ".join(p for p in (f"file: {self.path}" if self.path else "",
                                       f"sample: {self.sample}" if self.sample else "") if p)
        return f"[{self.kind}] {self.message} ({self.action.replace('_', ' ')})" + (f" | {where}" if where else "")
