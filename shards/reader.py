"""Reading shards: small webdataset stages that turn raw tar samples into typed :class:`ShardSample`.

Each stage is a plain function over an iterable, so it works on a list in a test and slots into
any ``webdataset`` pipeline (``wds.DataPipeline(..., decode_samples, check_shards_complete, ...)``
or ``WebDataset(...).compose(...)``)::

    raw dicts (webdataset: __key__, __url__, member -> bytes)
      -> decode_samples         typed sample; checks schema version, members, CRCs, shapes
      -> check_shards_complete  a shard that ends early (truncated) is an error
      -> decode_images_stage    OpenCV JPEG decode, optionally DCT-reduced (1/2, 1/4, 1/8)

:func:`open_shards` chains them for tools, tests and benchmarks; a trainer builds its own pipeline
(resampling, node / worker splitting, shuffling) around the same stages. Every error is a
:class:`~datatools.errors.DataError` naming the shard (``__url__``) and the sample.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from datatools.errors import DataError
from datatools.grid import GridSpec
from datatools.npz import npz_arrays
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from shards.manifest import MANIFEST_JSON, ShardManifest
from shards.remote import join, manifest_location, parent, redact
from shards.sample import GROUP_TYPES, Calibration, SampleMeta, ShardSample, SupervisionFlags
from shards.schema import (
    CAMERA_MEMBERS,
    FLAG_REQUIREMENTS,
    MEMBERS,
    SUPPORTED_SCHEMA_VERSIONS,
    canonical_json,
    check_array,
    flags_of_version,
    member_spec,
)
from shards.streaming import tar_samples

__all__ = ["decode_sample", "decode_samples", "check_shards_complete", "decode_images", "decode_images_stage",
           "shard_urls", "open_shards", "REDUCE_FLAGS"]

_REDUCE = {1: "IMREAD_COLOR", 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}
REDUCE_FLAGS = tuple(_REDUCE)
"""Accepted ``reduce`` factors: libjpeg decodes straight to 1/2, 1/4, 1/8 of the size (DCT scaling)."""

_KNOWN = {m.name for m in MEMBERS}


def decode_sample(raw: dict, grid: Optional[GridSpec] = None, check_crc: bool = True) -> ShardSample:
    """Turn one raw webdataset sample into a :class:`ShardSample`.

    Args:
        raw: ``{"__key__": token, "__url__": shard, "<member>": bytes, ...}`` as webdataset's tar
            stages yield it (before any ``.decode()``).
        grid: the manifest's grid, to check occupancy shapes; None accepts any grid shape.
        check_crc: compare every member with the CRC-32 recorded in ``meta.json`` (about 0.5 ms
            per MB of the compressed members); this catches a flipped byte anywhere, JPEGs included.
            Arrays are inflated without zip's own CRC over the inflated data, which this makes
            redundant; with ``check_crc=False`` nothing is checksummed.
    Returns:
        The typed sample (images not decoded: see :func:`decode_images`); its arrays are read-only.
    Raises:
        DataError: unknown schema version (``unknown_schema``), a missing, extra or damaged member,
            or an array that disagrees with the schema (``corrupt_shard``); it names shard and key.
    """
    url = str(raw.get("__url__", ""))
    fail = _Fail(url, str(raw.get("__key__", "?")))
    meta = _read_meta(raw.get("meta.json"), fail, check_crc)
    info, flags, listed = _sample_meta(meta, url, fail)
    present = _check_members(raw, listed, info.schema_version, fail, check_crc)
    groups = {name: _build_group(name, _load_npz(bytes(raw[name]), name, fail), grid, {}, fail)
              for name in GROUP_TYPES if name in present}
    if "calib.npz" not in groups:
        raise fail("member calib.npz is missing")
    _check_flags(flags, groups, fail)
    calib = groups.pop("calib.npz")
    jpeg = _camera_jpegs(raw, present, info, calib, fail)
    return ShardSample.from_groups(info, SupervisionFlags.from_tuple(flags), calib, jpeg, groups.values())


@dataclass(frozen=True)
class _Fail:
    """Makes the DataError of a bad sample, naming its shard and key."""

    url: str
    key: str

    def __call__(self, message: str, kind: str = "corrupt_shard") -> DataError:
        return DataError(message, self.url or None, self.key, kind=kind)


def _read_meta(data: object, fail: _Fail, check_crc: bool) -> dict:
    """``meta.json`` as a dict, of a schema version this code reads, matching its own CRC-32."""
    if data is None:
        raise fail("sample has no meta.json member")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise fail("decode_sample needs the raw bytes of each member: do not .decode() the dataset before it")
    try:
        meta = json.loads(bytes(data))
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (ValueError, UnicodeDecodeError) as exc:
        raise fail(f"meta.json is not valid JSON: {exc}") from None
    version = meta.get("schema_version")
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        raise fail(f"schema version {version!r} is not one this code reads "
                   f"({', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))})", kind="unknown_schema")
    if check_crc:
        body = {k: v for k, v in meta.items() if k != "meta_crc32"}
        if f"{zlib.crc32(canonical_json(body)):08x}" != meta.get("meta_crc32"):
            raise fail("meta.json does not match its CRC-32 (damaged)")
    return meta


def _sample_meta(meta: dict, url: str, fail: _Fail) -> tuple[SampleMeta, tuple[bool, ...], dict]:
    """The sample's identifiers, its supervision flags (``SUPERVISION_FLAGS`` order) and the
    members ``meta.json`` lists (name -> ``{"bytes", "crc32"}``)."""
    try:
        listed: dict = meta["members"]
        recorded = flags_of_version(int(meta["schema_version"]))  # a version-1 sample lacks the newer flags
        flags = tuple(bool(meta["supervision"][f]) if f in recorded else False for f in SUPERVISION_FLAGS)
        info = SampleMeta(str(meta["sample_token"]), str(meta["scene"]), str(meta["scene_token"]),
                          str(meta["location"]), int(meta["sample_index"]), int(meta["scene_num_samples"]),
                          int(meta["timestamp"]), str(meta["prev"]), str(meta["next"]), tuple(meta["cameras"]),
                          int(meta["shard_position"]), bool(meta["shard_last"]), url, int(meta["schema_version"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise fail(f"meta.json lacks or mangles a key: {type(exc).__name__} {exc}") from None
    if info.token != fail.key:
        raise fail(f"meta.json names sample {info.token!r}, the tar key is {fail.key!r}")
    return info, flags, listed


def _check_members(raw: dict, listed: dict, version: int, fail: _Fail, check_crc: bool) -> set[str]:
    """The sample's member names, once each is known to be listed, of the listed size and CRC-32."""
    present = {k for k in raw if not k.startswith("__") and k != "meta.json"}
    for name in sorted(set(listed) - present):
        raise fail(f"member {name} is missing (listed in meta.json)")
    for name in sorted(present - set(listed)):
        raise fail(f"member {name} is not listed in meta.json" if name in _KNOWN else
                   f"member {name} is not part of schema {version}")
    for name in sorted(present):
        spec = member_spec(name)
        if spec is not None and spec.since > version:
            raise fail(f"member {name} is not part of schema {version} (it came with schema {spec.since})")
    for name in sorted(present):
        blob = bytes(raw[name])
        want = listed[name]
        if len(blob) != want.get("bytes"):
            raise fail(f"member {name} has {len(blob)} bytes, meta.json says {want.get('bytes')}")
        if check_crc and f"{zlib.crc32(blob):08x}" != want.get("crc32"):
            raise fail(f"member {name} does not match its CRC-32 (damaged)")
    return present


