"""Hostile input for every decoder and file reader (issue #7, "Bad input").

Every registered wire message type (iterated from ``message_types()``, so a new type is
covered once its module is imported) and every file reader (``.bt``/``.ot``, PCD/PLY, depth
PNG, intrinsics and TUM lists, regions YAML/JSON, MCAP recordings) gets malformed input:
random bytes, truncations, bit flips, wrong schema names and versions, wrong field types,
NaN/Inf, absurd sizes and counts, deep nesting, huge strings. Each must give only the
reader's documented error (a ``ValueError`` subclass) with a message naming what was wrong,
within bounded memory, and leave the state it would have changed (a map replica, an occupancy
map, a regions model) as it was.
"""

from __future__ import annotations

import functools
import json
import math
import re
import struct
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zstandard
from hostile import (
    FUZZ,
    FUZZ_FILES,
    FUZZ_PER_TYPE,
    IMPORT_FAILURES,
    array_fields,
    check_error,
    deep_array,
    deep_map,
    every_cut,
    example,
    float_paths,
    mcap_records,
    mutations,
    pack_fields,
    pcd_bytes,
    peak_bytes,
    ply_bytes,
    png_bytes,
    project_schemas,
    raw_fields,
    set_path,
    small_tree_files,
    write_file,
    zero_rows_deflated,
)
from hypothesis import given
from hypothesis import strategies as st

from octodiff.common import cloud_io, codec
from octodiff.common.cloud_io import (
    MAX_IMAGE_PIXELS,
    CloudFormatError,
    read_cloud,
    read_depth_png,
    read_intrinsics_matrix,
    read_intrinsics_xml,
    read_tum_list,
    read_tum_trajectory,
)
from octodiff.common.codec import (
    MAX_DEPTH,
    MAX_STR_LEN,
    DecodeError,
    Message,
    decode,
    encode,
    message_types,
    peek_schema,
)
from octodiff.common.leaves import LeafSet
from octodiff.common.map_delta import MapReplica, block_ids, make_delta
from octodiff.common.map_messages import MapDelta
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import OctomapFormatError, read_octomap, write_ot
from octodiff.common.regions import MAX_REGIONS_FILE_BYTES, RegionModel, RegionsFileError
from octodiff.sim_feeds.recording import RecordingFormatError, RecordingReader, RecordingWriter

WATCHDOG_SECONDS = 240  # see conftest._watchdog: a hang ends the run with every stack

SCHEMAS = project_schemas()
DATA = Path(__file__).parent / "data"
MB = 1 << 20


def _decode_or_reject(data: bytes, expected: type[Message] | None = None) -> Message | None:
    """Either a DecodeError with a clean message, or a valid message: its own encoding
    decodes again, to the same type (equal up to re-normalised quaternions)."""
    try:
        msg = decode(data, expected)
    except DecodeError as e:
        check_error(e)
        return None
    assert type(decode(encode(msg))) is type(msg)
    return msg


def _array_cases() -> list[tuple[str, str]]:
    return [(s, f) for s in SCHEMAS for f in array_fields(raw_fields(example(s)))]


def _float_array_cases() -> list[tuple[str, str]]:
    out = []
    for s, f in _array_cases():
        if np.dtype(raw_fields(example(s))[f]["dtype"]).kind == "f":
            out.append((s, f))
    return out


# ============================================================================================
# 1. Wire messages, every registered type
# ============================================================================================


def test_every_message_module_imports() -> None:
    assert IMPORT_FAILURES == {}, "message modules that do not import (their types are not "\
        f"fuzzed): {IMPORT_FAILURES}"
    assert len(SCHEMAS) >= 12


@pytest.mark.parametrize("schema", SCHEMAS)
def test_example_is_a_valid_message(schema: str) -> None:
    msg = example(schema)
    assert type(msg) is message_types()[schema]
    assert decode(encode(msg), type(msg)) == msg


@pytest.mark.parametrize("schema", SCHEMAS)
def test_every_truncation_is_refused(schema: str) -> None:
    data = encode(example(schema))
    for cut in every_cut(len(data)):
        with pytest.raises(DecodeError) as ei:
            decode(data[:cut])
        check_error(ei.value, "empty" if cut == 0 else "truncated")
        try:  # the envelope comes first: a long enough prefix still names the type
            assert peek_schema(data[:cut]) == (schema, type(example(schema)).VERSION)
        except DecodeError as e:
            check_error(e)


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ_PER_TYPE
@given(data=st.data())
def test_mutated_encodings(schema: str, data: st.DataObject) -> None:
    src = encode(example(schema))
    _decode_or_reject(data.draw(mutations(src, head=64)))


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ_PER_TYPE
@given(tail=st.binary(max_size=300), n=st.integers(0, 20))
def test_random_bytes_after_a_valid_envelope(schema: str, tail: bytes, n: int) -> None:
    head = b"\xde" + struct.pack(">H", n + 2) + msgpack.packb("schema") + msgpack.packb(
        schema) + msgpack.packb("version") + msgpack.packb(message_types()[schema].VERSION)
    _decode_or_reject(head + tail)


@pytest.mark.parametrize("schema", SCHEMAS)
def test_wrong_schema_names_and_versions(schema: str) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    for name in ("octodiff.Nope", schema.upper(), schema + "2", "", "x" * 100_000, "é\u202e"):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(name, cls.VERSION, raw))
        check_error(ei.value, "unknown schema")
    for name in (5, None, b"octodiff.PointCloud", [schema], {"schema": schema}):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(name, cls.VERSION, raw))  # type: ignore[arg-type]
        check_error(ei.value, "schema")
    for other in SCHEMAS:
        if other != schema:
            with pytest.raises(DecodeError) as ei:
                decode(pack_fields(other, message_types()[other].VERSION, raw), cls)
            check_error(ei.value, f"expected {schema}, got {other}")
    for version in (0, -1, cls.VERSION + 1, 2**63, 2**64 - 1, -(2**63)):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(schema, version, raw))
        check_error(ei.value, schema, f"version {version} not supported")
    for version in ("1", 1.0, True, None, [1], {"v": 1}):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(schema, version, raw))
        check_error(ei.value, schema, "integer 'version'")


WRONG_VALUES: list[Any] = [None, True, -1, 2**64 - 1, 1.5, "not-a-value", b"\x00\xff",
                           [1, "x"], {"k": [1]}, {"__nd__": True}]


