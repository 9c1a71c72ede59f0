"""``gaussianad-data check``: what a nuScenes-format dataroot holds, what it lacks and what each
absence costs, before any long job.

It reads the tables with the official devkit (:class:`~datatools.nuscenes_source.NuScenesSource`)
and reports, per label group ``build-occ`` enables: lidarseg (records against files, including
the devkit's own refusal of a dataroot whose file count differs from its records), LiDAR sweeps
per keyframe, the basemap and the map expansion per location, the CAN bus expansion, the camera
files; then the splits of the version and an estimate of disk, memory and time for ``build-occ``
and ``shard`` on this machine from the measured per-keyframe costs
(:data:`datatools.measured_costs.MEASURED`). :attr:`CheckReport.ok` is False when the default path
(``build-occ`` then ``shard`` then ``gaussianad-train`` on the version's training split) cannot run.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from datatools.errors import DataError
from datatools.measured_costs import MEASURED, MeasuredCosts
from datatools.records import CAMERA_CHANNELS, REQUIRED_TABLES
from datatools.splits import SplitPair, custom_split_names, version_split_pair

__all__ = ["Finding", "SplitCount", "Estimate", "CheckReport", "check_dataroot"]


_SHOWN = 10  # files listed per finding; the rest are counted


@dataclass(frozen=True)
class Finding:
    """One thing the check found.

    Attributes:
        group: ``tables``, ``devkit``, ``lidarseg``, ``sweeps``, ``cameras``, ``maps``,
            ``map expansion``, ``CAN bus`` or ``splits``.
        status: ``ok``, ``partial`` (some missing), ``missing`` (all missing) or ``fatal`` (the default
            path cannot run).
        what: what is there or missing, in words.
        cost: what the absence costs and how to get the missing part ("" when ok).
        files: missing files (the first few; ``more`` counts the rest), relative to the dataroot.
        more: missing files not listed in ``files``.
    """

    group: str
    status: str
    what: str
    cost: str = ""
    files: tuple[str, ...] = ()
    more: int = 0

    @property
    def blocking(self) -> bool:
        return self.status == "fatal"


@dataclass(frozen=True)
class SplitCount:
    """A split of the version: ``held`` of its ``total`` scenes are in the dataroot, ``keyframes`` theirs."""

    name: str
    held: int
    total: int
    keyframes: int


@dataclass(frozen=True)
class Estimate:
    """Estimated cost of one stage over the whole dataroot on this machine.

    Attributes:
        stage: ``build-occ`` or ``shard``.
        keyframes: keyframes it processes.
        workers: parallel workers assumed.
        wall_s: wall-clock seconds; cpu_s: CPU seconds.
        memory_mib: peak resident memory of all workers together, MiB.
        disk_bytes: bytes it writes.
        basis: where the per-keyframe numbers come from.
    """

    stage: str
    keyframes: int
    workers: int
    wall_s: float
    cpu_s: float
    memory_mib: float
    disk_bytes: float
    basis: str


@dataclass(frozen=True)
class CheckReport:
    """Everything :func:`check_dataroot` found.

    Attributes:
        dataroot, version: what was checked.
        scenes, keyframes: counts in the tables (0 when they could not be read).
        findings: in report order.
        splits: the version's splits that have at least one scene here (official and ``splits.json``).
        pair: the training / evaluation split the commands default to.
        estimates: ``build-occ`` and ``shard`` (empty when the tables could not be read).
    """

    dataroot: Path
    version: str
    scenes: int
    keyframes: int
    findings: tuple[Finding, ...]
    splits: tuple[SplitCount, ...] = ()
    pair: Optional[SplitPair] = None
    estimates: tuple[Estimate, ...] = ()

    @property
    def ok(self) -> bool:
        """True when the default path can run (no finding is fatal)."""
        return not any(f.blocking for f in self.findings)

    @property
    def complete(self) -> bool:
        """True when nothing at all is missing."""
        return all(f.status == "ok" for f in self.findings)

    def finding(self, group: str) -> Finding:
        """The finding of ``group`` (KeyError when there is none)."""
        for f in self.findings:
            if f.group == group:
                return f
        raise KeyError(group)

    def describe(self) -> str:
        """The report as the command prints it."""
        lines = [f"check {self.dataroot} version {self.version}: {self.scenes} scenes, {self.keyframes} keyframes"]
        for f in self.findings:
            lines.append(f"  [{f.status}] {f.group}: {f.what}")
            if f.cost:
                lines.append(f"      -> {f.cost}")
            for name in f.files:
                lines.append(f"         {name}")
            if f.more:
                lines.append(f"         ... and {f.more} more")
        if self.splits:
            lines.append("  splits: " + ", ".join(f"{s.name} ({s.held} of {s.total} scenes, {s.keyframes} keyframes)"
                                                  for s in self.splits))
        if self.pair is not None:
            lines.append(f"  training / evaluation split: {self.pair.train} / {self.pair.eval} ({self.pair.why})")
        for e in self.estimates:
            lines.append(f"  estimate {e.stage}: {e.keyframes} keyframes on {e.workers} worker(s): "
                         f"{_duration(e.wall_s)} wall ({e.cpu_s / 3600:.2f} CPU-h), {e.memory_mib / 1024:.1f} GiB "
                         f"memory, {e.disk_bytes / 1e9:.2f} GB on disk")
            lines.append(f"      ({e.basis})")
        lines.append("  result: " + ("the default path can run" if self.ok else
                                     "the default path cannot run: " + "; ".join(
                                         f"{f.group}: {f.what}" for f in self.findings if f.blocking)))
        return "\n".join(lines)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _listed(files: list[str]) -> tuple[tuple[str, ...], int]:
    return tuple(files[:_SHOWN]), max(0, len(files) - _SHOWN)


def _status(missing: int, total: int) -> str:
    return "ok" if missing == 0 else ("missing" if missing >= total else "partial")


# ------------------------------------------------------------------------------------- tables
def _tables(dataroot: Path, version: str) -> Optional[Finding]:
    """A fatal finding when the version folder or a required table is missing, else None."""
    root = dataroot / version
    if not root.is_dir():
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and (p / "scene.json").is_file()) \
            if dataroot.is_dir() else []
        return Finding("tables", "fatal", f"no table folder {version}/ in the dataroot (found: "
                       f"{', '.join(found) or 'none'})", "extract the metadata archive (v1.0-mini.tgz or "
                       "v1.0-trainval_meta.tgz) into the dataroot, or pass the --version it holds", (version,))
    missing = [f"{version}/{t}.json" for t in REQUIRED_TABLES if not (root / f"{t}.json").is_file()]
    if missing:
        files, more = _listed(missing)
        return Finding("tables", "fatal", f"{len(missing)} of the {len(REQUIRED_TABLES)} tables the devkit needs "
                       "are missing", "nothing can run: re-extract the metadata archive of the version", files, more)
    return None


def _basemaps(dataroot: Path, version: str) -> Optional[Finding]:
    """A fatal finding when a basemap PNG named by ``map.json`` is missing (the devkit then refuses)."""
    import json

    try:
        maps = json.loads((dataroot / version / "map.json").read_text())
    except (OSError, ValueError) as exc:
        return Finding("maps", "fatal", f"map.json is unreadable: {exc}", "re-extract the metadata archive")
    missing = sorted({m.get("filename", "") for m in maps if not (dataroot / m.get("filename", "")).is_file()})
    if missing:
        files, more = _listed(missing)
        return Finding("maps", "fatal", f"{len(missing)} basemap raster(s) named by map.json are missing",
                       "the devkit refuses the dataroot without them ('map mask ... does not exist'): extract "
                       "maps/*.png from the metadata archive (v1.0-mini.tgz or v1.0-trainval_meta.tgz)", files, more)
    return None


# ------------------------------------------------------------------------------ label groups
def _lidarseg(src, keyframe_tokens: list[str]) -> Finding:
    report = src.lidarseg_files
    absent_cost = ("the static scene (road, sidewalk, terrain, buildings, vegetation) is 255, occupied with its "
                   "class unknown, and trains geometry only; objects take their box class; occupancy mIoU has no "
                   "static classes. Get nuScenes-lidarseg-all-v1.0.tar.bz2 and extract it into the dataroot")
    if not report.has_table:
        return Finding("lidarseg", "missing", f"no {src.version}/lidarseg.json", absent_cost)
    with_record = sum(1 for t in keyframe_tokens
                      if src.has_lidarseg_record(src.nusc.get("sample", t)["data"].get("LIDAR_TOP", "")))
    parts = [f"{report.records} records for {with_record} of {len(keyframe_tokens)} keyframes"]
    if report.missing:
        files, more = _listed([f for _, f in report.missing])
        parts.append(f"{len(report.missing)} label file(s) missing")
        cost = (f"the devkit alone refuses this dataroot ('{report.devkit_message()}'); build-occ loads it "
                f"without those records and builds these {len(report.missing)} sample(s) without lidarseg "
                "(their static scene 255), each reported as missing_lidarseg. To stop instead: build-occ "
                "--strict fails the run; or restore the files from nuScenes-lidarseg-all-v1.0.tar.bz2")
        return Finding("lidarseg", "partial", ", ".join(parts), cost, files, more)
    if report.stray:
        files, more = _listed(list(report.stray))
        return Finding("lidarseg", "partial", f"{parts[0]}, {len(report.stray)} stray .bin file(s) no record names",
                       f"the devkit alone refuses this dataroot ('{report.devkit_message()}'); the project ignores "
                       "them; delete them to load the dataroot with the devkit directly", files, more)
    if with_record < len(keyframe_tokens):
        return Finding("lidarseg", "partial", parts[0], "the keyframes without a record build as without lidarseg "
                       "(static scene 255), each reported as missing_lidarseg")
    return Finding("lidarseg", "ok", parts[0])


def _progress(items: list, desc: str, progress: bool) -> Iterable:
    return tqdm(items, desc=f"check {desc}", unit="scene", disable=not progress, dynamic_ncols=True, leave=False)


def _sweeps(src, scenes: list, progress: bool) -> Finding:
    keyframes = sweeps = 0
    missing_key: list[str] = []
    missing_sweeps: list[str] = []
    for rec in _progress(scenes, "sweeps", progress):
        for scan in src.sweeps(rec):
            if scan.is_key_frame:
                keyframes += 1
            else:
                sweeps += 1
            if not scan.path.is_file():
                (missing_key if scan.is_key_frame else missing_sweeps).append(
                    str(scan.path.relative_to(src.dataroot)))
    per = sweeps / max(keyframes - len(scenes), 1)
    what = f"{per:.1f} LiDAR sweeps between keyframes ({sweeps} sweeps, {keyframes} keyframe scans)"
    if missing_key:
        files, more = _listed(missing_key + missing_sweeps)
        return Finding("sweeps", "partial", f"{what}; {len(missing_key)} keyframe scan(s) and {len(missing_sweeps)} "
                       "sweep file(s) missing", "a keyframe without its scan gets no labels (build-occ reports it "
                       "as missing_file) and shard skips it; a missing sweep is left out of the aggregation. Re-"
                       "extract the samples/ and sweeps/ archives", files, more)
    if missing_sweeps:
        files, more = _listed(missing_sweeps)
        return Finding("sweeps", "partial", f"{what}; {len(missing_sweeps)} sweep file(s) missing",
                       "each missing sweep is left out of the aggregation (reported by build-occ): fewer points, "
                       "sparser labels. Re-extract the sweeps/ archives", files, more)
    if sweeps == 0:
        return Finding("sweeps", "missing", what, "labels aggregate the keyframe scans only (0.5 s apart, about a "
                       "tenth of the points of 9 sweeps per keyframe): sparser, hole-prone occupancy. The sweeps "
                       "come in the same blob archives as samples/ (v1.0-trainval*_blobs.tgz, v1.0-mini.tgz)")
    return Finding("sweeps", "ok", what)


def _cameras(src, keyframe_tokens: list[str], progress: bool) -> tuple[Finding, float]:
    """The camera finding and the mean bytes of one keyframe's six images (0 when none is there)."""
    missing_records = 0
    missing: list[str] = []
    sizes = 0
    present = 0
    for tok in tqdm(keyframe_tokens, desc="check cameras", unit="keyframe", disable=not progress,
                    dynamic_ncols=True, leave=False):
        data = src.nusc.get("sample", tok)["data"]
        for channel in CAMERA_CHANNELS:
            if channel not in data:
                missing_records += 1
                continue
            rel = src.nusc.get("sample_data", data[channel])["filename"]
            path = src.dataroot / rel
            try:
                sizes += path.stat().st_size
                present += 1
            except OSError:
                missing.append(rel)
    total = len(keyframe_tokens) * len(CAMERA_CHANNELS)
    per_keyframe = sizes / max(1, len(keyframe_tokens)) * (total / max(present, 1)) if present else 0.0
    what = f"{present} of {total} keyframe images present ({len(CAMERA_CHANNELS)} cameras per keyframe)"
    if missing_records == total:
        return Finding("cameras", "missing", "no camera records", "no camera mask, no camera depth; shard writes "
                       "samples without images and the model, which sees through its cameras, cannot train on "
                       "them. Get the samples/ blobs"), 0.0
    if missing or missing_records:
        files, more = _listed(missing)
        extra = f", {missing_records} camera record(s) absent" if missing_records else ""
        return Finding("cameras", _status(len(missing) + missing_records, total), what + extra,
                       "a keyframe with a missing image has no camera mask or depth for that camera, and shard "
                       "skips the sample (missing_image, listed in the manifest). Re-extract the samples/ blobs",
                       files, more), per_keyframe
    return Finding("cameras", "ok", what), per_keyframe


