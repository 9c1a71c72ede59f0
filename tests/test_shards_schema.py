"""The shard schema table, deterministic npz bytes, the JPEG structure check and the reader's stages on plain lists."""

from __future__ import annotations

import io
import zipfile
from dataclasses import fields

import numpy as np
import pytest

from datatools.errors import DataError
from datatools.grid import DEFAULT_GRID, GridSpec
from datatools.npz import arrays_to_npz, npz_bytes, read_npz_entries
from datatools.records import CAMERA_CHANNELS
from datatools.supervision import SUPERVISION_FLAGS
from shards.jpeg import jpeg_size
from shards.reader import check_shards_complete
from shards.sample import GROUP_TYPES, SampleMeta, SupervisionFlags
from shards.schema import (
    CAMERA_MEMBERS,
    FLAG_REQUIREMENTS,
    MEMBERS,
    META_KEYS,
    check_header,
    member_spec,
    schema_markdown,
)


def test_member_names_have_one_dot_and_flags_follow_the_shared_table():
    for m in MEMBERS:
        assert m.name.count(".") == 1, m.name  # webdataset ends the key at the first dot
        assert m.kind in ("jpeg", "npz", "json")
    assert CAMERA_MEMBERS == tuple(f"{c.lower()}.jpg" for c in CAMERA_CHANNELS)
    assert tuple(f.flag for f in FLAG_REQUIREMENTS) == SUPERVISION_FLAGS
    assert tuple(f.name for f in fields(SupervisionFlags)) == SUPERVISION_FLAGS
    for f in FLAG_REQUIREMENTS:
        for member, array in f.needs:
            assert member_spec(member).array(array) is not None, (f.flag, member, array)


def test_group_dataclasses_have_exactly_the_schema_arrays():
    for name, cls in GROUP_TYPES.items():
        assert tuple(f.name for f in fields(cls)) == tuple(a.name for a in member_spec(name).arrays), name


def test_markdown_documents_every_member_array_and_meta_key():
    text = schema_markdown()
    for m in MEMBERS:
        assert f"**`{m.name}`**" in text
        for a in m.arrays:
            assert f"`{m.stem}`/`{a.name}`" in text
    for k in META_KEYS:
        assert f"| `{k.name}` |" in text


def test_check_header_binds_symbols_and_grid():
    occ = member_spec("occ.npz").array("semantics")
    assert check_header(occ, np.dtype(np.uint8), (200, 200, 16), {}, DEFAULT_GRID) is None
    assert "axis 2 should be 16" in check_header(occ, np.dtype(np.uint8), (200, 200, 8), {}, DEFAULT_GRID)
    assert "dtype" in check_header(occ, np.dtype(np.int64), (200, 200, 16), {}, DEFAULT_GRID)
    small = GridSpec((-4.0, -4.0, -1.0), (4.0, 4.0, 1.0), (0.5, 0.5, 0.5))
    assert check_header(occ, np.dtype(np.uint8), (16, 16, 4), {}, small) is None
    agents = member_spec("agents.npz")
    dims: dict[str, int] = {}
    assert check_header(agents.array("boxes"), np.dtype(np.float32), (5, 7), dims, None) is None
    assert dims == {"N": 5}
    assert "axis 0 should be 5" in check_header(agents.array("det_label"), np.dtype(np.int64), (4,), dims, None)
    assert check_header(agents.array("instance"), np.dtype("<U32"), (5,), dims, None) is None
    assert "unicode" in check_header(agents.array("instance"), np.dtype(np.int64), (5,), dims, None)


def test_npz_bytes_are_deterministic_and_load_without_pickle():
    arrays = [("a", np.arange(12, dtype=np.float32).reshape(3, 4)), ("s", np.array(["ab", "cde"])),
              ("scalar", np.array(3, np.int64)), ("f", np.asfortranarray(np.ones((2, 3))))]
    one, two = arrays_to_npz(arrays), arrays_to_npz(arrays, compress=False)
    assert one == two
    with np.load(io.BytesIO(one), allow_pickle=False) as z:
        assert z.files == ["a", "s", "scalar", "f"]
        for name, value in arrays:
            assert z[name].dtype == value.dtype and z[name].shape == value.shape
            np.testing.assert_array_equal(z[name], value)
    assert zipfile.ZipFile(io.BytesIO(arrays_to_npz(arrays, compress=True))).testzip() is None
    with pytest.raises(ValueError, match="pickle"):
        arrays_to_npz([("o", np.array([object()], dtype=object))])


def test_repacking_savez_output_keeps_arrays_and_drops_the_timestamps(tmp_path):
    values = {"x": np.random.default_rng(0).integers(0, 9, (50, 40)).astype(np.uint8), "y": np.zeros(3)}
    np.savez_compressed(tmp_path / "a.npz", **values)
    entries = read_npz_entries((tmp_path / "a.npz").read_bytes())
    assert [(e.name, e.dtype, e.shape) for e in entries] == [("x", np.uint8, (50, 40)), ("y", np.float64, (3,))]
    assert all(e.method == zipfile.ZIP_DEFLATED for e in entries)
    packed = npz_bytes(entries)
    with np.load(io.BytesIO(packed), allow_pickle=False) as z:
        for k, v in values.items():
            np.testing.assert_array_equal(z[k], v)
    for info in zipfile.ZipFile(io.BytesIO(packed)).infolist():
        assert info.date_time == (1980, 1, 1, 0, 0, 0)
    assert npz_bytes(entries) == packed
    with pytest.raises(ValueError, match="not a valid npz"):
        read_npz_entries(b"PK\x03\x04 but not really")


def test_jpeg_size_reads_real_frames_and_rejects_damage(realdata_dir):
    files = sorted((realdata_dir / "nuscenes-keyframe" / "samples").glob("CAM_*/*.jpg"))
    assert len(files) == 6
    data = files[0].read_bytes()
    assert jpeg_size(data) == (1600, 900)
    assert jpeg_size(data + b"\x00\x00") == (1600, 900)
    with pytest.raises(ValueError, match="truncated"):
        jpeg_size(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a JPEG"):
        jpeg_size(b"\x89PNG\r\n\x1a\n" + data)
    with pytest.raises(ValueError):
        jpeg_size(data[:2] + b"\xff\xe0\xff\xff" + data[-2:])


def _meta(url: str, position: int, last: bool, token: str = "t") -> object:
    class _S:  # check_shards_complete only reads .meta
        meta = SampleMeta(token, "s", "st", "loc", position, 9, 0, "", "", (), position, last, url, 1)
    return _S()


def test_check_shards_complete_on_plain_lists():
    ok = [_meta("a", 0, False), _meta("a", 1, True), _meta("b", 0, True), _meta("b", 0, True)]
    assert len(list(check_shards_complete(ok))) == 4  # a shard read twice in a row (resampling) is fine
    with pytest.raises(DataError, match="before its last sample"):
        list(check_shards_complete([_meta("a", 0, False), _meta("b", 0, True)]))
    with pytest.raises(DataError, match="before its last sample"):
        list(check_shards_complete([_meta("a", 0, False)]))
    with pytest.raises(DataError, match="expected 1"):
        list(check_shards_complete([_meta("a", 0, False), _meta("a", 2, True, token="gap")]))
