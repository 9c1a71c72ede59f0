"""Writing one shard: samples encoded member by member into a deterministic tar, made visible by a rename.

Every byte of a shard is a function of the plan: members in schema order, each tar header with
fixed mode, owner and mtime (the keyframe's timestamp in seconds), camera JPEGs and label arrays
copied unchanged (labels are re-packed without recompression, see :mod:`datatools.npz`), JSON with
sorted keys. The shard is written to ``S/.<name>.tmp`` while its SHA-256 is computed on the fly,
flushed, and renamed to ``S/<name>``: a reader never sees half a shard.
"""

from __future__ import annotations

import hashlib
import os
import queue
import tarfile
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Callable, Optional

import numpy as np

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.npz import arrays_to_npz, npz_bytes, read_npz_entries
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from shards.jpeg import jpeg_size
from shards.manifest import Problem, SampleEntry, ShardEntry
from shards.plan import SampleInput, ShardPlan
from shards.schema import (
    FLAG_REQUIREMENTS,
    SCHEMA_VERSION,
    camera_member,
    canonical_json,
    check_header,
    member_spec,
)

__all__ = ["ShardResult", "LoadedSample", "load_sample", "sample_members", "write_shard"]

_BLOCK = 512
_RECORD = 20 * _BLOCK  # tar's record size: archives are padded to a whole record, as tar(1) does


@dataclass(frozen=True)
class ShardResult:
    """What writing one shard produced: its manifest entry, the plan fingerprint, and the problems met."""

    entry: ShardEntry
    fingerprint: str
    problems: tuple[Problem, ...]


@dataclass(frozen=True)
class LoadedSample:
    """A sample's members except ``meta.json``, read and checked, in member order.

    Attributes:
        sample: its plan.
        members: ``(member name, bytes)``.
        cameras: channels packed.
        flags: final supervision flags (recorded flags, cleared where the data they need is absent).
        problems: label groups dropped or flags cleared (the sample is still packed).
    """

    sample: SampleInput
    members: tuple[tuple[str, bytes], ...]
    cameras: tuple[str, ...]
    flags: tuple[bool, ...]
    problems: tuple[DataError, ...]


def load_sample(sample: SampleInput, grid: GridSpec) -> LoadedSample:
    """Read a sample's images and label files and build its calibration member.

    Images must be well-formed JPEGs of the size the tables give. A label file that is unreadable
    or disagrees with the schema is left out (with its flags cleared) and reported; arrays the
    schema does not document are dropped and reported.

    Raises:
        DataError: a missing or corrupt image (the sample must then be skipped).
    """
    members: list[tuple[str, bytes]] = [("calib.npz", _calib_npz(sample))]
    for cam in sample.cameras:
        try:
            data = cam.path.read_bytes()
        except OSError as exc:
            raise DataError(f"{cam.channel} image cannot be read: {exc.strerror}", cam.path, sample.token,
                            kind="missing_image") from None
        try:
            size = jpeg_size(data)
        except ValueError as exc:
            raise DataError(f"{cam.channel} image is corrupt: {exc}", cam.path, sample.token,
                            kind="corrupt_image") from None
        if size != (cam.width, cam.height):
            raise DataError(f"{cam.channel} image is {size[0]}x{size[1]}, the tables say {cam.width}x{cam.height}",
                            cam.path, sample.token, kind="corrupt_image")
        members.append((camera_member(cam.channel), data))
    problems: list[DataError] = []
    present: dict[str, set[str]] = {}
    for lab in sample.labels:
        packed = _repack_label(lab.member, lab.path, sample.token, grid, problems)
        if packed is not None:
            members.append((lab.member, packed[0]))
            present[lab.member] = packed[1]
    flags = []
    for spec, recorded in zip(FLAG_REQUIREMENTS, sample.recorded_flags):
        missing = [f"{m}/{a}" for m, a in spec.needs if a not in present.get(m, ())]
        if recorded and missing:
            problems.append(DataError(f"label manifest sets {spec.flag} but {', '.join(missing)} is absent; "
                                      "flag cleared", None, sample.token, kind="flag_without_data"))
        flags.append(bool(recorded and not missing))
    return LoadedSample(sample, tuple(members), tuple(c.channel for c in sample.cameras), tuple(flags),
                        tuple(problems))


