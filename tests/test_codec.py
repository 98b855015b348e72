"""Wire codec: round trips, sizes, and hostile input (only DecodeError, bounded, fast)."""

from __future__ import annotations

import math
import time
import tracemalloc
from enum import StrEnum
from typing import Annotated, Any, ClassVar

import msgpack
import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BeforeValidator, ValidationError

from octodiff.common import codec, messages
from octodiff.common.camera import Intrinsics
from octodiff.common.codec import (
    MAX_DEPTH,
    MAX_ITEMS,
    ZENOH_ENCODING,
    ArraySpec,
    DecodeError,
    EncodeError,
    Message,
    decode,
    encode,
    get_message_type,
    message_types,
    peek_schema,
)
from octodiff.common.frames import Transform
from octodiff.common.messages import ColorImage, DepthImage, PointCloud, RobotPose, TFMessage

K = Intrinsics.kinect_vga()
RNG = np.random.default_rng(7)


class Kind(StrEnum):
    EXCEEDING = "exceeding"
    MISSING = "missing"


class _Finite(Message):
    """Test-only: a float array that must be finite, an enum, a nested optional array."""

    SCHEMA: ClassVar[str] = "test.Finite"
    VERSION: ClassVar[int] = 3
    values: Annotated[npt.NDArray[np.float64], ArraySpec("<f8", (None,), finite=True)]
    kind: Annotated[Kind, BeforeValidator(Kind)] = Kind.MISSING
    ids: tuple[int, ...] = ()


def examples() -> dict[str, Message]:
    depth = RNG.integers(0, 65535, (480, 640), dtype=np.uint16)
    pts = RNG.normal(size=(1000, 3)).astype(np.float32)
    pts[::7] = np.nan  # organised-cloud holes travel bit for bit
    pts[3, 1] = np.inf
    tfs = (
        Transform.from_xyz_rpy("world", "base", 1.25, (1.0, 2.0, 0.0), (0.0, 0.0, 0.3)),
        Transform.from_xyz_rpy("base", "camera", 1.25, (0.1, 0.0, 1.3), (0.2, -0.1, 1.0)),
    )
    return {
        DepthImage.SCHEMA: DepthImage(stamp=12.5, frame_id="camera", depth=depth,
                                      depth_scale=1000.0, intrinsics=K),
        ColorImage.SCHEMA: ColorImage(
            stamp=12.5, frame_id="camera",
            image=RNG.integers(0, 255, (480, 640, 3), dtype=np.uint8), intrinsics=K),
        PointCloud.SCHEMA: PointCloud(
            stamp=3.0, frame_id="lidar", points=pts,
            colors=RNG.integers(0, 255, (1000, 3), dtype=np.uint8),
            sensor_origin=(0.0, 0.1, 1.2)),
        TFMessage.SCHEMA: TFMessage(transforms=tfs, static=False),
        RobotPose.SCHEMA: RobotPose(stamp=12.5, robot="r2", xyz=(1.0, -2.0, 0.0), yaw=0.5),
    }


def small_message() -> bytes:
    return encode(PointCloud(stamp=1.0, frame_id="c",
                             points=np.arange(12, dtype=np.float32).reshape(4, 3)))


def envelope(schema: str = "octodiff.PointCloud", version: int = 1, **fields: Any) -> bytes:
    body: dict[str, Any] = {"schema": schema, "version": version}
    body.update(fields)
    return msgpack.packb(body, use_bin_type=True)


def nd(dtype: str, shape: list[int], data: bytes) -> dict[str, Any]:
    return {"__nd__": True, "dtype": dtype, "shape": shape, "data": data}


def pc_fields(**over: Any) -> dict[str, Any]:
    f: dict[str, Any] = {"stamp": 1.0, "frame_id": "c",
                         "points": nd("<f4", [2, 3], np.zeros(6, np.float32).tobytes())}
    f.update(over)
    return f


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


def test_every_message_type_round_trips() -> None:
    ex = examples()
    ours = {n for n, c in message_types().items() if c.__module__ == messages.__name__}
    assert ours == set(ex), "add an example for every message type of messages.py"
    for name, msg in ex.items():
        data = encode(msg)
        back = decode(data, type(msg))
        assert type(back) is type(msg)
        assert back == msg
        assert peek_schema(data) == (name, type(msg).VERSION)
        assert get_message_type(name) is type(msg)
        for field in type(msg).model_fields:
            a, b = getattr(msg, field), getattr(back, field)
            if isinstance(a, np.ndarray):
                assert b.dtype == a.dtype and b.shape == a.shape
                assert b.tobytes() == a.tobytes()  # bit-identical, NaN payloads included
                assert b.flags.writeable and b.flags.c_contiguous