def _check_flags(flags: tuple[bool, ...], groups: dict, fail: _Fail) -> None:
    """Every set supervision flag has the arrays it needs (``shards.schema.FLAG_REQUIREMENTS``)."""
    for spec, flag in zip(FLAG_REQUIREMENTS, flags):
        for member, array in spec.needs:
            if flag and (member not in groups or getattr(groups[member], array) is None):
                raise fail(f"flag {spec.flag} is set but {member}/{array} is absent")


def _camera_jpegs(raw: dict, present: set[str], info: SampleMeta, calib: Calibration,
                  fail: _Fail) -> tuple[Optional[bytes], ...]:
    """The JPEG bytes per camera (``CAMERA_CHANNELS`` order, None when absent), once the cameras
    present agree with ``meta.json`` and ``calib.camera_present``."""
    jpeg = tuple(bytes(raw[m]) if m in present else None for m in CAMERA_MEMBERS)
    have = tuple(c for c, j in zip(CAMERA_CHANNELS, jpeg) if j is not None)
    if have != info.cameras or tuple(c for c, p in zip(CAMERA_CHANNELS, calib.camera_present) if p) != have:
        raise fail(f"cameras {list(have)} disagree with meta.json {list(info.cameras)} or calib.camera_present")
    return jpeg


def _load_npz(data: bytes, name: str, fail: _Fail) -> dict[str, np.ndarray]:
    try:
        return npz_arrays(data)
    except ValueError as exc:
        raise fail(f"member {name} cannot be read: {exc}") from None


