"""Shared pieces of the hostile-input tests (``test_hostile_input.py``).

* one hypothesis profile (:data:`FUZZ`): derandomized, small inputs, a deadline;
* byte mutations of a valid input (:func:`mutations`): truncations, bit flips, overwrites,
  deletions and insertions, biased towards the header bytes where lengths and counts live;
* a valid example of every registered wire message type (:func:`example`): hand-made where
  fields depend on each other, synthesized from the model's annotations otherwise, so a new
  message type is covered as soon as its module is imported;
* hand-built files (PNG chunks, PCD / PLY headers) and a walker over MCAP's top-level records;
* the checks every rejection must pass: :func:`check_error` (an informative, bounded,
  printable message) and :func:`peak_bytes` (tracemalloc peak of a call).
"""

from __future__ import annotations

import importlib
import math
import pkgutil
import struct
import tracemalloc
import types
import typing
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import msgpack
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from octodiff.common.camera import Intrinsics
from octodiff.common.codec import ArraySpec, Message, encode, message_types

#: The profile of every generated test: the same examples on every run, no example database.
FUZZ = settings(max_examples=60, deadline=5000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
#: For inputs that cost a file write plus an external decoder per example.
FUZZ_FILES = settings(FUZZ, max_examples=40)
#: For the tests run once per registered message type (17 types: ~700 examples each).
FUZZ_PER_TYPE = settings(FUZZ, max_examples=40)

#: Longest acceptable error message: one log line, whatever the input claimed.
MAX_MESSAGE = 1200


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------


def check_error(e: BaseException, *fragments: str, one_line: bool = True) -> str:
    """``e``'s message is non-empty, bounded, printable (no raw control bytes from the input;
    one line unless ``one_line=False``) and contains every fragment (case-insensitive);
    returns it."""
    text = str(e)
    assert text.strip(), f"{type(e).__name__} without a message"
    assert len(text) <= MAX_MESSAGE, f"{len(text)}-char message: {text[:200]}..."
    shown = text if one_line else text.replace("\n", " ")
    assert shown.isprintable(), f"unprintable message: {text[:300]!r}"
    for f in fragments:
        assert f.lower() in text.lower(), f"{f!r} not in {text!r}"
    return text


@contextmanager
def peak_bytes() -> Iterator[list[int]]:
    """``with peak_bytes() as peak:`` ... ``peak[0]`` is the tracemalloc peak of the block
    (Python and numpy allocations, which is where a decoder sizing a buffer from a header
    would allocate)."""
    out = [0]
    tracemalloc.start()
    try:
        yield out
    finally:
        out[0] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()


# --------------------------------------------------------------------------------------------
# Byte mutations
# --------------------------------------------------------------------------------------------


def _flip(src: bytes, flips: list[tuple[int, int]]) -> bytes:
    b = bytearray(src)
    for i, bit in flips:
        b[i] ^= 1 << bit
    return bytes(b)


def _overwrite(src: bytes, at: int, data: bytes) -> bytes:
    return src[:at] + data + src[at + len(data):]


def mutations(src: bytes, head: int = 256) -> st.SearchStrategy[bytes]:
    """Corruptions of ``src``: a truncation, 1-8 bit flips, an overwrite with random bytes, a
    deleted or inserted run. Half the positions fall in the first ``head`` bytes (headers,
    lengths, counts)."""
    n = len(src)
    pos = st.integers(0, n - 1) | st.integers(0, min(head, n) - 1)
    return st.one_of(
        pos.map(lambda i: src[:i]),
        st.lists(st.tuples(pos, st.integers(0, 7)), min_size=1, max_size=8).map(
            lambda fl: _flip(src, fl)),
        st.tuples(pos, st.binary(min_size=1, max_size=16)).map(
            lambda a: _overwrite(src, a[0], a[1])),
        st.tuples(pos, st.integers(1, 64)).map(lambda a: src[:a[0]] + src[a[0] + a[1]:]),
        st.tuples(pos, st.binary(min_size=1, max_size=32)).map(
            lambda a: src[:a[0]] + a[1] + src[a[0]:]),
    )


def every_cut(n: int, most: int = 3000) -> list[int]:
    """Truncation lengths 0..n-1: all of them, or the first ones and an even spread."""
    if n <= most:
        return list(range(n))
    head = min(512, most // 2)
    return sorted({*range(head), *np.linspace(head, n - 1, most - head).astype(int).tolist()})


def deep_array(depth: int) -> bytes:
    """msgpack of ``depth`` nested one-element arrays around nil."""
    return b"\x91" * depth + b"\xc0"


def deep_map(depth: int) -> bytes:
    """msgpack of ``depth`` nested one-entry maps ``{"k": {...}}`` around nil."""
    return b"\x81\xa1k" * depth + b"\xc0"


def pack_fields(schema: str, version: Any, fields: dict[str, Any],
                raw_tail: dict[str, bytes] | None = None) -> bytes:
    """A message envelope with ``fields``, plus fields whose values are raw msgpack bytes
    (nesting too deep for msgpack's own packer)."""
    body: dict[str, Any] = {"schema": schema, "version": version, **fields}
    tail = raw_tail or {}
    n = len(body) + len(tail)
    head = b"\xde" + struct.pack(">H", n)  # map16 header
    out = head + b"".join(msgpack.packb(k) + msgpack.packb(v, use_bin_type=True)
                          for k, v in body.items())
    return out + b"".join(msgpack.packb(k) + v for k, v in tail.items())


# --------------------------------------------------------------------------------------------
# Wire message examples
# --------------------------------------------------------------------------------------------

MESSAGE_PACKAGES = ("octodiff.common", "octodiff.services", "octodiff.sim_feeds")


def import_message_modules() -> dict[str, str]:
    """Import every module of the packages that define wire messages, so that
    ``message_types()`` holds all of them; returns the modules that failed, with why."""
    failed: dict[str, str] = {}
    for pkg_name in MESSAGE_PACKAGES:
        pkg = importlib.import_module(pkg_name)
        for info in pkgutil.iter_modules(pkg.__path__, pkg_name + "."):
            try:
                importlib.import_module(info.name)
            except Exception as e:  # reported by a test; the others still run
                failed[info.name] = f"{type(e).__name__}: {e}"
    return failed


IMPORT_FAILURES = import_message_modules()


def project_schemas() -> list[str]:
    """The registered schema names of the project's own message types (test modules may
    register test-only types; those are theirs)."""
    return sorted(n for n, c in message_types().items() if c.__module__.startswith("octodiff."))


class CannotSynthesize(TypeError):
    pass


def _array(spec: ArraySpec) -> np.ndarray:
    dt = spec.dtypes()[0]
    shape = (2,) if spec.shape is None else tuple(
        d if isinstance(d, int) else 2 if isinstance(d, str) else 3 for d in spec.shape)
    return np.arange(math.prod(shape)).astype(dt).reshape(shape)


def _value(ann: Any, meta: list[Any]) -> Any:
    """A valid value for annotation ``ann`` (with field metadata ``meta``)."""
    origin = get_origin(ann)
    if origin is Annotated:
        base, *extra = get_args(ann)
        return _value(base, [*meta, *extra])
    for m in meta:
        if isinstance(m, ArraySpec):
            return _array(m)
    if origin in (Union, types.UnionType):
        choices = [a for a in get_args(ann) if a is not type(None)]
        for a in choices:
            try:
                return _value(a, meta)
            except CannotSynthesize:
                continue
        return None
    if origin is Literal:
        return get_args(ann)[0]
    if origin is tuple:
        args = get_args(ann)
        if len(args) == 2 and args[1] is Ellipsis:
            return (_value(args[0], []),)
        return tuple(_value(a, []) for a in args)
    if origin in (list, typing.List):  # noqa: UP006 - both spellings occur
        return [_value(get_args(ann)[0], [])]
    if origin in (dict, typing.Dict):  # noqa: UP006
        return {"k": _value(get_args(ann)[1], [])}
    if ann is Any:
        return 1.5
    if ann is bool:
        return False
    if ann is int:
        return 1
    if ann is float:
        return 1.0  # satisfies gt=0, ge=0 and le=1 alike
    if ann is str:
        return "a"
    if ann is bytes:
        return b"\x00\x01"
    if isinstance(ann, type) and issubclass(ann, Enum):
        return next(iter(ann))
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return _model_fields(ann)
    raise CannotSynthesize(f"no value for {ann!r}")


def _model_fields(cls: type[BaseModel]) -> dict[str, Any]:
    out = {}
    for name, f in cls.model_fields.items():
        if f.is_required():
            out[name] = _value(f.annotation, list(f.metadata))
    return out


def synthesize(cls: type[Message]) -> Message:
    """A valid instance of ``cls`` built from its annotations (required fields only)."""
    return cls.model_validate(_model_fields(cls))


def _map_delta() -> Message:
    from octodiff.common.map_delta import make_delta
    from octodiff.common.occupancy_map import OccupancyMap

    m = OccupancyMap(0.1)
    m.insert_point_cloud(np.array([[0.45, 0.05, 0.05], [0.45, 0.15, 0.05]]), [0.0, 0.0, 0.0])
    return make_delta(m, m.take_changed_blocks(), seq=3, stamp=2.5, scans=1)


def _snapshot() -> Message:
    from octodiff.common.map_messages import MapSnapshot

    return MapSnapshot(stamp=1.0, resolution=0.1, seq=2, scans=1, leaves=5,
                       bbox=(0.0, 0.0, 0.0, 1.0, 1.0, 1.0), bt=small_tree_files()["bt"])


def _change_reports() -> Message:
    from octodiff.common.change_messages import ChangeReports, WireChangeReport
    from octodiff.common.change_report import ChangeKind

    r = WireChangeReport(kind=ChangeKind("missing"), center=(0.5, 0.5, 0.5), volume=0.002,
                         bbox_min=(0.4, 0.4, 0.4), bbox_max=(0.6, 0.6, 0.6), cells=16,
                         confidence=0.75, region="slot-1", source="r1", stamp=3.0)
    return ChangeReports(stamp=3.0, source="r1", map_seq=4, scans=2, cycle=1, changes=(r,))


def _cells() -> Message:
    from octodiff.common.change_messages import InconsistentCellsMessage

    f8 = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    return InconsistentCellsMessage(
        stamp=1.0, source="r1", mode="regions", map_seq=1, scans=1, resolution=0.1,
        box_min=f8, box_max=f8 + 0.1, kind=np.array([1, 2], np.int8),
        confidence=np.array([0.5, 0.9], np.float32), ratio=np.array([0.1, 0.2], np.float32),
        region=np.array([0, -1], np.int32), volume=np.array([0.001, 0.001]),
        cells=np.array([1, 1], np.int64), region_ids=("a",))


def _sensor_examples() -> dict[str, Callable[[], Message]]:
    from octodiff.common.frames import Transform
    from octodiff.common.map_messages import PosedDepth
    from octodiff.common.messages import ColorImage, DepthImage, PointCloud, TFMessage

    k = Intrinsics(width=5, height=4, fx=4.0, fy=4.0, cx=2.0, cy=1.5)
    depth = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 100)
    return {
        DepthImage.SCHEMA: lambda: DepthImage(stamp=1.5, frame_id="camera", depth=depth,
                                              depth_scale=1000.0, intrinsics=k),
        ColorImage.SCHEMA: lambda: ColorImage(
            stamp=1.5, frame_id="camera", encoding="rgb8", intrinsics=k,
            image=np.arange(60, dtype=np.uint8).reshape(4, 5, 3)),
        PointCloud.SCHEMA: lambda: PointCloud(
            stamp=2.0, frame_id="lidar", points=np.arange(12, dtype=np.float32).reshape(4, 3),
            colors=np.arange(12, dtype=np.uint8).reshape(4, 3), sensor_origin=(0.0, 0.5, 1.0)),
        TFMessage.SCHEMA: lambda: TFMessage(transforms=(
            Transform.from_xyz_rpy("world", "base", 1.0, (1.0, 2.0, 0.0), (0.0, 0.0, 0.3)),
        )),
        PosedDepth.SCHEMA: lambda: PosedDepth(stamp=1.5, depth=depth, intrinsics=k,
                                              pose=np.eye(4), seq=2),
    }


def hand_made_examples() -> dict[str, Callable[[], Message]]:
    """Examples of the types whose fields depend on each other (shapes vs intrinsics, leaf
    depths, real ``.bt`` bytes); every other type is synthesized."""
    out = _sensor_examples()
    out.update({"octodiff.MapDelta": _map_delta, "octodiff.MapSnapshot": _snapshot,
                "octodiff.ChangeReports": _change_reports,
                "octodiff.InconsistentCells": _cells})
    return out


_EXAMPLES: dict[str, Message] = {}


def example(schema: str) -> Message:
    """A valid message of type ``schema`` (cached)."""
    if schema not in _EXAMPLES:
        made = hand_made_examples().get(schema)
        _EXAMPLES[schema] = made() if made is not None else synthesize(message_types()[schema])
    return _EXAMPLES[schema]


def raw_fields(msg: Message) -> dict[str, Any]:
    """The encoded message as plain msgpack values, without the envelope."""
    raw = msgpack.unpackb(encode(msg), raw=False)
    return {k: v for k, v in raw.items() if k not in ("schema", "version")}


def float_paths(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths (keys / indices) of every float scalar in a raw message (arrays skipped)."""
    if isinstance(value, float):
        yield path
    elif isinstance(value, dict) and not value.get("__nd__"):
        for k, v in value.items():
            yield from float_paths(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from float_paths(v, (*path, i))


def set_path(value: Any, path: tuple[Any, ...], new: Any) -> Any:
    """A copy of ``value`` with the item at ``path`` replaced."""
    if not path:
        return new
    head, *rest = path
    if isinstance(value, dict):
        return {**value, head: set_path(value[head], tuple(rest), new)}
    out = list(value)
    out[head] = set_path(out[head], tuple(rest), new)
    return out


def array_fields(raw: dict[str, Any]) -> list[str]:
    return [k for k, v in raw.items() if isinstance(v, dict) and v.get("__nd__") is True]


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bytes(width: int, height: int, *, bit_depth: int = 16, colour_type: int = 0,
              idat: bytes | None = None, rows: np.ndarray | None = None) -> bytes:
    """A PNG: IHDR as given; IDAT from ``rows`` (filter byte 0 per row, big-endian samples)
    unless ``idat`` is given."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    if idat is None:
        assert rows is not None
        raw = b"".join(b"\x00" + r.astype(">u2").tobytes() for r in rows)
        idat = zlib.compress(raw)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat)
            + png_chunk(b"IEND", b""))


