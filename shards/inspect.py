"""``gaussianad-data inspect S``: what a shard folder holds, from its manifest (no shard is read).

Prints one row per shard (scenes, samples, size, the first hex digits of its SHA-256) with a total
per split, then the supervision counts per flag and split, then the problems the writer recorded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from datatools.supervision import SUPERVISION_FLAGS
from shards.manifest import MANIFEST_JSON, ShardManifest
from shards.remote import exists, join, manifest_location, parent, redact

__all__ = ["ShardTable", "inspect_shards"]


@dataclass(frozen=True)
class ShardTable:
    """The folder's manifest plus which listed shard files are absent on disk."""

    folder: str
    manifest: ShardManifest
    missing: tuple[str, ...]

    def describe(self) -> str:
        """The tables as text (fixed-width columns)."""
        m = self.manifest
        out = [f"{self.folder}: schema {m.schema_version}, grid {'x'.join(map(str, m.grid.shape))} "
               f"({m.grid.voxel_size[0]} m), source {m.source.dataroot} ({m.source.version}), "
               f"labels {m.labels.path if m.labels else 'none'}", ""]
        rows = [("shard", "scenes", "samples", "MB", "sha256")]
        for split in m.splits:
            for sh in split.shards:
                flag = " (missing)" if sh.name in self.missing else ""
                rows.append((sh.name + flag, str(len(sh.scenes)), str(len(sh.samples)), f"{sh.bytes / 1e6:.1f}",
                             sh.sha256[:12]))
            rows.append((f"[{split.name}] total", str(split.num_scenes), str(split.num_samples),
                         f"{sum(s.bytes for s in split.shards) / 1e6:.1f}", ""))
        out += _table(rows, right=(1, 2, 3)) + [""]
        flags = [("flag", *(s.name for s in m.splits))]
        for i, f in enumerate(SUPERVISION_FLAGS):
            flags.append((f, *(f"{s.supervision_counts[i]} / {s.num_samples}" for s in m.splits)))
        out += _table(flags, right=tuple(range(1, len(m.splits) + 1)))
        problems = [(s.name, p) for s in m.splits for p in s.problems]
        if problems:
            out += ["", f"{len(problems)} problems recorded while sharding:"]
            out += [f"  [{name}] {p.describe()}" for name, p in problems[:50]]
            if len(problems) > 50:
                out.append(f"  ... and {len(problems) - 50} more in manifest.json")
        return "\n".join(out)


def inspect_shards(folder: Path | str) -> ShardTable:
    """Read a shard folder's manifest (a path or a URL) and note listed shards that are absent
    (for a URL, an HTTP ``HEAD`` or an fsspec ``isfile`` per shard: no shard is read).

    Raises:
        DataError: no readable manifest.
    """
    found = manifest_location(folder, MANIFEST_JSON)
    where = parent(found)
    manifest = ShardManifest.load(found)
    missing = tuple(sh.name for sh in manifest.shards if not exists(join(where, sh.name)))
    return ShardTable(redact(where), manifest, missing)


def _table(rows: list[tuple[str, ...]], right: tuple[int, ...]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, r in enumerate(rows):
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))]
        lines.append("  ".join(cells).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return lines