def sample_members(loaded: LoadedSample, position: int, last: bool) -> list[tuple[str, bytes]]:
    """All members of a sample, ``meta.json`` first, for its place in the shard."""
    s = loaded.sample
    meta = {
        "schema_version": SCHEMA_VERSION, "sample_token": s.token, "scene": s.scene, "scene_token": s.scene_token,
        "location": s.location, "sample_index": s.sample_index, "scene_num_samples": s.scene_num_samples,
        "timestamp": s.timestamp, "prev": s.prev, "next": s.next, "cameras": list(loaded.cameras),
        "supervision": dict(zip(SUPERVISION_FLAGS, loaded.flags)), "shard_position": position, "shard_last": last,
        "members": {name: {"bytes": len(data), "crc32": f"{zlib.crc32(data):08x}"} for name, data in loaded.members},
    }
    meta["meta_crc32"] = f"{zlib.crc32(canonical_json(meta)):08x}"
    return [("meta.json", canonical_json(meta)), *loaded.members]


def write_shard(plan: ShardPlan, out_dir: Path, grid: GridSpec, strict: bool = False, fsync: bool = True,
                on_sample: Optional[Callable[[], None]] = None) -> ShardResult:
    """Write one planned shard to ``out_dir / plan.name`` atomically.

    Args:
        plan: the shard's samples.
        out_dir: the shard folder.
        grid: the label grid (checks label shapes).
        strict: raise on the first problem instead of skipping / noting it.
        fsync: flush the file to disk before the rename.
        on_sample: called after each planned sample (progress bars).
    Returns:
        The shard's manifest entry and the problems met.
    Raises:
        DataError: with ``strict``, the first bad input.
    """
    out_dir = Path(out_dir)
    tmp = out_dir / f".{plan.name}.tmp"
    problems: list[Problem] = []
    entries: list[SampleEntry] = []
    try:
        with open(tmp, "wb") as f:
            tar = _TarStream(f)
            try:
                _write_samples(plan, tar, grid, strict, problems, entries, on_sample)
                tar.close()
            finally:
                tar.stop()
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, out_dir / plan.name)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    entry = ShardEntry(plan.name, tar.sha256.hexdigest(), tar.position, plan.scenes, tuple(entries))
    return ShardResult(entry, plan.fingerprint, tuple(problems))


def _write_samples(plan: ShardPlan, tar: _TarStream, grid: GridSpec, strict: bool, problems: list[Problem],
                   entries: list[SampleEntry], on_sample: Optional[Callable[[], None]]) -> None:
    pending: Optional[LoadedSample] = None
    # One sample of look-ahead: a sample's meta says whether it is the shard's last, which is
    # only known once the next planned sample has loaded (or failed to).
    for sample in plan.samples:
        try:
            loaded = load_sample(sample, grid)
        except DataError as exc:
            if strict:
                raise
            problems.append(Problem.from_error(exc, "skipped", plan.name))
            loaded = None
        if loaded is not None:
            if strict and loaded.problems:
                raise loaded.problems[0]
            problems.extend(Problem.from_error(p, "noted", plan.name) for p in loaded.problems)
            if pending is not None:
                entries.append(_write_sample(tar, pending, len(entries), False))
            pending = loaded
        if on_sample is not None:
            on_sample()
    if pending is not None:
        entries.append(_write_sample(tar, pending, len(entries), True))


def _write_sample(tar: _TarStream, loaded: LoadedSample, position: int, last: bool) -> SampleEntry:
    s = loaded.sample
    start = tar.position
    mtime = s.timestamp // 1_000_000
    for name, data in sample_members(loaded, position, last):
        tar.add(f"{s.token}.{name}", data, mtime)
    return SampleEntry(s.token, s.scene, s.sample_index, s.timestamp, position, start, tar.position - start,
                       loaded.cameras, loaded.flags)