def test_vga_depth_is_raw_bytes_not_lists() -> None:
    msg = examples()[DepthImage.SCHEMA]
    data = encode(msg)
    assert 640 * 480 * 2 < len(data) < 640 * 480 * 2 + 1000  # ~614 KB
    raw = msgpack.unpackb(data)
    assert raw["schema"] == "octodiff.DepthImage" and raw["version"] == 1
    assert list(raw)[:2] == ["schema", "version"]
    assert raw["depth"]["dtype"] == "<u2" and raw["depth"]["shape"] == [480, 640]
    assert isinstance(raw["depth"]["data"], bytes)
    assert ZENOH_ENCODING == "application/msgpack"


def test_python_side_conversion_and_equality() -> None:
    big_endian = np.arange(6, dtype=">f4").reshape(2, 3)
    pc = PointCloud(stamp=0.0, frame_id="c", points=big_endian)
    assert pc.points.dtype == np.dtype("<f4") and pc.points.dtype.str == "<f4"
    np.testing.assert_array_equal(pc.points, big_endian)
    from_list = PointCloud(stamp=0.0, frame_id="c", points=[[1, 2, 3]])
    assert from_list.points.dtype == np.float32
    assert decode(encode(pc)) == pc
    assert pc != from_list
    with pytest.raises(ValidationError, match="dtype"):
        PointCloud(stamp=0.0, frame_id="c", points=np.zeros((2, 3)))  # float64
    with pytest.raises(ValidationError, match="dimension 1 must be 3"):
        PointCloud(stamp=0.0, frame_id="c", points=np.zeros((2, 4), np.float32))
    with pytest.raises(ValidationError, match="dimension N"):
        PointCloud(stamp=0.0, frame_id="c", points=np.zeros((2, 3), np.float32),
                   colors=np.zeros((3, 3), np.uint8))
    with pytest.raises(ValidationError, match="intrinsics say"):
        DepthImage(stamp=0.0, frame_id="c", depth=np.zeros((10, 10), np.uint16), intrinsics=K)
    with pytest.raises(ValidationError, match="channels"):
        ColorImage(stamp=0.0, frame_id="c", encoding="rgba8",
                   image=np.zeros((2, 2, 3), np.uint8))


def test_enum_field_and_json_form() -> None:
    m = _Finite(values=np.array([1.0, -2.5]), kind=Kind.EXCEEDING, ids=(1, 2))
    back = decode(encode(m), _Finite)
    assert back == m and back.kind is Kind.EXCEEDING
    assert type(m).model_validate_json(m.model_dump_json()) == m


def test_depth_metres() -> None:
    d = np.array([[0, 1000], [1500, 65535]], np.uint16)
    k = Intrinsics(width=2, height=2, fx=1, fy=1, cx=0.5, cy=0.5)
    z = DepthImage(stamp=0, frame_id="c", depth=d, intrinsics=k).metres()
    assert math.isnan(z[0, 0]) and z[0, 1] == 1.0 and z[1, 0] == 1.5