@pytest.mark.parametrize("schema", SCHEMAS)
def test_wrong_field_types(schema: str) -> None:
    """A wrong-typed value in any field is refused naming that field, or it was a valid
    value for the field and comes back unchanged (no silent coercion)."""
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    refused = 0
    for field in raw:
        for value in WRONG_VALUES:
            data = pack_fields(schema, cls.VERSION, {**raw, field: value})
            try:
                msg = decode(data)
            except DecodeError as e:
                check_error(e, schema, field)
                refused += 1
                continue
            got = raw_fields(msg)[field]
            if isinstance(got, float) and type(value) is int:
                value = float(value)  # an int is a float value (rounded if huge)
            assert got == value, (field, value)
    assert refused >= len(raw) * 3  # most of them are wrong for every field


@pytest.mark.parametrize("schema", SCHEMAS)
def test_nonfinite_scalars_are_refused(schema: str) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    paths = [p for p in float_paths(raw) if p[0] not in cls.ALLOW_NONFINITE]
    for path in paths:
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(DecodeError) as ei:
                decode(pack_fields(schema, cls.VERSION, set_path(raw, path, bad)))
            check_error(ei.value, schema, str(path[0]))


@pytest.mark.parametrize(("schema", "field"), _float_array_cases())
def test_nonfinite_array_values(schema: str, field: str) -> None:
    """NaN/Inf in a float array: refused (naming the field) where the spec says finite,
    else kept bit for bit (organised clouds carry NaN holes)."""
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    finite = any(spec.finite for spec in cls._ARRAY_FIELDS[field])
    arr = raw[field]
    for bad in (math.nan, math.inf, -math.inf):
        values = np.frombuffer(arr["data"], dtype=arr["dtype"]).copy()
        values.flat[0] = bad
        data = pack_fields(schema, cls.VERSION, {**raw, field: {**arr, "data": values.tobytes()}})
        if finite:
            with pytest.raises(DecodeError) as ei:
                decode(data)
            check_error(ei.value, field, "non-finite")
        else:
            assert getattr(decode(data), field).tobytes() == values.tobytes()


def _hostile_headers(arr: dict[str, Any]) -> list[dict[str, Any]]:
    itemsize = np.dtype(arr["dtype"]).itemsize
    ndim = len(arr["shape"])
    rest = arr["shape"][1:]
    other = [d for d in ("<f8", "<f4", "<u2", "|u1", "<i8") if d != arr["dtype"]]
    out = [{**arr, "shape": s} for s in (
        [(2**31) // itemsize, *rest],  # claims 2 GB
        [2**62] * max(ndim, 2), [2**64 - 1] * ndim, [-1] * ndim, [-(2**63)] * ndim, [],
        [1] * 9, [2.0] * ndim, [True] * ndim, [None] * ndim, ["2"] * ndim)]
    out += [{**arr, "shape": s} for s in (None, 5, "2,3", {"a": 1})]
    out += [{**arr, "dtype": d} for d in (*other, ">f4", "<f16", "|O", "<U8", "", 5, None,
                                          "x" * 1000)]
    out += [{**arr, "data": d} for d in ("abc", "AAAA", 12345, [1, 2], None,
                                         arr["data"] + b"\x00", arr["data"][:-1],
                                         bytes(2 * MB))]
    out += [{**arr, "__nd__": v} for v in (False, 1, "true", None)]
    out += [{k: v for k, v in arr.items() if k != "__nd__"}, {**arr, "x": 1}, {}]
    return out


@pytest.mark.parametrize(("schema", "field"), _array_cases())
def test_absurd_array_headers(schema: str, field: str) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    with peak_bytes() as peak:
        for arr in _hostile_headers(raw[field]):
            with pytest.raises(DecodeError) as ei:
                decode(pack_fields(schema, cls.VERSION, {**raw, field: arr}))
            check_error(ei.value, schema, field)
    assert peak[0] < 24 * MB  # the 2 MB data case is the largest; nothing sized from claims


@pytest.mark.parametrize("schema", SCHEMAS)
def test_deep_nesting(schema: str) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    first = next(iter(raw))
    rest = {k: v for k, v in raw.items() if k != first}
    for nest in (deep_array(10_000), deep_map(10_000), deep_array(MAX_DEPTH + 1),
                 deep_map(MAX_DEPTH)):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(schema, cls.VERSION, rest, raw_tail={first: nest}))
        check_error(ei.value, "nested")
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(schema, cls.VERSION, raw, raw_tail={"extra": nest}))
        check_error(ei.value, "nested")
    with pytest.raises(DecodeError) as ei:
        decode(deep_map(10_000))
    check_error(ei.value, "nested")


@pytest.mark.parametrize("schema", SCHEMAS)
def test_huge_strings_and_keys(schema: str) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    for field in [k for k, v in raw.items() if isinstance(v, str)]:
        with pytest.raises(DecodeError) as ei:  # over the codec's string limit
            decode(pack_fields(schema, cls.VERSION, {**raw, field: "x" * (MAX_STR_LEN + 1)}))
        check_error(ei.value, "malformed", "max_str_len")
        big = "\u2603" * 200_000  # 600 KB: under the limit, over any field's max_length
        try:
            assert getattr(decode(pack_fields(schema, cls.VERSION, {**raw, field: big})),
                           field) == big
        except DecodeError as e:
            check_error(e, field)
    for key in ("k" * 500_000, "\x00\x1b[31mred\x07", "\u202eevil"):
        with pytest.raises(DecodeError) as ei:
            decode(pack_fields(schema, cls.VERSION, {**raw, key: 1}))
        check_error(ei.value, schema, "extra inputs")


@pytest.mark.parametrize("schema", SCHEMAS)
def test_oversize_refused_before_parsing(schema: str, monkeypatch: pytest.MonkeyPatch) -> None:
    data = encode(example(schema))

    def boom(*a: Any, **k: Any) -> Any:
        raise AssertionError("an oversize payload was parsed")

    monkeypatch.setattr(codec.msgpack, "unpackb", boom)
    monkeypatch.setattr(codec.msgpack, "Unpacker", boom)
    for fn in (decode, peek_schema):
        with pytest.raises(DecodeError) as ei:
            fn(data, max_bytes=len(data) - 1)
        check_error(ei.value, f"{len(data)} bytes, more than the limit {len(data) - 1}")


_json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=12) | st.binary(max_size=24),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=8,
)


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ_PER_TYPE
@given(data=st.data())
def test_structured_garbage(schema: str, data: st.DataObject) -> None:
    cls = message_types()[schema]
    raw = raw_fields(example(schema))
    names = st.sampled_from([*raw, "x"])
    changes = data.draw(st.dictionaries(names, _json_like, min_size=1, max_size=4))
    _decode_or_reject(pack_fields(schema, cls.VERSION, {**raw, **changes}))


