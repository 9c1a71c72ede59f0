"""Read-only view of a label store (the output of ``gaussianad-data build-occ``), as the shard writer needs it.

The layout is the label store's published contract (docs/labels.md "Output")::

    L/manifest.json                               grid, config, per-sample supervision flags
    L/<scene_name>/<sample_token>/labels.npz      occupancy group       -> shard member occ.npz
    L/<scene_name>/<sample_token>/future.npz      future occupancy      -> future.npz
    L/<scene_name>/<sample_token>/trajectory.npz  ego motion, command   -> ego.npz
    L/<scene_name>/<sample_token>/agents.npz      boxes and futures     -> agents.npz
    L/<scene_name>/<sample_token>/map.npz         vector map            -> map.npz

The file names, member names and arrays come from one table, :mod:`datatools.label_groups`. Any
file may be missing for any sample; the flags say what the build produced. ``shards`` reads
the files, never the ``labels`` package (the dependency runs ``cli -> shards -> datatools``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.label_groups import LABEL_GROUPS
from datatools.supervision import SUPERVISION_FLAGS

__all__ = ["LabelStore", "open_label_store", "LABEL_FILES"]

_FORMAT = "gaussianad-labels"

LABEL_FILES: tuple[tuple[str, str], ...] = tuple((g.member, g.file) for g in LABEL_GROUPS)
"""``(shard member, label-store file name)`` pairs, in member order."""


@dataclass(frozen=True)
class LabelStore:
    """A label store on disk.

    Attributes:
        root: the store's folder.
        grid: the grid its occupancy arrays use.
        parameters: the build parameters (the manifest's ``config``, JSON values), copied into the
            shard manifest.
        code_version: the label code's version as recorded (JSON values; '' when absent).
        flags: sample token -> supervision flags in SUPERVISION_FLAGS order, as the build recorded them.
        scenes: sample token -> scene name, for samples the manifest lists.
    """

    root: Path
    grid: GridSpec
    parameters: Any
    code_version: Any
    flags: dict = field(default_factory=dict)
    scenes: dict = field(default_factory=dict)

    def sample_dir(self, scene: str, token: str) -> Path:
        return self.root / scene / token

    def files(self, scene: str, token: str) -> tuple[tuple[str, Path], ...]:
        """``(shard member, path)`` of the label files that exist for one sample, in member order."""
        folder = self.sample_dir(scene, token)
        return tuple((member, folder / name) for member, name in LABEL_FILES if (folder / name).is_file())

    def sample_flags(self, token: str) -> Optional[tuple[bool, ...]]:
        """The recorded flags of a sample, or None when the manifest does not list it."""
        return self.flags.get(token)


def open_label_store(root: Path | str) -> LabelStore:
    """Open a label store by its ``manifest.json``.

    The manifest (``format`` ``gaussianad-labels``) gives ``grid``, ``config`` (the build parameters),
    ``code_version`` and ``samples``: a list of ``{"token", "scene", "flags": {flag: bool}, ...}``.

    Raises:
        DataError: the folder or its manifest is missing or unreadable, of another format, or its
            grid is invalid.
    """
    root = Path(root).resolve()
    path = root / "manifest.json"
    if not root.is_dir():
        raise DataError("label store folder does not exist", root, kind="missing_labels")
    if not path.is_file():
        raise DataError("label store has no manifest.json (was build-occ run?)", path, kind="missing_labels")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"label manifest is not valid JSON: {exc}", path, kind="bad_labels") from None
    if not isinstance(doc, dict) or doc.get("format", _FORMAT) != _FORMAT:
        raise DataError(f"not a label store manifest (format {doc.get('format') if isinstance(doc, dict) else None!r})",
                        path, kind="bad_labels")
    if "grid" not in doc:  # the default grid has changed over versions: never guess it
        raise DataError("label manifest has no grid (a store from an old version: rebuild it)", path,
                        kind="bad_labels")
    try:
        grid = GridSpec.from_dict(doc["grid"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"label manifest has an invalid grid: {exc}", path, kind="bad_labels") from None
    flags: dict[str, tuple[bool, ...]] = {}
    scenes: dict[str, str] = {}
    for entry in doc.get("samples", []):
        token = entry.get("token") if isinstance(entry, dict) else None
        recorded = entry.get("flags", {}) if isinstance(entry, dict) else None
        if not isinstance(token, str) or not isinstance(recorded, dict):
            raise DataError("label manifest has a malformed sample entry", path, str(token), kind="bad_labels")
        flags[token] = tuple(bool(recorded.get(name, False)) for name in SUPERVISION_FLAGS)
        if "scene" in entry:
            scenes[token] = str(entry["scene"])
    return LabelStore(root, grid, doc.get("config", {}), doc.get("code_version", ""), flags, scenes)