def _build_group(name: str, arrays: dict[str, np.ndarray], grid: Optional[GridSpec], dims: dict[str, int],
                 fail: _Fail) -> object:
    """The member's group dataclass (``GROUP_TYPES``), once its arrays agree with the schema."""
    spec = member_spec(name)
    extra = sorted(set(arrays) - {a.name for a in spec.arrays})
    if extra:
        raise fail(f"member {name} holds arrays not in the schema: {', '.join(extra)}")
    values = {}
    for a in spec.arrays:
        arr = arrays.get(a.name)
        if arr is None:
            if a.required:
                raise fail(f"member {name} lacks array {a.name}")
            values[a.name] = None
            continue
        error = check_array(a, arr, dims, grid)
        if error is not None:
            raise fail(f"member {name}: {error}")
        values[a.name] = arr
    return GROUP_TYPES[name](**values)


def decode_samples(raws: Iterable[dict], grid: Optional[GridSpec] = None,
                   check_crc: bool = True) -> Iterator[ShardSample]:
    """Stage: :func:`decode_sample` over a stream of raw samples."""
    for raw in raws:
        yield decode_sample(raw, grid, check_crc)


def check_shards_complete(samples: Iterable[ShardSample]) -> Iterator[ShardSample]:
    """Stage: pass samples through, raising when a shard's samples stop before its last one.

    Must see each shard's samples in order (place it before any sample shuffle). A shard read
    twice in a row (resampling) is fine: position 0 after a last sample starts it again.

    Raises:
        DataError: a shard ended (or the stream moved on) without its ``shard_last`` sample, or a
            position was skipped (``corrupt_shard``).
    """
    url: Optional[str] = None
    expected = 0
    finished = True
    last_key = ""
    for s in samples:
        m = s.meta
        if m.url != url or (finished and m.shard_position == 0):
            if not finished:
                raise DataError(f"shard ended after sample position {expected - 1}, before its last sample "
                                "(truncated?)", url, last_key, kind="corrupt_shard")
            url, expected, finished = m.url, 0, False
        if m.shard_position != expected:
            raise DataError(f"sample at shard position {m.shard_position}, expected {expected} (samples missing)",
                            m.url or None, m.token, kind="corrupt_shard")
        expected += 1
        finished = m.shard_last
        last_key = m.token
        yield s
    if not finished:
        raise DataError(f"shard ended after sample position {expected - 1}, before its last sample (truncated?)",
                        url, last_key, kind="corrupt_shard")


def decode_images(sample: ShardSample, reduce: int = 1) -> ShardSample:
    """Decode the six JPEGs with OpenCV into ``images`` ``(C, H, W, 3)`` uint8 RGB.

    Args:
        sample: a decoded sample.
        reduce: 1 for full size, or 2 / 4 / 8 to let libjpeg decode straight to that fraction
            (DCT scaling, ``cv2.IMREAD_REDUCED_COLOR_<n>``: about 3x faster at 2).
    Returns:
        The sample with ``images`` set and ``calib.intrinsics`` / ``calib.image_size`` rescaled to
        the decoded pixels (absent cameras: zero images, intrinsics left zero).
    Raises:
        DataError: an undecodable JPEG, or cameras of different sizes.
    """
    import cv2

    if reduce not in _REDUCE:
        raise ValueError(f"reduce must be one of {REDUCE_FLAGS}, got {reduce}")
    flag = getattr(cv2, _REDUCE[reduce])
    calib = sample.calib
    c = len(CAMERA_CHANNELS)
    images: Optional[np.ndarray] = None
    intrinsics = calib.intrinsics.copy()
    size = calib.image_size.copy()
    for i, (channel, data) in enumerate(zip(CAMERA_CHANNELS, sample.jpeg)):
        if data is None:
            continue
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if bgr is None:
            raise DataError(f"{channel} JPEG cannot be decoded", sample.meta.url or None, sample.meta.token,
                            kind="corrupt_image")
        h, w = bgr.shape[:2]
        if images is None:
            # Absent cameras stay zero; present ones are converted straight into their slot (no copy).
            images = np.zeros((c, h, w, 3), np.uint8) if len(sample.meta.cameras) < c else np.empty((c, h, w, 3),
                                                                                                     np.uint8)
        elif images.shape[1:3] != (h, w):
            raise DataError(f"cameras decode to different sizes ({images.shape[2]}x{images.shape[1]} and "
                            f"{w}x{h})", sample.meta.url or None, sample.meta.token, kind="corrupt_image")
        cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=images[i])
        # Scale by the sizes actually produced (libjpeg rounds odd sizes up).
        intrinsics[i, 0] *= w / calib.image_size[i, 0]
        intrinsics[i, 1] *= h / calib.image_size[i, 1]
        size[i] = (w, h)
    if images is None:
        return replace(sample, images=np.zeros((c, 0, 0, 3), np.uint8))
    return replace(sample, images=images, calib=replace(calib, intrinsics=intrinsics, image_size=size))