# --------------------------------------------------------------------------------------------
# Validation errors, one by one
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (envelope("octodiff.Nope"), "unknown schema 'octodiff.Nope'"),
        (envelope(version=2, **pc_fields()), "version 2 not supported"),
        (envelope(version=True, **pc_fields()), "integer 'version'"),
        (msgpack.packb({"version": 1}), "no 'schema'"),
        (msgpack.packb([1, 2]), "msgpack map"),
        (envelope(**pc_fields(stamp="1.5")), "stamp"),
        (envelope(**pc_fields(stamp=True)), "stamp"),
        (envelope(**pc_fields(frame_id=5)), "frame_id"),
        (envelope(**pc_fields(frame_id="")), "frame_id"),
        (envelope(**pc_fields(extra=1)), "extra"),
        (envelope(stamp=1.0, frame_id="c"), "points"),
        (envelope(**pc_fields(points=[[0.0, 0.0, 0.0]])), "expected an encoded array"),
        (envelope(**pc_fields(points=nd("<f8", [2, 3], bytes(48)))), "dtype <f8 not allowed"),
        (envelope(**pc_fields(points=nd(">f4", [2, 3], bytes(24)))), "little-endian"),
        (envelope(**pc_fields(points=nd("|O", [2, 3], bytes(48)))), "little-endian"),
        (envelope(**pc_fields(points=nd("<f4", [2, 3], bytes(20)))), "need 24"),
        (envelope(**pc_fields(points=nd("<f4", [2, 3], bytes(28)))), "is 28 bytes"),
        (envelope(**pc_fields(points=nd("<f4", [2, 4], bytes(32)))), "dimension 1 must be 3"),
        (envelope(**pc_fields(points=nd("<f4", [-2, 3], bytes(0)))), "non-negative"),
        (envelope(**pc_fields(points=nd("<f4", [True, 3], bytes(12)))), "non-negative ints"),
        (envelope(**pc_fields(points=nd("<f4", [1] * 9, bytes(4)))), "at most 8"),
        (envelope(**pc_fields(points={"__nd__": True, "dtype": "<f4"})), "must have keys"),
        (envelope(**pc_fields(points=nd("<f4", [2, 3], "abc"))), "base64"),
        (envelope(**pc_fields(sensor_origin=[0.0, float("nan"), 0.0])), "finite"),
        (envelope(**pc_fields(sensor_origin=(0.0, 0.0))), "sensor_origin"),
        (envelope("octodiff.TFMessage", transforms=[]), "transforms"),
        (envelope("octodiff.TFMessage", transforms=[{"parent": "a", "child": "b",
                                                     "stamp": float("inf")}]), "not finite"),
        (envelope("octodiff.TFMessage", transforms=[{"parent": "a", "child": "b",
                                                     "rotation": [0, 0, 0, 0]}]), "quaternion"),
        (envelope("test.Finite", 3, values=nd("<f8", [2], np.array([1, np.nan]).tobytes())),
         "non-finite"),
        (envelope("test.Finite", 3, values=nd("<f8", [0], b""), kind="sideways"), "kind"),
        (b"", "empty"),
        (b"\xc1", "malformed"),
        (small_message() + b"\x00", "trailing"),
        (msgpack.packb({"schema": "octodiff.PointCloud", "version": 1,
                        "x": msgpack.ExtType(5, b"ab")}), "malformed"),
        (msgpack.packb({"schema": b"\xff"}), "schema"),
        (b"\x81\xa6schema\xa2\xff\xfe", "UTF-8"),
    ],
)
def test_decode_rejects_with_reason(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError, match=None) as ei:
        decode(data)
    assert reason in str(ei.value), str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_wrong_expected_schema() -> None:
    with pytest.raises(DecodeError, match="expected octodiff.DepthImage, got octodiff.PointCloud"):
        decode(small_message(), DepthImage)
    assert isinstance(decode(small_message(), Message), PointCloud)


def test_nan_allowed_only_where_declared() -> None:
    pts = np.full((2, 3), np.nan, np.float32)
    assert np.isnan(decode(encode(PointCloud(stamp=0, frame_id="c", points=pts))).points).all()
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValidationError, match="finite"):
            DepthImage(stamp=bad, frame_id="c", depth=np.zeros((2, 2), np.uint16),
                       intrinsics=Intrinsics(width=2, height=2, fx=1, fy=1, cx=1, cy=1))
    with pytest.raises(ValidationError, match=r"intrinsics\.cx is not finite"):
        DepthImage(stamp=0, frame_id="c", depth=np.zeros((2, 2), np.uint16),
                   intrinsics=Intrinsics(width=2, height=2, fx=1, fy=1, cx=math.nan, cy=1))


def test_oversize_refused_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    data = encode(examples()[DepthImage.SCHEMA])

    def boom(*a: Any, **k: Any) -> Any:
        raise AssertionError("parsed an oversize message")

    monkeypatch.setattr(codec.msgpack, "unpackb", boom)
    monkeypatch.setattr(codec.msgpack, "Unpacker", boom)
    with pytest.raises(DecodeError, match="more than the limit 100000"):
        decode(data, max_bytes=100_000)
    with pytest.raises(DecodeError, match="more than the limit"):
        peek_schema(data, max_bytes=100_000)
    with pytest.raises(EncodeError, match="more than the limit"):
        encode(examples()[DepthImage.SCHEMA], max_bytes=100_000)


def test_huge_claims_are_cheap() -> None:
    """Headers claiming gigabytes: refused without allocating them."""
    cases = [
        envelope(**pc_fields(points=nd("<f4", [2**40, 3], bytes(24)))),  # array header
        envelope(**pc_fields(points=nd("<f4", [2**62, 2**62], bytes(0)))),
        b"\x81\xdb\xff\xff\xff\xff" + b"a" * 100,  # str of 4 GB
        b"\x81\xa6schema\xc6\x7f\xff\xff\xff" + b"a" * 10,  # bin of 2 GB
        b"\xdd\xff\xff\xff\xff" + b"\xc0" * 10,  # array of 4 G elements
        b"\xdf\xff\xff\xff\xff" + b"\xc0" * 10,  # map of 4 G entries
    ]
    tracemalloc.start()
    try:
        for data in cases:
            t = time.perf_counter()
            with pytest.raises(DecodeError):
                decode(data)
            assert time.perf_counter() - t < 0.5
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000