# ============================================================================================
# 2. Map deltas and the replica; the occupancy map
# ============================================================================================


@functools.cache
def _two_scan_map() -> tuple[OccupancyMap, MapDelta, MapDelta]:
    """A map after two scans and the delta of each (built once; callers only read the map)."""
    m = OccupancyMap(0.1)
    m.insert_point_cloud(np.array([[0.45, 0.05, 0.05], [0.05, 0.35, 0.15]]), [0.0, 0.0, 0.0])
    d1 = make_delta(m, m.take_changed_blocks(), seq=1, stamp=1.0, scans=1)
    m.insert_point_cloud(np.array([[1.25, 0.85, 0.35], [-0.45, 0.25, 0.05]]), [0.0, 0.0, 0.1])
    d2 = make_delta(m, m.take_changed_blocks(), seq=2, stamp=2.0, scans=2)
    return m, d1, d2


def _state(r: MapReplica) -> tuple[Any, ...]:
    lv = r.to_leaves()
    return (r.resolution, r.seq, r.scans, r.stamp, r.gaps, r.applied, len(r),
            lv.keys.tobytes(), lv.depth.tobytes(), lv.log_odds.tobytes())


def _wire(delta: MapDelta, **changes: Any) -> MapDelta:
    """``delta`` with some fields changed, through the wire (so it passed the decoder)."""
    raw = raw_fields(delta)
    for k, v in changes.items():
        raw[k] = (codec._encode_array(np.asarray(v, dtype=np.dtype(raw[k]["dtype"])))
                  if isinstance(raw[k], dict) else v)
    return decode(pack_fields(MapDelta.SCHEMA, MapDelta.VERSION, raw), MapDelta)


def _hostile_deltas(d2: MapDelta) -> list[tuple[str, MapDelta]]:
    keys, depth, lo, blocks = d2.keys, d2.depth, d2.log_odds, d2.blocks
    moved = keys.copy()
    moved[0, 0] += 8 * 40  # into a block the delta does not list
    odd = int(np.flatnonzero((keys & 7).any(axis=1))[0])
    coarse = depth.copy()
    coarse[odd] = 13  # a depth-13 leaf whose key has bits below depth 13
    block0 = (keys[0] >> 3) << 3
    return [
        ("does not list", _wire(d2, keys=moved)),
        ("bits set below its depth", _wire(d2, depth=coarse)),
        ("overlap", _wire(d2, keys=np.vstack([keys, keys[:1]]), depth=np.append(depth, 16),
                          log_odds=np.append(lo, lo[0]))),
        ("overlap", _wire(d2, keys=np.vstack([keys, block0[None]]), depth=np.append(depth, 13),
                          log_odds=np.append(lo, 1.0))),
        ("bits above", _wire(d2, blocks=np.append(blocks, np.uint64(1) << np.uint64(40)))),
    ]


def test_bad_deltas_leave_the_replica_unchanged() -> None:
    m, d1, d2 = _two_scan_map()
    r = MapReplica()
    assert r.apply(d1)
    before = _state(r)
    for reason, bad in _hostile_deltas(d2):
        with pytest.raises(ValueError) as ei:
            r.apply(bad)
        check_error(ei.value, reason)
        assert _state(r) == before, reason
    assert not r.apply(_wire(d2, resolution=0.2))  # another map's resolution: not applied
    assert not r.apply(_wire(d2, resolution=1e306))
    assert _state(r) == before
    with pytest.raises(ValueError) as ei:
        MapReplica().apply(_wire(d2, resolution=1e306))
    check_error(ei.value, "resolution", "out of range")
    # not poisoned: the real delta still brings it level with the map
    assert r.apply(d2)
    got, want = r.to_leaves(), m.leaves()
    assert got.keys.tobytes() == want.keys.tobytes()
    assert got.log_odds.tobytes() == want.log_odds.tobytes()


@FUZZ
@given(data=st.data())
def test_corrupted_deltas_touch_only_their_blocks(data: st.DataObject) -> None:
    """A delta with corrupted leaves is refused with the replica unchanged, or it is
    consistent and then every block it does not list keeps its content."""
    _, d1, d2 = _two_scan_map()
    r = MapReplica()
    r.apply(d1)
    before = _state(r)
    old = r.to_leaves()
    n = len(d2.depth)
    keys, depth = d2.keys.copy(), d2.depth.copy()
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, n - 1))
        what = data.draw(st.sampled_from(["key", "depth", "swap"]))
        if what == "key":
            keys[i, data.draw(st.integers(0, 2))] = data.draw(st.integers(0, 65535))
        elif what == "depth":
            depth[i] = data.draw(st.integers(13, 16))
        else:
            keys[i] = keys[data.draw(st.integers(0, n - 1))]
    bad = _wire(d2, keys=keys, depth=depth)
    try:
        assert r.apply(bad)
    except ValueError as e:
        check_error(e)
        assert _state(r) == before
        return
    untouched = ~np.isin(block_ids(old.keys), bad.blocks) & (old.depth >= 13)
    q = r.to_map().query_keys(old.keys[untouched])
    assert np.array_equal(q.log_odds, old.log_odds[untouched])


def test_too_coarse_snapshot_leaves_the_replica_unchanged() -> None:
    _, d1, _ = _two_scan_map()
    r = MapReplica()
    r.apply(d1)
    before = _state(r)
    root = LeafSet(0.1, np.zeros((1, 3), np.uint16), np.zeros(1, np.uint8),
                   np.ones(1, np.float32))  # one leaf covering the whole tree
    with pytest.raises(ValueError) as ei:
        r.load_leaves(root)
    check_error(ei.value, "too coarse", "blocks")
    assert _state(r) == before