def _map_expansion(src, scenes: list) -> Finding:
    locations = sorted({rec.location for rec in scenes})
    missing = [loc for loc in locations if not src.has_map_expansion(loc)]
    what = f"{len(locations) - len(missing)} of {len(locations)} location(s) have maps/expansion/<location>.json"
    if not missing:
        return Finding("map expansion", "ok", what + f" ({', '.join(locations)})")
    affected = sum(1 for rec in scenes if rec.location in missing)
    return Finding("map expansion", _status(len(missing), len(locations)), what,
                   f"the {affected} scene(s) at {', '.join(missing)} get no vector map labels (map flag off), so no "
                   "map loss and no map AP for them. Get nuScenes-map-expansion-v1.3.zip and extract it into "
                   "<dataroot>/maps/", tuple(str(src.map_expansion_path(loc).relative_to(src.dataroot))
                                           for loc in missing))


def _can_bus(src, scenes: list) -> Finding:
    folder = src.can_bus_dir()
    cost = ("ego velocity and acceleration come from the ego poses instead (finite differences; the planner's ego "
            "state is noisier). Get can_bus.zip and extract it into the dataroot (<dataroot>/can_bus) or beside it")
    if folder is None:
        return Finding("CAN bus", "missing", "no can_bus/ in the dataroot or beside it", cost)
    missing = [rec.name for rec in scenes if not (folder / f"{rec.name}_pose.json").is_file()]
    where = "in the dataroot" if folder.parent == src.dataroot else "beside the dataroot"
    if missing:
        files, more = _listed([f"can_bus/{n}_pose.json" for n in missing])
        return Finding("CAN bus", _status(len(missing), len(scenes)), f"can_bus/ {where}; {len(missing)} of "
                       f"{len(scenes)} scene(s) without a pose file", "for those scenes: " + cost, files, more)
    return Finding("CAN bus", "ok", f"can_bus/ {where}, a pose file for every scene")


