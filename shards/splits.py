"""The splits a command reads from a shard manifest when none is named, and the guard against
training on the evaluation split.

The manifest records its source version and the splits it holds; the version's pair
(:func:`datatools.splits.version_split_pair`: ``train`` / ``val``, ``mini_train`` / ``mini_val``, or
the dataroot's ``splits.json``) decides the defaults: ``gaussianad-train`` trains on the training
split, ``gaussianad-eval`` scores the evaluation split and fits its baselines on the training split.
Training on the evaluation split, or on a split that shares a scene with it, needs an explicit
``allow_eval_split`` (``--allow-eval-split``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from datatools.errors import DataError
from datatools.splits import SplitPair, custom_split_names, version_split_pair
from shards.manifest import ShardManifest

__all__ = ["EvalSplitError", "EvalSplits", "manifest_split_pair", "training_split", "evaluation_splits"]


class EvalSplitError(ValueError):
    """Training was asked on a split that evaluation uses, without ``allow_eval_split``."""


@dataclass(frozen=True)
class EvalSplits:
    """What ``gaussianad-eval`` reads.

    Attributes:
        split: the split to score, or None for every split of the shards.
        baseline: the split the input-free baselines are fitted on.
        notes: what was chosen for the user and why, one line each (printed on stderr).
        baseline_missing: when the manifest lacks the baselines' split, why that split and what it
            holds instead, as a parenthesis for the "no baselines" message; else "".
    """

    split: Optional[str]
    baseline: str
    notes: tuple[str, ...] = ()
    baseline_missing: str = ""


def manifest_split_pair(manifest: ShardManifest) -> SplitPair:
    """The training / evaluation pair of the manifest's source version (reading the source
    dataroot's ``splits.json`` when it is reachable from here)."""
    source = manifest.source
    custom = custom_split_names(source.dataroot, source.version) if source.dataroot else None
    return version_split_pair(source.version, custom)


def _names(manifest: ShardManifest) -> list[str]:
    return [s.name for s in manifest.splits]


def _has(manifest: ShardManifest) -> str:
    return ", ".join(_names(manifest)) or "none"


def training_split(manifest: ShardManifest, requested: Optional[str] = None, allow_eval_split: bool = False,
                   where: Optional[str] = None) -> str:
    """The split to train on.

    Args:
        manifest: the shards' manifest.
        requested: the split named by the user, or None for the version's training split.
        allow_eval_split: allow the evaluation split, or a split sharing a scene with it.
        where: the manifest's path, to name it in errors.
    Returns:
        The split's name (present in the manifest).
    Raises:
        DataError: the manifest has no such split (the message says which it has and how to make
            the missing one).
        EvalSplitError: the split is the evaluation split or shares scenes with it, and
            ``allow_eval_split`` is False.
    """
    pair = manifest_split_pair(manifest)
    split = requested or pair.train
    if split not in _names(manifest):
        how = "" if requested else (f"; {split!r} is the training split ({pair.why}): write it with "
                                    f"`gaussianad-data shard ... --split {split}`, or name another with --split")
        raise DataError(f"the shard manifest has no {split!r} split (has: {_has(manifest)}){how}", where,
                        kind="missing_split")
    if allow_eval_split:
        return split
    if split == pair.eval:
        raise EvalSplitError(f"{split!r} is the evaluation split ({pair.why}): training on it needs "
                             "--allow-eval-split")
    if pair.eval in _names(manifest):
        shared = sorted({sc for sh in manifest.split(split).shards for sc in sh.scenes}
                        & {sc for sh in manifest.split(pair.eval).shards for sc in sh.scenes})
        if shared:
            more = f" and {len(shared) - 3} more" if len(shared) > 3 else ""
            raise EvalSplitError(f"split {split!r} shares {len(shared)} scene(s) with the evaluation split "
                                 f"{pair.eval!r} ({', '.join(shared[:3])}{more}): training on it needs "
                                 "--allow-eval-split")
    return split


def evaluation_splits(manifest: Optional[ShardManifest], requested: Optional[str] = None,
                      baseline: Optional[str] = None) -> EvalSplits:
    """The split to score and the split the baselines are fitted on.

    Args:
        manifest: the shards' manifest, or None (shards named by a pattern): the split is kept as
            given and the baselines' default is ``train``.
        requested: the split named by the user (None: the version's evaluation split when the
            manifest holds it, else every split, with a note saying so).
        baseline: the baselines' split named by the user (None: the version's training split).
    Returns:
        :class:`EvalSplits`; a named split the manifest lacks is passed on unchanged (reading it
        raises the error that names the manifest).
    """
    if manifest is None:
        return EvalSplits(requested, baseline or "train")
    pair = manifest_split_pair(manifest)
    notes = []
    split = requested
    if split is None:
        if pair.eval in _names(manifest):
            split = pair.eval
        else:
            notes.append(f"no {pair.eval!r} split (the evaluation split of {pair.why}) in the shards' manifest "
                         f"(has: {_has(manifest)}): evaluating every split")
    chosen = baseline or pair.train
    why = f"the training split of {pair.why}; " if baseline is None else ""
    missing = "" if chosen in _names(manifest) else (f" ({why}it has: {_has(manifest)}; name one with "
                                                     "--baseline-split)")
    return EvalSplits(split, chosen, tuple(notes), missing)