def test_rejected_inputs_leave_the_occupancy_map_unchanged() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud(np.array([[0.45, 0.05, 0.05], [1.25, 0.85, 0.35]]), [0.0, 0.0, 0.1])

    def state() -> tuple[bytes, bytes, bytes]:
        lv = m.leaves()
        return lv.keys.tobytes(), lv.depth.tobytes(), lv.log_odds.tobytes()

    before = state()
    pts = np.ones((3, 3))
    from octodiff.common.camera import Intrinsics

    k = Intrinsics(width=5, height=4, fx=4.0, fy=4.0, cx=2.0, cy=1.5)
    depth = np.full((4, 5), 1000, np.uint16)
    rejected = [
        (lambda: m.insert_point_cloud(np.zeros((4, 2)), [0, 0, 0]), "shape"),
        (lambda: m.insert_point_cloud([["a", "b", "c"]], [0, 0, 0]), "numeric"),
        (lambda: m.insert_point_cloud(pts, [math.nan, 0, 0]), "origin"),
        (lambda: m.insert_point_cloud(pts, [1e9, 0, 0]), "key space"),
        (lambda: m.insert_point_cloud(pts, [0, 0]), "origin"),
        (lambda: m.insert_point_cloud(pts, [0, 0, 0], max_range=math.nan), "max_range"),
        (lambda: m.insert_organized_cloud(np.ones((2, 2, 3)), [0, 0, 0], max_range=math.nan),
         "max_range"),
        (lambda: m.insert_depth_image(depth, k, np.full((4, 4), np.nan)), "camera_pose"),
        (lambda: m.insert_depth_image(depth, k, np.eye(3)), "camera_pose"),
        (lambda: m.insert_depth_image(np.ones((3, 3), np.uint16), k, np.eye(4)), "intrinsics"),
        (lambda: m.insert_depth_image(depth, k, np.eye(4), depth_scale=math.nan),
         "depth_scale"),
    ]
    for call, fragment in rejected:
        with pytest.raises(ValueError) as ei:
            call()
        check_error(ei.value, fragment)
        assert state() == before, fragment
    for bad in (np.full((5, 3), np.nan), np.full((5, 3), np.inf), np.full((5, 3), 1e30)):
        stats = m.insert_point_cloud(bad, [0.0, 0.0, 0.0])  # dropped and counted
        assert stats.dropped_nonfinite + stats.dropped_out_of_bounds == 5 and stats.rays == 0
        assert state() == before


# ============================================================================================
# 3. OctoMap .bt / .ot files
# ============================================================================================


@pytest.fixture(scope="module")
def trees() -> dict[str, bytes]:
    return small_tree_files()


def _read_or_reject(data: bytes) -> None:
    try:
        f = read_octomap(data)
    except OctomapFormatError as e:
        check_error(e)
        return
    # a mutation that still forms a tree gives a consistent one: a map loads it and the
    # same leaves write and read back unchanged
    assert f.num_nodes >= len(f.leaves) and np.all(f.leaves.depth <= 16)
    assert np.isfinite(f.leaves.log_odds).all()
    OccupancyMap.from_leaves(f.leaves)
    back = read_octomap(write_ot(f.leaves)).leaves
    assert back.keys.tobytes() == f.leaves.keys.tobytes()


@pytest.mark.parametrize("kind", ["bt", "ot", "color_ot"])
def test_octomap_every_truncation(trees: dict[str, bytes], kind: str) -> None:
    data = trees[kind]
    start = data.index(b"\ndata\n") + len(b"\ndata\n")
    for cut in every_cut(len(data)):
        with pytest.raises(OctomapFormatError) as ei:
            read_octomap(data[:cut])
        msg = check_error(ei.value)
        if cut > start:
            assert "truncated" in msg and "data byte" in msg, msg


@pytest.mark.parametrize("kind", ["bt", "ot", "color_ot"])
@FUZZ
@given(data=st.data())
def test_octomap_mutations(trees: dict[str, bytes], kind: str, data: st.DataObject) -> None:
    _read_or_reject(data.draw(mutations(trees[kind], head=120)))


@pytest.mark.parametrize("size", [2**31, 10**30, 2**64 + 5, 4 * 10**9])
def test_octomap_absurd_node_counts(trees: dict[str, bytes], size: int) -> None:
    for kind in ("bt", "ot"):
        data = re.sub(rb"\nsize \d+\n", b"\nsize %d\n" % size, trees[kind], count=1)
        with peak_bytes() as peak, pytest.raises(OctomapFormatError) as ei:
            read_octomap(data)
        check_error(ei.value, f"size {size}")
        assert peak[0] < 4 * MB


def test_octomap_nonfinite_values_and_absurd_resolution(trees: dict[str, bytes]) -> None:
    ot = trees["ot"]
    start = ot.index(b"\ndata\n") + len(b"\ndata\n")
    # the last record is a leaf (child byte 0) whose value sits 5 bytes from the end
    for bad in (math.nan, math.inf, -math.inf):
        data = ot[:-5] + struct.pack("<f", bad) + b"\x00"
        with pytest.raises(OctomapFormatError) as ei:
            read_octomap(data)
        check_error(ei.value, "log-odds", f"data byte {len(ot) - 5 - start}")
    for res in (b"1e308", b"5e-324", b"1e-320"):
        for kind in ("bt", "ot"):
            with pytest.raises(OctomapFormatError) as ei:
                read_octomap(trees[kind].replace(b"\nres 0.1\n", b"\nres " + res + b"\n", 1))
            check_error(ei.value, "res", res.decode())


# ============================================================================================
# 4. Point clouds: PCD and PLY
# ============================================================================================


def _read_cloud_or_reject(path: Path) -> None:
    try:
        scan = read_cloud(path)
    except CloudFormatError as e:
        check_error(e, str(path))
        return
    assert scan.points.ndim == 2 and scan.points.shape[1] == 3
    assert np.isfinite(scan.origin).all()


def _compressed_pcd(tmp: Path) -> bytes:
    o3d = cloud_io._o3d()
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(
        np.arange(30, dtype=np.float32).reshape(10, 3) * 0.1))
    p = tmp / "c.pcd"
    assert o3d.t.io.write_point_cloud(str(p), pc, write_ascii=False, compressed=True)
    data = p.read_bytes()
    assert b"DATA binary_compressed" in data
    return data


@pytest.fixture(scope="module")
def cloud_seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[bytes, str]]:
    tmp = tmp_path_factory.mktemp("seeds")
    return {
        "pcd_ascii": (pcd_bytes("ascii"), ".pcd"),
        "pcd_binary": (pcd_bytes("binary"), ".pcd"),
        "pcd_compressed": (_compressed_pcd(tmp), ".pcd"),
        "ply_binary": (ply_bytes(), ".ply"),
        "ply_ascii": (ply_bytes("ascii"), ".ply"),
    }


@pytest.mark.parametrize("seed", ["pcd_ascii", "pcd_binary", "pcd_compressed", "ply_binary",
                                  "ply_ascii"])
def test_cloud_seeds_are_valid(cloud_seeds: dict[str, tuple[bytes, str]], seed: str,
                               tmp_path: Path) -> None:
    data, suffix = cloud_seeds[seed]
    scan = read_cloud(write_file(tmp_path / f"s{suffix}", data))
    assert scan.n_points in (4, 10) and np.isfinite(scan.points).all()