# ------------------------------------------------------------------------------------ splits
def _splits(src, scenes: list) -> tuple[tuple[SplitCount, ...], SplitPair, Optional[Finding]]:
    from nuscenes.utils.splits import create_splits_scenes

    held = {rec.name: len(rec) for rec in scenes}
    custom = custom_split_names(src.dataroot, src.version)
    names = list(dict.fromkeys([*(custom or []), *create_splits_scenes()]))
    counts = []
    for name in names:
        wanted = src.split_scene_names(name)
        here = [n for n in wanted if n in held]
        if here:
            counts.append(SplitCount(name, len(here), len(wanted), sum(held[n] for n in here)))
    pair = version_split_pair(src.version, custom)
    present = {c.name for c in counts}
    lacking = [s for s in (pair.train, pair.eval) if s not in present]
    finding = None
    if pair.train not in present:
        finding = Finding("splits", "fatal", f"the training split {pair.train!r} ({pair.why}) has no scene here",
                          "gaussianad-train has nothing to train on by default: name a split with --split")
    elif lacking:
        finding = Finding("splits", "partial", f"the evaluation split {pair.eval!r} ({pair.why}) has no scene here",
                          "gaussianad-eval has no held-out split: evaluating on training scenes measures the fit only")
    return tuple(counts), pair, finding


