"""The shard manifest: ``S/manifest.json`` and ``S/manifest.parquet``.

One manifest describes a shard folder: the schema version, the grid, the source dataroot and
version, the label store and its parameters, and per split every shard with its SHA-256, size,
scenes, supervision counts and samples (token, scene, position, byte offset and size in the tar,
flags), plus the samples that were skipped or noted as problems. The JSON is the source of truth;
the Parquet file has one row per sample (the same facts, for pandas / pyarrow queries) and the
JSON header in its schema metadata. Both are written atomically, and hold nothing that varies
between two runs on the same input (no clock time).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.supervision import SUPERVISION_FLAGS

__all__ = ["Problem", "SampleEntry", "ShardEntry", "SplitEntry", "SourceInfo", "LabelInfo", "ShardManifest",
           "MANIFEST_JSON", "MANIFEST_PARQUET", "write_json_atomic",
           "shard_entry_to_dict", "shard_entry_from_dict", "problem_to_dict"]

MANIFEST_JSON = "manifest.json"
MANIFEST_PARQUET = "manifest.parquet"
_FORMAT = "gaussianad-shards"
_PARQUET_KEY = b"gaussianad_manifest"


@dataclass(frozen=True)
class Problem:
    """A bad input met while sharding.

    Attributes:
        kind: DataError kind (``missing_image``, ``corrupt_image``, ``bad_label_file``, ...).
        message: what is wrong.
        path: the offending file, if any.
        sample: the sample token, if any.
        action: ``skipped`` (the sample is not in the shards) or ``noted`` (packed; a flag or label
            group was dropped).
        shard: the shard the sample belongs to ('' when it failed before being assigned).
    """

    kind: str
    message: str
    path: Optional[str]
    sample: Optional[str]
    action: str
    shard: str = ""

    @classmethod
    def from_error(cls, exc: DataError, action: str, shard: str = "") -> Problem:
        return cls(exc.kind, exc.message, exc.path, exc.sample, action, shard)

    def describe(self) -> str:
        where = ", ".join(x for x in (f"sample {self.sample}" if self.sample else "",
                                      f"file {self.path}" if self.path else "") if x)
        return f"[{self.action}] {self.kind}: {self.message}" + (f" ({where})" if where else "")


@dataclass(frozen=True)
class SampleEntry:
    """One sample of a shard.

    Attributes:
        token, scene: identifiers; sample_index: position in the scene.
        timestamp: microseconds.
        position: position in the shard (0-based).
        offset: byte offset of its first tar header in the shard; bytes: its size in the tar.
        cameras: camera channels packed.
        supervision: flags in SUPERVISION_FLAGS order.
    """

    token: str
    scene: str
    sample_index: int
    timestamp: int
    position: int
    offset: int
    bytes: int
    cameras: tuple[str, ...]
    supervision: tuple[bool, ...]


@dataclass(frozen=True)
class ShardEntry:
    """One shard file: name (relative to the folder), SHA-256 (hex), size, scenes, samples."""

    name: str
    sha256: str
    bytes: int
    scenes: tuple[str, ...]
    samples: tuple[SampleEntry, ...]

    @property
    def supervision_counts(self) -> tuple[int, ...]:
        """Samples with each flag True, SUPERVISION_FLAGS order."""
        return tuple(sum(s.supervision[i] for s in self.samples) for i in range(len(SUPERVISION_FLAGS)))


@dataclass(frozen=True)
class SplitEntry:
    """The shards of one split and the problems met writing them."""

    name: str
    num_scenes: int
    shards: tuple[ShardEntry, ...]
    problems: tuple[Problem, ...] = ()

    @property
    def num_samples(self) -> int:
        return sum(len(s.samples) for s in self.shards)

    @property
    def supervision_counts(self) -> tuple[int, ...]:
        counts = [s.supervision_counts for s in self.shards]
        return tuple(sum(c[i] for c in counts) for i in range(len(SUPERVISION_FLAGS)))


@dataclass(frozen=True)
class SourceInfo:
    """The dataroot the shards were made from."""

    dataroot: str
    version: str


@dataclass(frozen=True)
class LabelInfo:
    """The label store packed: its folder, code version and build parameters (JSON values, as recorded)."""

    path: str
    code_version: Any
    parameters: Any = None


@dataclass(frozen=True)
class ShardManifest:
    """Everything ``S/manifest.json`` says.

    Attributes:
        schema_version: the sample layout of every shard listed.
        grid: the occupancy grid.
        source: dataroot and version.
        labels: the label store, or None for shards without labels.
        splits: one entry per split in the folder, by name.
    """

    schema_version: int
    grid: GridSpec
    source: SourceInfo
    labels: Optional[LabelInfo]
    splits: tuple[SplitEntry, ...] = field(default_factory=tuple)

    def split(self, name: str) -> SplitEntry:
        for s in self.splits:
            if s.name == name:
                return s
        raise KeyError(f"manifest has no split {name!r} (has: {', '.join(s.name for s in self.splits) or 'none'})")

    @property
    def shards(self) -> tuple[ShardEntry, ...]:
        """Every shard of every split, in split then shard order."""
        return tuple(sh for s in self.splits for sh in s.shards)

    def with_split(self, entry: SplitEntry) -> ShardManifest:
        """This manifest with ``entry`` replacing (or added after) the split of the same name."""
        others = tuple(s for s in self.splits if s.name != entry.name)
        return replace(self, splits=tuple(sorted((*others, entry), key=lambda s: s.name)))

    def same_origin(self, other: ShardManifest) -> bool:
        """True when both describe shards of the same schema, grid, dataroot and label store."""
        return (self.schema_version, self.grid, self.source, self.labels) == \
               (other.schema_version, other.grid, other.source, other.labels)

    # ---------------------------------------------------------------------------------- JSON
    def header_dict(self) -> dict:
        return {
            "format": _FORMAT,
            "schema_version": self.schema_version,
            "grid": self.grid.to_dict(),
            "source": {"dataroot": self.source.dataroot, "version": self.source.version},
            "labels": None if self.labels is None else {"path": self.labels.path,
                                                        "code_version": self.labels.code_version,
                                                        "parameters": self.labels.parameters},
            "supervision_flags": list(SUPERVISION_FLAGS),
        }

    def to_dict(self) -> dict:
        doc = self.header_dict()
        doc["splits"] = {s.name: _split_to_dict(s) for s in self.splits}
        return doc

    @classmethod
    def from_dict(cls, doc: dict, path: Optional[Path | str] = None) -> ShardManifest:
        """Parse a manifest dict.

        Raises:
            DataError: not a shard manifest, or a missing / malformed field.
        """
        try:
            if doc.get("format") != _FORMAT:
                raise DataError(f"not a shard manifest (format {doc.get('format')!r})", path, kind="bad_manifest")
            flags = list(doc["supervision_flags"])
            if not flags or flags != list(SUPERVISION_FLAGS[:len(flags)]):  # older manifests: a prefix
                raise DataError(f"manifest lists flags {flags}, this code knows {list(SUPERVISION_FLAGS)}", path,
                                kind="bad_manifest")
            lab = doc["labels"]
            return cls(
                schema_version=int(doc["schema_version"]),
                grid=GridSpec.from_dict(doc["grid"]),
                source=SourceInfo(str(doc["source"]["dataroot"]), str(doc["source"]["version"])),
                labels=None if lab is None else LabelInfo(str(lab["path"]), lab["code_version"],
                                                          lab.get("parameters")),
                splits=tuple(_split_from_dict(name, s, len(flags)) for name, s in doc["splits"].items()),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"malformed shard manifest: {type(exc).__name__}: {exc}", path,
                            kind="bad_manifest") from None

    @classmethod
    def load(cls, path: Path | str) -> ShardManifest:
        """Read ``manifest.json`` (a folder means ``<folder>/manifest.json``), from disk or from a URL
        (``http(s)://``, or any fsspec protocol with the ``remote`` extra: see :mod:`shards.remote`).

        Raises:
            DataError: missing, unreachable, not JSON, or malformed.
        """
        from shards.remote import is_url, manifest_location, read_bytes, redact

        if is_url(path):
            url = manifest_location(path, MANIFEST_JSON)
            try:
                data = read_bytes(url)
            except DataError as exc:
                if exc.kind == "missing_shards":
                    raise DataError("shard manifest not found", exc.path, kind="missing_manifest") from None
                raise
            return cls._parse(data, redact(url))
        path = Path(path)
        if path.is_dir():
            path = path / MANIFEST_JSON
        if not path.is_file():
            raise DataError("shard manifest not found", path, kind="missing_manifest")
        return cls._parse(path.read_bytes(), path)

    @classmethod
    def _parse(cls, data: bytes, where: Path | str) -> ShardManifest:
        try:
            doc = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"shard manifest is not valid JSON: {exc}", where, kind="bad_manifest") from None
        if not isinstance(doc, dict):
            raise DataError("shard manifest is not a JSON object", where, kind="bad_manifest")
        return cls.from_dict(doc, where)

    def write(self, folder: Path | str) -> None:
        """Write ``manifest.json`` and ``manifest.parquet`` into ``folder``, each atomically."""
        folder = Path(folder)
        write_json_atomic(folder / MANIFEST_JSON, self.to_dict())
        import pyarrow.parquet as pq

        tmp = folder / f".{MANIFEST_PARQUET}.tmp"
        pq.write_table(self.parquet_table(), tmp)
        os.replace(tmp, folder / MANIFEST_PARQUET)

    # ------------------------------------------------------------------------------- Parquet
    def parquet_table(self):
        """One row per sample: split, shard (name, sha256, bytes), sample fields, one bool column per flag.

        Returns a ``pyarrow.Table`` whose schema metadata ``gaussianad_manifest`` holds the JSON header.
        """
        import pyarrow as pa

        cols: dict[str, list] = {k: [] for k in (
            "split", "shard", "shard_sha256", "shard_bytes", "position", "sample_token", "scene", "sample_index",
            "timestamp", "offset", "bytes", "cameras")}
        flags: dict[str, list] = {f: [] for f in SUPERVISION_FLAGS}
        for split in self.splits:
            for shard in split.shards:
                for s in shard.samples:
                    for k, v in (("split", split.name), ("shard", shard.name), ("shard_sha256", shard.sha256),
                                 ("shard_bytes", shard.bytes), ("position", s.position), ("sample_token", s.token),
                                 ("scene", s.scene), ("sample_index", s.sample_index), ("timestamp", s.timestamp),
                                 ("offset", s.offset), ("bytes", s.bytes), ("cameras", list(s.cameras))):
                        cols[k].append(v)
                    for f, v in zip(SUPERVISION_FLAGS, s.supervision):
                        flags[f].append(bool(v))
        types = {"split": pa.string(), "shard": pa.string(), "shard_sha256": pa.string(), "shard_bytes": pa.int64(),
                 "position": pa.int32(), "sample_token": pa.string(), "scene": pa.string(),
                 "sample_index": pa.int32(), "timestamp": pa.int64(), "offset": pa.int64(), "bytes": pa.int64(),
                 "cameras": pa.list_(pa.string())}
        arrays = [pa.array(cols[k], type=t) for k, t in types.items()]
        arrays += [pa.array(flags[f], type=pa.bool_()) for f in SUPERVISION_FLAGS]
        names = list(types) + [f"supervision_{f}" for f in SUPERVISION_FLAGS]
        meta = {_PARQUET_KEY: json.dumps(self.header_dict(), sort_keys=True).encode()}
        return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def write_json_atomic(path: Path, doc: Any) -> None:
    """Write JSON to ``path`` through a hidden temporary file and a rename (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


def _split_to_dict(s: SplitEntry) -> dict:
    return {
        "num_scenes": s.num_scenes,
        "num_samples": s.num_samples,
        "supervision_counts": dict(zip(SUPERVISION_FLAGS, s.supervision_counts)),
        "shards": [shard_entry_to_dict(sh) for sh in s.shards],
        "problems": [problem_to_dict(p) for p in s.problems],
    }


def _split_from_dict(name: str, d: dict, num_flags: int) -> SplitEntry:
    return SplitEntry(name, int(d["num_scenes"]), tuple(shard_entry_from_dict(sh, num_flags) for sh in d["shards"]),
                      tuple(Problem(**p) for p in d.get("problems", [])))


def shard_entry_to_dict(sh: ShardEntry) -> dict:
    """A shard entry as JSON values (inverse of :func:`shard_entry_from_dict`)."""
    return {
        "name": sh.name, "sha256": sh.sha256, "bytes": sh.bytes, "num_samples": len(sh.samples),
        "scenes": list(sh.scenes), "supervision_counts": dict(zip(SUPERVISION_FLAGS, sh.supervision_counts)),
        "samples": [{"token": s.token, "scene": s.scene, "sample_index": s.sample_index, "timestamp": s.timestamp,
                     "position": s.position, "offset": s.offset, "bytes": s.bytes, "cameras": list(s.cameras),
                     "supervision": [bool(v) for v in s.supervision]} for s in sh.samples],
    }


def shard_entry_from_dict(d: dict, num_flags: int = len(SUPERVISION_FLAGS)) -> ShardEntry:
    """Parse :func:`shard_entry_to_dict` output; ValueError / KeyError / TypeError when malformed.

    ``num_flags``: the flags the manifest records (the first ``num_flags`` of SUPERVISION_FLAGS: an
    older manifest records fewer); the flags it lacks are False."""
    pad = (False,) * (len(SUPERVISION_FLAGS) - num_flags)
    for s in d["samples"]:
        if len(s["supervision"]) != num_flags:
            raise ValueError(f"sample {s['token']} lists {len(s['supervision'])} flags, expected {num_flags}")
    samples = tuple(SampleEntry(str(s["token"]), str(s["scene"]), int(s["sample_index"]), int(s["timestamp"]),
                                int(s["position"]), int(s["offset"]), int(s["bytes"]), tuple(s["cameras"]),
                                tuple(bool(v) for v in s["supervision"]) + pad) for s in d["samples"])
    return ShardEntry(str(d["name"]), str(d["sha256"]), int(d["bytes"]), tuple(d["scenes"]), samples)


def problem_to_dict(p: Problem) -> dict:
    """A problem as JSON values."""
    return {"kind": p.kind, "message": p.message, "path": p.path, "sample": p.sample, "action": p.action,
            "shard": p.shard}