@pytest.mark.parametrize("seed", ["pcd_ascii", "pcd_binary", "pcd_compressed", "ply_binary",
                                  "ply_ascii"])
@FUZZ_FILES
@given(data=st.data())
def test_cloud_mutations(cloud_seeds: dict[str, tuple[bytes, str]], seed: str,
                         tmp_path: Path, data: st.DataObject) -> None:
    src, suffix = cloud_seeds[seed]
    _read_cloud_or_reject(write_file(tmp_path / f"m{suffix}", data.draw(mutations(src))))


@FUZZ_FILES
@given(data=st.data())
def test_real_kinect_pcd_mutations(tmp_path: Path, data: st.DataObject) -> None:
    src = (DATA / "pcl_kinect_sequence" / "frame_20121214T142255.814212.pcd").read_bytes()
    _read_cloud_or_reject(write_file(tmp_path / "k.pcd", data.draw(mutations(src, head=400))))


@FUZZ_FILES
@given(data=st.binary(max_size=600), suffix=st.sampled_from([".pcd", ".ply"]))
def test_cloud_random_bytes(tmp_path: Path, data: bytes, suffix: str) -> None:
    _read_cloud_or_reject(write_file(tmp_path / f"r{suffix}", data))


CLOUD_CLAIMS = [
    (pcd_bytes(points="2000000000", width="2000000000"), ".pcd", "24000000000 expected"),
    (pcd_bytes("ascii", points="2000000000", width="2000000000"), ".pcd", "truncated ASCII"),
    (pcd_bytes("binary_compressed", points="300000000", width="300000000",
               body=struct.pack("<II", 16, 3_600_000_000) + bytes(16)), ".pcd", "more than LZF"),
    (pcd_bytes(width="-4", height="-1"), ".pcd", "WIDTH -4 is negative"),
    (pcd_bytes(width="0", height="0", points="-5"), ".pcd", "POINTS -5 is negative"),
    (pcd_bytes(size="0 4 4"), ".pcd", "SIZE 0"),
    (pcd_bytes(size="3 4 4"), ".pcd", "SIZE 3"),
    (pcd_bytes(size="-4 4 4"), ".pcd", "SIZE -4"),
    (pcd_bytes(type_="X F F"), ".pcd", "TYPE 'X'"),
    (pcd_bytes(size="2 4 4"), ".pcd", "TYPE F has SIZE 2"),
    (pcd_bytes(count="0 1 1"), ".pcd", "COUNT 0"),
    (pcd_bytes(count="-1 1 1"), ".pcd", "COUNT -1"),
    (pcd_bytes(viewpoint="nan 0 0 1 0 0 0"), ".pcd", "VIEWPOINT"),
    (pcd_bytes(viewpoint="0 0 0 inf 0 0 0"), ".pcd", "VIEWPOINT"),
    (pcd_bytes(size="4 4 4 4 4", fields="x y z"), ".pcd", "different lengths"),
    (ply_bytes(count="4e9"), ".ply", "count '4e9'"),
    (ply_bytes(count="-1"), ".ply", "count '-1'"),
    (ply_bytes(count="4000000000"), ".ply", "48000000000 expected"),
    (ply_bytes(count="4000000000", extra_props="property list uchar int idx\n"), ".ply",
     "52000000000 expected"),
    (ply_bytes("ascii", count="400000000"), ".ply", "400000000 expected"),
    (ply_bytes(extra_props="property float128 w\n"), ".ply", "corrupt PLY header"),
    (ply_bytes(extra_props="property list uchar float99 w\n"), ".ply", "corrupt PLY header"),
    (ply_bytes("binary_middle_endian"), ".ply", "unknown PLY format"),
]