class _TarStream:
    """A write-only tar with fixed headers that hashes what it writes (ustar, one write per member).

    Hashing runs on a helper thread, in write order: it releases the GIL, so SHA-256 (about 1 ms
    per MB, the writer's largest cost) overlaps with reading, checking and writing the members.
    """

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.sha256 = hashlib.sha256()
        self.position = 0
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._error: Optional[BaseException] = None
        self._thread: Optional[threading.Thread] = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while (chunk := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self.sha256.update(chunk)
                except BaseException as exc:  # handed to the writing thread at its next write or close
                    self._error = exc

    def _write(self, data: bytes) -> None:
        if self._error is not None:
            raise self._error
        self.f.write(data)
        self._queue.put(data)
        self.position += len(data)

    def add(self, name: str, data: bytes, mtime: int) -> None:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = mtime
        info.mode = 0o444
        info.uid = info.gid = 0
        info.uname = info.gname = ""
        self._write(info.tobuf(tarfile.USTAR_FORMAT, "ascii", "strict"))
        self._write(data)
        pad = -len(data) % _BLOCK
        if pad:
            self._write(bytes(pad))

    def close(self) -> None:
        """Write the end-of-archive blocks and wait for every byte to be hashed."""
        end = self.position + 2 * _BLOCK
        self._write(bytes(2 * _BLOCK + (-end % _RECORD)))
        self.stop()
        if self._error is not None:
            raise self._error

    def stop(self) -> None:
        """End the helper thread (idempotent; also on the error path)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None


def _calib_npz(s: SampleInput) -> bytes:
    c = len(CAMERA_CHANNELS)
    intrinsics = np.zeros((c, 3, 3))
    image_size = np.zeros((c, 2), np.int64)
    present = np.zeros(c, np.uint8)
    ego_from_cam = np.tile(np.eye(4), (c, 1, 1))
    sensor = ego_from_cam.copy()
    cam_pose = ego_from_cam.copy()
    stamps = np.zeros(c, np.int64)
    for cam in s.cameras:
        i = CAMERA_CHANNELS.index(cam.channel)
        intrinsics[i], image_size[i], present[i] = cam.intrinsic, (cam.width, cam.height), 1
        ego_from_cam[i], sensor[i], cam_pose[i], stamps[i] = (cam.ego_from_cam, cam.sensor_ego_from_cam,
                                                              cam.cam_global_from_ego, cam.timestamp)
    spec = member_spec("calib.npz")
    values = {"intrinsics": intrinsics, "image_size": image_size, "camera_present": present,
              "ego_from_cam": ego_from_cam, "sensor_ego_from_cam": sensor, "cam_global_from_ego": cam_pose,
              "cam_timestamp": stamps, "ego_from_lidar": s.ego_from_lidar, "global_from_ego": s.global_from_ego,
              "prev_ego_from_ego": s.prev_ego_from_ego}
    return arrays_to_npz([(a.name, np.asarray(values[a.name], a.dtype)) for a in spec.arrays])


def _repack_label(member: str, path: Path, token: str, grid: GridSpec,
                  problems: list[DataError]) -> Optional[tuple[bytes, set[str]]]:
    """The label file re-packed in schema order with fixed dates, and the arrays it holds; None if unusable."""
    spec = member_spec(member)
    try:
        entries = read_npz_entries(path.read_bytes())
    except (OSError, ValueError) as exc:
        problems.append(DataError(f"label file unreadable, {member} left out: {exc}", path, token,
                                  kind="bad_label_file"))
        return None
    by_name = {e.name: e for e in entries}
    extra = sorted(set(by_name) - {a.name for a in spec.arrays})
    if extra:
        problems.append(DataError(f"arrays not in the schema dropped from {member}: {', '.join(extra)}", path, token,
                                  kind="undocumented_array"))
    dims: dict[str, int] = {}
    kept = []
    for a in spec.arrays:
        e = by_name.get(a.name)
        if e is None:
            if a.required:
                problems.append(DataError(f"label file lacks required array {a.name!r}, {member} left out", path,
                                          token, kind="bad_label_file"))
                return None
            continue
        error = check_header(a, e.dtype, e.shape, dims, grid)
        if error is not None:
            problems.append(DataError(f"label file disagrees with the schema ({error}), {member} left out", path,
                                      token, kind="bad_label_file"))
            return None
        kept.append(e)
    return npz_bytes(kept), {e.name for e in kept}