def test_huge_string_and_many_items() -> None:
    with pytest.raises(DecodeError, match="malformed"):
        decode(envelope(**pc_fields(frame_id="x" * (2 << 20))))
    with pytest.raises(DecodeError, match=f"more than {MAX_ITEMS}"):
        decode(envelope(**pc_fields(junk=[[None] * 1000] * (MAX_ITEMS // 1000 + 1))))
    with pytest.raises(DecodeError):
        decode(envelope(**pc_fields(junk=[None] * (MAX_ITEMS + 1))))


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 200, 5000, 100_000])
def test_deep_nesting(depth: int) -> None:
    inner = b"\x91" * depth + b"\xc0"  # [[[...[nil]...]]]
    head = envelope(**pc_fields())
    assert head[0] == 0x85
    data = b"\x86" + head[1:] + b"\xa4junk" + inner  # a 6th map entry holding the nest
    with pytest.raises(DecodeError, match="nested"):
        decode(data)


def test_registry_rules() -> None:
    with pytest.raises(TypeError, match="already registered"):
        class Dup(Message):  # noqa: F841
            SCHEMA: ClassVar[str] = "octodiff.DepthImage"

    with pytest.raises(TypeError, match="reserved"):
        class Bad(Message):  # noqa: F841
            SCHEMA: ClassVar[str] = "test.Bad"
            version: int = 1

    with pytest.raises(TypeError, match="dotted identifier"):
        class Bad2(Message):  # noqa: F841
            SCHEMA: ClassVar[str] = "test/bad"

    class Abstract(Message):
        stamp: float = 0.0

    with pytest.raises(EncodeError, match="not a registered"):
        encode(Abstract())
    with pytest.raises(TypeError):
        decode("not bytes")  # type: ignore[call-overload]


# --------------------------------------------------------------------------------------------
# Hostile input, generated
# --------------------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=1000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def _decode_or_reject(data: bytes) -> None:
    try:
        out = decode(data)
    except DecodeError:
        return
    assert isinstance(out, Message)


@FUZZ
@given(st.binary(max_size=2048))
def test_random_bytes(data: bytes) -> None:
    _decode_or_reject(data)


@FUZZ
@given(st.data())
def test_truncated_and_mutated(data: st.DataObject) -> None:
    src = data.draw(st.sampled_from([small_message(), encode(examples()[TFMessage.SCHEMA])]))
    cut = data.draw(st.integers(0, len(src) - 1))
    with pytest.raises(DecodeError):
        decode(src[:cut])
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(src) - 1), st.integers(0, 255)),
                               min_size=1, max_size=4))
    b = bytearray(src)
    for i, v in flips:
        b[i] = v
    _decode_or_reject(bytes(b))


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True) | st.text(max_size=20) | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=5),
    max_leaves=40,
)


@FUZZ
@given(
    schema=st.sampled_from([*message_types(), "octodiff.Nope", ""]),
    version=st.one_of(st.just(1), st.integers(-3, 5), st.text(max_size=3)),
    fields=st.dictionaries(
        st.sampled_from(["stamp", "frame_id", "depth", "points", "colors", "transforms",
                         "intrinsics", "image", "encoding", "static", "depth_scale", "x"]),
        _json | st.builds(nd, st.sampled_from(["<u2", "<f4", "|u1", "<f8", "x"]),
                          st.lists(st.integers(-1, 2**33), max_size=3),
                          st.binary(max_size=64)),
        max_size=6),
)
def test_structured_garbage(schema: str, version: Any, fields: dict[str, Any]) -> None:
    body = {"schema": schema, "version": version, **fields}
    _decode_or_reject(msgpack.packb(body, use_bin_type=True))


@FUZZ
@given(st.text(max_size=300), st.integers(0, 5))
def test_peek_schema_never_crashes(text: str, version: int) -> None:
    data = msgpack.packb({"schema": text, "version": version})
    assert peek_schema(data) == (text, version)
    with pytest.raises(DecodeError):
        peek_schema(data[: len(data) // 2] if len(data) > 2 else b"\xc1")