@pytest.mark.parametrize(("data", "suffix", "fragment"), CLOUD_CLAIMS)
def test_absurd_cloud_headers_refused_before_decoding(
        data: bytes, suffix: str, fragment: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    def boom() -> Any:
        raise AssertionError("open3d was asked to read a file the header already condemns")

    monkeypatch.setattr(cloud_io, "_o3d", boom)
    p = write_file(tmp_path / f"claim{suffix}", data)
    with peak_bytes() as peak, pytest.raises(CloudFormatError) as ei:
        read_cloud(p)
    check_error(ei.value, str(p), fragment)
    assert peak[0] < 4 * MB


@pytest.mark.parametrize(("data", "suffix", "bad"), [
    (pcd_bytes("ascii", body=b"0 0 0\n1 2 3\n4 seven 6\n7 8 9\n"), ".pcd", b"s"),
    (pcd_bytes("ascii", body=b"0 0 0\n1 2 3\n4 5 6\n7 8 9\x00\n"), ".pcd", b"\x00"),
    (ply_bytes("ascii", body=b"0 0 0\n1 2 3\n4 5 6\n7 8 zz\n"), ".ply", b"z"),
])
def test_ascii_clouds_with_words_are_refused(data: bytes, suffix: str, bad: bytes,
                                             tmp_path: Path) -> None:
    """open3d reads a word in an ASCII cloud as 0: the reader refuses it, naming the byte."""
    p = write_file(tmp_path / f"words{suffix}", data)
    with pytest.raises(CloudFormatError) as ei:
        read_cloud(p)
    msg = check_error(ei.value, str(p), f"{bad!r} at byte", "not a number")
    offset = int(re.search(r"at byte (\d+)", msg).group(1))  # type: ignore[union-attr]
    assert data[offset:offset + 1] == bad


# ============================================================================================
# 5. Depth PNG
# ============================================================================================

DEPTH_ROWS = (np.arange(24, dtype=np.uint16).reshape(4, 6) * 1000)


def test_png_seed_is_valid(tmp_path: Path) -> None:
    got = read_depth_png(write_file(tmp_path / "d.png", png_bytes(6, 4, rows=DEPTH_ROWS)))
    assert np.array_equal(got, DEPTH_ROWS)


@FUZZ_FILES
@given(data=st.data())
def test_png_mutations(tmp_path: Path, data: st.DataObject) -> None:
    src = png_bytes(6, 4, rows=DEPTH_ROWS)
    p = write_file(tmp_path / "m.png", data.draw(mutations(src, head=40)))
    try:
        d = read_depth_png(p)
    except CloudFormatError as e:
        check_error(e, str(p))
        return
    assert d.dtype == np.uint16 and d.ndim == 2 and d.size <= MAX_IMAGE_PIXELS


@pytest.mark.parametrize(("width", "height"), [(100_000, 100_000), (2**31 - 1, 2**31 - 1),
                                               (0, 5), (5, 0), (8193, 4097)])
def test_png_absurd_dimensions_refused_before_decoding(
        width: int, height: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom() -> Any:
        raise AssertionError("the decoder was asked to allocate the declared image")

    monkeypatch.setattr(cloud_io, "_o3d", boom)
    p = write_file(tmp_path / "huge.png", png_bytes(width, height,
                                                    idat=zero_rows_deflated(64, 4)))
    with pytest.raises(CloudFormatError) as ei:
        read_depth_png(p)
    check_error(ei.value, str(p), f"{width} x {height}")


def test_png_decompression_bomb(tmp_path: Path) -> None:
    """A real bomb: ~70 KB of deflate that inflates to 72 MB of 6000 x 6000 16-bit pixels."""
    idat = zero_rows_deflated(6000 * 2, 6000)
    assert len(idat) < 200_000
    p = write_file(tmp_path / "bomb.png", png_bytes(6000, 6000, idat=idat))
    with peak_bytes() as peak, pytest.raises(CloudFormatError) as ei:
        read_depth_png(p)
    check_error(ei.value, "6000 x 6000", str(MAX_IMAGE_PIXELS))
    assert peak[0] < 4 * MB


def test_png_truncated_and_not_png(tmp_path: Path) -> None:
    src = png_bytes(6, 4, rows=DEPTH_ROWS)
    for cut in (8, 12, 20, 33, 40, 46):  # in the signature, IHDR, IDAT header, IDAT data
        p = write_file(tmp_path / f"t{cut}.png", src[:cut])
        with pytest.raises(CloudFormatError) as ei:
            read_depth_png(p)
        check_error(ei.value, str(p))


# ============================================================================================
# 6. Intrinsics files and TUM lists
# ============================================================================================


def _cloud_error_or(call: Any, path: Path) -> Any:
    try:
        return call(path)
    except CloudFormatError as e:
        check_error(e, str(path))
        return None


@FUZZ_FILES
@given(data=st.data())
def test_intrinsics_and_tum_mutations(tmp_path: Path, data: st.DataObject) -> None:
    xml = (DATA / "pcl_kinect_sequence" / "intrinsics_kinect.xml").read_bytes()
    matrix = b"525.0 0 319.5\n0 525.0 239.5\n0 0 1\n"
    tum = b"# depth maps\n1305031102.160407 depth/1305031102.160407.png\n1305031102.194 d/2.png\n"
    traj = b"# ground truth\n1305031102.17 1.3 0.6 1.6 0.65 0.61 -0.29 -0.33\n"
    which = data.draw(st.sampled_from(["xml", "matrix", "tum", "traj"]))
    src = {"xml": xml, "matrix": matrix, "tum": tum, "traj": traj}[which]
    p = write_file(tmp_path / ("f.xml" if which == "xml" else "f.txt"), data.draw(mutations(src)))
    calls = {"xml": lambda q: read_intrinsics_xml(q),
             "matrix": lambda q: read_intrinsics_matrix(q, width=640, height=480),
             "tum": read_tum_list, "traj": read_tum_trajectory}
    got = _cloud_error_or(calls[which], p)
    if which in ("xml", "matrix") and got is not None:
        assert all(math.isfinite(v) and v > 0 for v in (got.fx, got.fy))
    if which == "tum" and got is not None:
        assert np.isfinite(got[0]).all()


def test_intrinsics_nonfinite_and_nonpositive(tmp_path: Path) -> None:
    xml = (DATA / "pcl_kinect_sequence" / "intrinsics_kinect.xml").read_text()
    for bad in ("nan", "inf", "-1e400"):
        text = re.sub(r"<focal_length_x>[^<]*</focal_length_x>",
                      f"<focal_length_x>{bad}</focal_length_x>", xml)
        assert bad in text
        p = write_file(tmp_path / f"{bad}.xml", text.encode())
        with pytest.raises(CloudFormatError) as ei:
            read_intrinsics_xml(p)
        check_error(ei.value, str(p), "focal_length_x")
    for k in (b"-5 0 1\n0 5 1\n0 0 1\n", b"0 0 1\n0 5 1\n0 0 1\n"):
        p = write_file(tmp_path / "k.txt", k)
        with pytest.raises(CloudFormatError) as ei:
            read_intrinsics_matrix(p, width=4, height=4)
        check_error(ei.value, str(p), "fx")


# ============================================================================================
# 7. Regions files (YAML / JSON)
# ============================================================================================

REGIONS_YAML = """\
search_region: [0.0, 0.0, 0.0, 2.0, 1.0, 2.0]
regions:
  - {id: slot-3, center: [0.5, 0.6, 0.9], size: [0.6, 0.4, 0.3], expect: occupied}
  - {id: 7, center: [1.5, 0.5, 0.5], size: [1.0, 1.0, 1.0], expect: free, yaw: 0.5}
"""
REGIONS_JSON = RegionModel.from_text(REGIONS_YAML).to_text("json")


def _regions_or_reject(text: str, fmt: str) -> None:
    try:
        m = RegionModel.from_text(text, fmt, name="hostile")
    except RegionsFileError as e:
        check_error(e, "hostile")
        return
    # accepted: the model is valid and writes and reads back as itself
    assert RegionModel.from_text(m.to_text(fmt), fmt) == m


@pytest.mark.parametrize("fmt", ["yaml", "json"])
@FUZZ
@given(data=st.data())
def test_regions_mutations(fmt: str, data: st.DataObject) -> None:
    src = (REGIONS_YAML if fmt == "yaml" else REGIONS_JSON).encode()
    text = data.draw(mutations(src)).decode("utf-8", "replace")
    _regions_or_reject(text, fmt)


@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("[]{}:,-&*!|>'\"# \n\tab1.e")), max_size=200))
def test_regions_yaml_syntax_soup(text: str) -> None:
    _regions_or_reject(text, "yaml")


REGION_FIELD_ERRORS: list[tuple[str, Any, str]] = [
    ("id", True, "regions[0].id"), ("id", None, "regions[0].id"), ("id", 1.5, "regions[0].id"),
    ("id", [1], "regions[0].id"), ("id", {"a": 1}, "regions[0].id"),
    ("center", [0, 0], "regions[0].center"), ("center", "0 0 0", "regions[0].center"),
    ("center", [math.nan, 0, 0], "regions[0].center[0]"),
    ("center", [0, math.inf, 0], "regions[0].center[1]"),
    ("center", [True, 0, 0], "regions[0].center[0]"),
    ("center", [0, 0, {"x": 1}], "regions[0].center[2]"),
    ("size", [0, 1, 1], "regions[0].size[0]"), ("size", [1, -1, 1], "regions[0].size[1]"),
    ("size", [1, 1, 1e400], "regions[0].size[2]"),
    ("expect", "maybe", "regions[0].expect"), ("expect", 1, "regions[0].expect"),
    ("yaw", "east", "regions[0].yaw"), ("yaw", math.nan, "regions[0].yaw"),
    ("yaw", False, "regions[0].yaw"), ("colour", "red", "regions[0].colour"),
]


