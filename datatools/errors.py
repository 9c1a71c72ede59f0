"""One exception type for bad input, so every stage can name the file and sample it failed on."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

__all__ = ["DataError"]


class DataError(Exception):
    """Bad or missing input data.

    Attributes:
        message: what is wrong, in words.
        path: the offending file or folder, when there is one.
        sample: the sample token (or scene name) concerned, when known.
        kind: a short machine-readable tag (``truncated_points``, ``nan_points``, ``missing_file``,
            ``missing_lidarseg``, ``unknown_category``, ``corrupt_shard``, ...), used in manifests.
    """

    def __init__(self, message: str, path: Optional[Path | str] = None, sample: Optional[str] = None,
                 kind: str = "bad_input") -> None:
        self.message = message
        self.path = str(path) if path is not None else None
        self.sample = sample
        self.kind = kind
        parts = [message]
        if path is not None:
            parts.append(f"file: {path}")
        if sample is not None:
            parts.append(f"sample: {sample}")
        super().__init__(" | ".join(parts))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "message": self.message, "path": self.path, "sample": self.sample}