def decode_images_stage(samples: Iterable[ShardSample], reduce: int = 1) -> Iterator[ShardSample]:
    """Stage: :func:`decode_images` over a stream."""
    for s in samples:
        yield decode_images(s, reduce)


def shard_urls(source: Union[str, Path, Sequence[Union[str, Path]]], split: Optional[str] = None) -> list[str]:
    """Shard URLs from a manifest (file or folder, on disk or at a URL) or from URLs given directly.

    Args:
        source: a shard folder or a ``manifest.json`` (a path, or a URL: see
            :func:`shards.remote.manifest_location`), one URL / path of a ``.tar``, or a list of them.
            A manifest's shards are resolved relative to its folder.
        split: with a manifest, only this split's shards (default: every split).
    Raises:
        DataError: a manifest that is missing, unreachable or malformed, or of an unknown schema version.
    """
    return _urls_and_manifest(source, split)[0]


def _urls_and_manifest(source: Union[str, Path, Sequence[Union[str, Path]]], split: Optional[str]
                       ) -> tuple[list[str], Optional[ShardManifest]]:
    """:func:`shard_urls` and the manifest they came from (None for URLs given directly), read once."""
    if isinstance(source, (list, tuple)):
        return [str(s) for s in source], None
    text = str(source)
    if _is_shard(text):
        return [text], None
    location = manifest_location(text, MANIFEST_JSON)
    manifest = _manifest(location)
    splits = [manifest.split(split)] if split is not None else list(manifest.splits)
    return [join(parent(location), sh.name) for s in splits for sh in s.shards], manifest


def _is_shard(text: str) -> bool:
    """A single shard given directly (not a manifest or its folder)."""
    return text.endswith(".tar") or text.startswith("pipe:")


def _manifest(source: Union[str, Path]) -> ShardManifest:
    manifest = ShardManifest.load(source)
    if manifest.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        raise DataError(f"shards have schema version {manifest.schema_version}, this code reads "
                        f"{', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))}", redact(source), kind="unknown_schema")
    return manifest


def open_shards(source: Union[str, Path, Sequence[Union[str, Path]]], split: Optional[str] = None,
                reduce: Optional[int] = None, check_crc: bool = True):
    """A simple in-order pipeline over shards: raw tar samples -> :class:`ShardSample`.

    For tools, tests, evaluation and benchmarks (no shuffling, resampling or node splitting: the
    trainer builds those around the same stages). Remote shards are streamed, retried and read
    ahead by :func:`shards.streaming.tar_samples`.

    Args:
        source: see :func:`shard_urls`; with a manifest its grid checks occupancy shapes.
        split: with a manifest, read only this split.
        reduce: None leaves images as JPEG bytes; 1, 2, 4 or 8 decodes them (see :func:`decode_images`).
        check_crc: see :func:`decode_sample`.
    Returns:
        An iterable ``webdataset.DataPipeline`` of :class:`ShardSample`.
    """
    import webdataset as wds

    urls, manifest = _urls_and_manifest(source, split)
    grid = manifest.grid if manifest is not None else None
    stages = [wds.SimpleShardList(urls), tar_samples,
              lambda it: decode_samples(it, grid, check_crc), check_shards_complete]
    if reduce is not None:
        stages.append(lambda it: decode_images_stage(it, reduce))
    return wds.DataPipeline(*stages)