@pytest.mark.parametrize(("field", "value", "where"), REGION_FIELD_ERRORS)
def test_regions_wrong_field_values(field: str, value: Any, where: str) -> None:
    base = json.loads(REGIONS_JSON)
    base["regions"][0][field] = value
    for fmt, text in (("json", json.dumps(base)), ("yaml", _yaml(base))):
        with pytest.raises(RegionsFileError) as ei:
            RegionModel.from_text(text, fmt, name="f")
        check_error(ei.value, where)


def _yaml(data: Any) -> str:
    import yaml

    return str(yaml.safe_dump(data))


@pytest.mark.parametrize(("text", "fmt", "fragment"), [
    ("regions: " + "[" * 10_000 + "]" * 10_000, "yaml", "not valid yaml"),
    ("regions:\n" + "- " * 10_000 + "x", "yaml", "not valid yaml"),
    ('{"regions": ' + "[" * 100_000 + "]" * 100_000 + "}", "json", "nested too deeply"),
    ("regions: [{id: " + "9" * 5000 + ", center: [0,0,0], size: [1,1,1], expect: free}]",
     "yaml", "not valid yaml"),
    ('{"regions": [{"id": ' + "9" * 5000 + "}]}", "json", "not valid json"),
    ("regions: !!python/object/apply:os.system ['true']", "yaml", "constructor"),
    ("regions: [{id: no, center: [0,0,0], size: [1,1,1], expect: free}]", "yaml", "boolean"),
    ("regions: [{id: a, center: [on, 0, 0], size: [1,1,1], expect: free}]", "yaml", "boolean"),
    ("search_region: [0, 0, 0, .inf, 1, 1]\nregions: []", "yaml", "search_region.max[0]"),
    ("search_region: [0, 0, 0, 1, 1]\nregions: []", "yaml", "6 numbers"),
    ("regions: []\x00", "yaml", "not valid yaml"),
    ("- 1\n- 2", "yaml", "expected a mapping"),
])
def test_regions_hostile_documents(text: str, fmt: str, fragment: str) -> None:
    with pytest.raises(RegionsFileError) as ei:
        RegionModel.from_text(text, fmt, name="doc")
    check_error(ei.value, "doc", fragment)


def test_regions_alias_bomb_and_many_errors() -> None:
    region = "{id: x, center: [0, 0, 0], size: [1, 1, 1], expect: free}"
    bomb = f"a: &a [{region}, {region}]\n"
    prev = "a"
    for name in "bcdefghijk":
        bomb += f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]\n"
        prev = name
    for text in (bomb + "regions: *k\n", "regions: [" + ", ".join([region] * 1000) + "]"):
        with peak_bytes() as peak, pytest.raises(RegionsFileError) as ei:
            RegionModel.from_text(text, "yaml", name="bomb")
        check_error(ei.value, "bomb")
        assert peak[0] < 64 * MB
    bad = "regions: [" + ", ".join(["{id: 1, center: [a, b, c]}"] * 500) + "]"
    with pytest.raises(RegionsFileError) as ei:
        RegionModel.from_text(bad, "yaml", name="many")
    check_error(ei.value, "more)")
    dup = "regions: [" + ", ".join(
        [f"{{id: '{'d' * 100_000}', center: [0,0,0], size: [1,1,1], expect: free}}"] * 2) + "]"
    with pytest.raises(RegionsFileError) as ei:
        RegionModel.from_text(dup, "yaml", name="dup")
    check_error(ei.value, "unique")


def test_regions_file_too_large_refused_before_reading(tmp_path: Path) -> None:
    p = tmp_path / "huge.yaml"
    with p.open("wb") as f:
        f.truncate(MAX_REGIONS_FILE_BYTES + 1)  # sparse: no disk, but reading would allocate
    with peak_bytes() as peak, pytest.raises(RegionsFileError) as ei:
        RegionModel.load(p)
    check_error(ei.value, str(p), "more than the limit")
    assert peak[0] < MB
    q = write_file(tmp_path / "bin.yaml", b"\xff\xfe\x00junk")
    with pytest.raises(RegionsFileError) as ei:
        RegionModel.load(q)
    check_error(ei.value, str(q), "cannot read")


def test_rejected_edits_leave_the_regions_model_unchanged() -> None:
    m = RegionModel.from_text(REGIONS_YAML)
    before = m.model_dump()
    bad_edits = [
        lambda: m.add({"id": "slot-3", "center": [0, 0, 0], "size": [1, 1, 1],
                       "expect": "free"}),
        lambda: m.add({"id": "n", "center": [math.nan, 0, 0], "size": [1, 1, 1],
                       "expect": "free"}),
        lambda: m.add({"id": True, "center": [0, 0, 0], "size": [1, 1, 1], "expect": "free"}),
        lambda: m.update("slot-3", size=[0, 1, 1]),
        lambda: m.update("slot-3", expect="sideways"),
        lambda: m.update("slot-3", yaw=math.inf),
        lambda: m.update(7, id="slot-3"),
        lambda: setattr(m, "search_region", [0, 0, 0, -1, 1, 1]),
        lambda: setattr(m, "regions", [*m.regions, m.regions[0]]),
    ]
    for edit in bad_edits:
        with pytest.raises(ValueError) as ei:  # pydantic's ValidationError, several lines
            edit()
        check_error(ei.value, one_line=False)
        assert m.model_dump() == before


# ============================================================================================
# 8. MCAP recordings
# ============================================================================================


def _recording(path: Path, compression: str) -> bytes:
    from octodiff.common.keys import RobotKeys

    rk = RobotKeys("f", "r")
    with RecordingWriter(path, compression=compression, chunk_size=600) as w:
        for i in range(6):
            key, schema = [(rk.cloud, "octodiff.PointCloud"), (rk.tf, "octodiff.TFMessage"),
                           (rk.depth, "octodiff.DepthImage")][i % 3]
            w.write(key, example(schema), 1_000_000_000 + i * 50_000_000)
    return path.read_bytes()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    tmp = tmp_path_factory.mktemp("mcap")
    return {c: _recording(tmp / f"{c}.mcap", c) for c in ("zstd", "lz4", "none")}