def zero_rows_deflated(row_bytes: int, rows: int) -> bytes:
    """The deflate stream of ``rows`` all-zero rows (a decompression bomb: kilobytes that
    inflate to ``rows * (row_bytes + 1)`` bytes), made without holding the inflated bytes."""
    z = zlib.compressobj(9)
    row = b"\x00" * (row_bytes + 1)
    block = row * max(1, (1 << 20) // len(row))
    per_block = len(block) // len(row)
    out = []
    done = 0
    while done + per_block <= rows:
        out.append(z.compress(block))
        done += per_block
    out.append(z.compress(row * (rows - done)))
    out.append(z.flush())
    return b"".join(out)


def pcd_bytes(data: str = "binary", n: int = 4, *, fields: str = "x y z", size: str = "4 4 4",
              type_: str = "F F F", count: str = "1 1 1", width: str | None = None,
              height: str = "1", points: str | None = None, viewpoint: str = "0 0 0 1 0 0 0",
              body: bytes | None = None) -> bytes:
    """A PCD file of ``n`` xyz float points (header fields overridable as text)."""
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\n"
            f"COUNT {count}\nWIDTH {width or n}\nHEIGHT {height}\nVIEWPOINT {viewpoint}\n"
            f"POINTS {points or n}\nDATA {data}\n")
    if body is None:
        pts = (np.arange(n * 3, dtype=np.float32).reshape(n, 3) * 0.25)
        body = (("\n".join(" ".join(f"{v:g}" for v in p) for p in pts) + "\n").encode()
                if data == "ascii" else pts.tobytes())
    return head.encode() + body