# --------------------------------------------------------------------------------- estimates
def _estimates(keyframes: int, workers: int, image_bytes: float, tables_mib: float,
               costs: MeasuredCosts) -> tuple[Estimate, ...]:
    wall = costs.build_wall_s(keyframes, workers)
    build = Estimate("build-occ", keyframes, workers, wall, keyframes * costs.keyframe_cpu_s,
                     workers * (costs.worker_peak_mib + tables_mib), keyframes * costs.label_bytes,
                     f"{costs.occupancy_cpu_s} CPU s occupancy + {costs.extras_cpu_s} CPU s other groups per "
                     f"keyframe, {costs.worker_peak_mib:.0f} MiB per worker + {tables_mib:.0f} MiB for the devkit and its "
                     f"tables measured here, {costs.label_bytes / 1e3:.0f} kB of labels per keyframe; docs/benchmarks.md")
    shard_bytes = keyframes * (image_bytes + costs.label_bytes)
    shard_s = shard_bytes / 1e6 / costs.shard_mb_s
    shard = Estimate("shard", keyframes, 1, shard_s, shard_s, costs.shard_peak_mib + tables_mib, shard_bytes,
                     f"this dataroot's {image_bytes / 1e6:.2f} MB of images per keyframe + the labels, written at "
                     f"{costs.shard_mb_s} MB/s per worker; docs/benchmarks.md")
    return build, shard


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# -------------------------------------------------------------------------------------- check
def check_dataroot(dataroot: Path | str, version: str, *, workers: int = 1, progress: bool = True,
                   costs: MeasuredCosts = MEASURED) -> CheckReport:
    """Check a nuScenes-format dataroot for the default path of the toolkit.

    Args:
        dataroot: the folder holding ``<version>/``, ``samples/``, ``sweeps/``, ``maps/``.
        version: the table folder, e.g. ``v1.0-mini``.
        workers: the ``build-occ`` workers the estimate assumes (the command passes all cores).
        progress: progress bars over scenes and keyframes.
        costs: the measured per-keyframe costs the estimates scale.
    Returns:
        The :class:`CheckReport`; it never raises for a bad dataroot: every problem is a finding.
    """
    from datatools.nuscenes_source import NuScenesSource

    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        return CheckReport(dataroot, version, 0, 0, (Finding("tables", "fatal", "the dataroot is not a folder",
                                                             "pass the folder that holds <version>/ and samples/"),))
    early = [f for f in (_tables(dataroot, version),) if f is not None]
    if not early:
        early += [f for f in (_basemaps(dataroot, version),) if f is not None]
    if early:
        return CheckReport(dataroot, version, 0, 0, tuple(early))
    before = _peak_rss_mib()
    t0 = time.perf_counter()
    try:
        src = NuScenesSource(dataroot, version)
    except DataError as exc:
        return CheckReport(dataroot, version, 0, 0, (Finding("devkit", "fatal", f"the devkit cannot load the tables: "
                                                             f"{exc.message}", "fix the file it names",
                                                             (exc.path,) if exc.path else ()),))
    tables_mib = max(0.0, _peak_rss_mib() - before)
    scenes = src.scenes()
    tokens = [t for rec in scenes for t in rec.sample_tokens]
    findings: list[Finding] = [Finding("devkit", "ok", f"tables loaded in {time.perf_counter() - t0:.1f} s and "
                                       f"{tables_mib:.0f} MiB (the devkit's import included)")]
    findings.append(_lidarseg(src, tokens))
    findings.append(_sweeps(src, scenes, progress))
    camera_finding, image_bytes = _cameras(src, tokens, progress)
    findings.append(camera_finding)
    findings.append(Finding("maps", "ok", "every basemap raster map.json names is present"))
    findings.append(_map_expansion(src, scenes))
    findings.append(_can_bus(src, scenes))
    splits, pair, split_finding = _splits(src, scenes)
    if split_finding is not None:
        findings.append(split_finding)
    return CheckReport(dataroot, version, len(scenes), len(tokens), tuple(findings), splits, pair,
                       _estimates(len(tokens), workers, image_bytes, tables_mib, costs))

