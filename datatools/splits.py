"""Which split of a nuScenes version trains and which one evaluates: one rule for every command.

nuScenes names its splits per version: ``v1.0-trainval`` trains on ``train`` and evaluates on
``val``, ``v1.0-mini`` on ``mini_train`` / ``mini_val`` (the devkit's
``nuscenes.utils.splits.create_splits_scenes``). A custom dataroot defines its splits in
``<dataroot>/<version>/splits.json`` (the devkit's custom-split file; the synthetic world writes
``train`` and ``val``). :func:`version_split_pair` applies that rule; ``shards.splits`` applies it
to a shard manifest, ``gaussianad-data check`` reports it.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

__all__ = ["SplitPair", "OFFICIAL_SPLIT_PAIRS", "DEFAULT_SPLIT_PAIR", "version_split_pair", "custom_split_names"]


@dataclass(frozen=True)
class SplitPair:
    """The training split and the evaluation split of one version.

    Attributes:
        train: the split the trainer and the input-free baselines use, e.g. ``mini_train``.
        eval: the split evaluation scores, e.g. ``mini_val``.
        why: where the pair comes from, in words (for messages), e.g. ``"v1.0-mini's official splits"``.
    """

    train: str
    eval: str
    why: str


OFFICIAL_SPLIT_PAIRS: dict[str, tuple[str, str]] = {"v1.0-mini": ("mini_train", "mini_val"),
                                                    "v1.0-trainval": ("train", "val")}
"""The devkit's training / evaluation split of each official version that has both."""

DEFAULT_SPLIT_PAIR: tuple[str, str] = ("train", "val")
"""The pair of any other version (a custom dataroot without its own pair in ``splits.json``)."""


def custom_split_names(dataroot: Path | str, version: str) -> Optional[list[str]]:
    """The keys of ``<dataroot>/<version>/splits.json``, or None when there is no such readable file."""
    path = Path(dataroot) / version / "splits.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return sorted(doc) if isinstance(doc, dict) else None


def version_split_pair(version: str, custom: Optional[Collection[str]] = None) -> SplitPair:
    """The training and evaluation split of ``version``.

    Args:
        version: the table folder, e.g. ``v1.0-mini``.
        custom: the split names of the dataroot's ``splits.json`` (:func:`custom_split_names`), if any.
    Returns:
        The official pair of an official version; else the first of ``(train, val)``,
        ``(mini_train, mini_val)`` that ``custom`` holds both of; else :data:`DEFAULT_SPLIT_PAIR`.
    """
    if version in OFFICIAL_SPLIT_PAIRS:
        return SplitPair(*OFFICIAL_SPLIT_PAIRS[version], why=f"{version}'s official splits")
    for pair in (DEFAULT_SPLIT_PAIR, OFFICIAL_SPLIT_PAIRS["v1.0-mini"]):
        if custom is not None and set(pair) <= set(custom):
            return SplitPair(*pair, why=f"the splits.json of {version}")
    return SplitPair(*DEFAULT_SPLIT_PAIR, why=f"the default pair for version {version!r}")