def _read_all(path: Path) -> int:
    """Open, summarise and decode a whole recording: RecordingFormatError / DecodeError only."""
    try:
        with RecordingReader(path) as r:
            r.keys()
            r.count()
            n = 0
            for _key, _ns, _msg in r.decoded():
                n += 1
            return n
    except (RecordingFormatError, DecodeError) as e:
        check_error(e)
        return -1


def test_recording_seeds_are_valid(recordings: dict[str, bytes], tmp_path: Path) -> None:
    for name, data in recordings.items():
        ops = [op for _, op, _ in mcap_records(data)]
        assert ops.count(0x06) >= 2, name  # several chunks
        assert _read_all(write_file(tmp_path / f"{name}.mcap", data)) == 6


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@FUZZ_FILES
@given(data=st.data())
def test_recording_mutations(recordings: dict[str, bytes], compression: str, tmp_path: Path,
                             data: st.DataObject) -> None:
    src = recordings[compression]
    # mutate anywhere, the summary at the end included
    mutated = data.draw(mutations(src, head=len(src)))
    with peak_bytes() as peak:
        _read_all(write_file(tmp_path / "m.mcap", mutated))
    assert peak[0] < 32 * MB


def test_recording_every_truncation(recordings: dict[str, bytes], tmp_path: Path) -> None:
    src = recordings["zstd"]
    for cut in every_cut(len(src), most=400):
        p = write_file(tmp_path / "t.mcap", src[:cut])
        with pytest.raises(RecordingFormatError) as ei:
            RecordingReader(p)
        check_error(ei.value, str(p))


def _patched(src: bytes, at: int, fmt: str, value: int) -> bytes:
    b = bytearray(src)
    struct.pack_into(fmt, b, at, value)
    return bytes(b)


def _first(src: bytes, opcode: int) -> tuple[int, int]:
    return next((pos, length) for pos, op, length in mcap_records(src) if op == opcode)


def _hostile_recordings(src: bytes) -> dict[str, tuple[bytes, str]]:
    chunk, _ = _first(src, 0x06)
    body = chunk + 9
    name_len = struct.unpack_from("<I", src, body + 28)[0]
    data_len_at = body + 32 + name_len
    stats, _ = _first(src, 0x0B)
    index, _ = _first(src, 0x08)
    header, _ = _first(src, 0x01)
    channel = [pos for pos, op, _ in mcap_records(src) if op == 0x04][-1]  # in the summary
    schema = [pos for pos, op, _ in mcap_records(src) if op == 0x03][-1]
    # a chunk whose zstd frame says it inflates to 2 GB (zstandard allocates what a frame
    # declares, whatever limit it is given): rebuilt in place, same record length
    frame = zstandard.ZstdCompressor(write_content_size=True).compressobj(size=2**31)
    bomb = frame.compress(b"a" * 100) + frame.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
    old_data_len = struct.unpack_from("<Q", src, data_len_at)[0]
    pad = old_data_len - len(bomb)
    bomb_src = _patched(src, data_len_at, "<Q", len(bomb))
    bomb_src = (bomb_src[:data_len_at + 8] + bomb + bytes(pad)
                + bomb_src[data_len_at + 8 + old_data_len:])
    return {
        "record claims 2 GB": (_patched(src, header + 1, "<Q", 2**31), "claims 2147483648"),
        "record claims 2^64": (_patched(src, header + 1, "<Q", 2**64 - 1), "claims"),
        "topic claims 4 GB": (_patched(src, channel + 9 + 4, "<I", 2**32 - 1), "claims"),
        "schema name claims 4 GB": (_patched(src, schema + 9 + 2, "<I", 2**32 - 1), "claims"),
        "chunk claims 2 GB inflated": (_patched(src, body + 16, "<Q", 2**31),
                                       "2147483648 bytes uncompressed"),
        "chunk data claims 2 GB": (_patched(src, data_len_at, "<Q", 2**31), "claims"),
        "zstd frame declares 2 GB": (bomb_src, "declares 2147483648"),
        "chunk name claims 4 GB": (_patched(src, body + 28, "<I", 2**32 - 1), "compression"),
        "unknown compression": (src[:body + 32] + b"zzzz" + src[body + 36:], "compression"),
        "chunk index points elsewhere": (_patched(src, index + 9 + 16, "<Q", header),
                                         "no chunk starts"),
        "statistics name an unknown channel": (
            _patched(src, stats + 9 + 8 + 2 + 4 * 4 + 16 + 4, "<H", 999), "corrupt MCAP"),
        "cut in the footer": (src[:-30], "truncated"),
        "not MCAP": (b"\x89MCAX0\r\n" + src[8:], "not an MCAP file"),
    }


RECORDING_CLAIMS = ["record claims 2 GB", "record claims 2^64", "topic claims 4 GB",
                    "schema name claims 4 GB", "chunk claims 2 GB inflated",
                    "chunk data claims 2 GB", "zstd frame declares 2 GB",
                    "chunk name claims 4 GB", "unknown compression",
                    "chunk index points elsewhere", "statistics name an unknown channel",
                    "cut in the footer", "not MCAP"]


@pytest.mark.parametrize("case", RECORDING_CLAIMS)
def test_recording_absurd_claims(recordings: dict[str, bytes], tmp_path: Path,
                                 case: str) -> None:
    data, fragment = _hostile_recordings(recordings["zstd"])[case]
    p = write_file(tmp_path / "claim.mcap", data)
    with peak_bytes() as peak, pytest.raises(RecordingFormatError) as ei:
        with RecordingReader(p) as r:
            list(r.messages())
    check_error(ei.value, str(p), fragment)
    assert peak[0] < 16 * MB


def test_recording_of_hostile_payloads_reports_the_key(tmp_path: Path) -> None:
    """A well-formed recording of malformed wire bytes: reading is fine, decoding names the
    key and stamp of the bad message."""
    from octodiff.common.keys import RobotKeys

    p = tmp_path / "payloads.mcap"
    rk = RobotKeys("f", "r")
    good = encode(example("octodiff.PointCloud"))
    with RecordingWriter(p) as w:
        w.write(rk.cloud, good, 1)
        w.write(rk.cloud, pack_fields("octodiff.PointCloud", 1, {"stamp": math.nan}), 2)
    with RecordingReader(p) as r:
        assert [m.data for m in r.messages()][0] == good
        with pytest.raises(DecodeError) as ei:
            list(r.decoded())
        check_error(ei.value, rk.cloud, "@ 2 ns")