def ply_bytes(fmt: str = "binary_little_endian", n: int = 4, *, count: str | None = None,
              extra_props: str = "", body: bytes | None = None) -> bytes:
    head = (f"ply\nformat {fmt} 1.0\ncomment hostile-input seed\nelement vertex {count or n}\n"
            f"property float x\nproperty float y\nproperty float z\n{extra_props}end_header\n")
    if body is None:
        pts = np.arange(n * 3, dtype=np.float32).reshape(n, 3) * 0.5
        body = (("\n".join(" ".join(f"{v:g}" for v in p) for p in pts) + "\n").encode()
                if fmt == "ascii" else pts.astype("<f4").tobytes())
    return head.encode() + body


def small_tree_files() -> dict[str, bytes]:
    """``.bt``, ``.ot`` and a ColorOcTree ``.ot`` of a small map (a few hundred bytes)."""
    from octodiff.common.occupancy_map import OccupancyMap
    from octodiff.common.octomap_io import write_bt, write_ot

    m = OccupancyMap(0.1)
    m.insert_point_cloud(np.array([[0.45, 0.05, 0.05], [0.05, 0.35, 0.15]]), [0.0, 0.0, 0.0])
    leaves = m.leaves()
    colors = (np.arange(len(leaves) * 3) % 251).astype(np.uint8).reshape(-1, 3)
    return {"bt": write_bt(leaves), "ot": write_ot(leaves),
            "color_ot": write_ot(leaves, "ColorOcTree", colors=colors)}


def mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of every top-level record of a well-formed MCAP file."""
    out = []
    pos = 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == 0x02:  # footer
            break
        pos += 9 + length
    return out


def write_file(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path
