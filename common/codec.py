"""The wire format: every message is a pydantic model encoded as one msgpack map.

Envelope
--------
A message is a msgpack **map** whose first two entries are ``"schema"`` (the registered schema
name, e.g. ``"octodiff.DepthImage"``) and ``"version"`` (a positive int), followed by the
model's fields by name. Nested models are maps, sequences are arrays, ``None`` is nil. On the
Python side the name and version are class constants of the model (``SCHEMA``, ``VERSION``),
so a message instance always says what it is; the codec writes them and checks them.

The Zenoh encoding of such a payload is :data:`ZENOH_ENCODING` (``application/msgpack``).

Arrays
------
A numpy array field travels as a small msgpack map (never as a list of numbers)::

    {"__nd__": True, "dtype": "<u2", "shape": [480, 640], "data": <bin: raw bytes>}

``dtype`` is a numpy type string, always little-endian (``<``) or byte-order free (``|``),
from a fixed whitelist (bool, int8..int64, uint8..uint64, float16/32/64); ``shape`` is the list
of dimensions; ``data`` is msgpack ``bin`` holding the C-order bytes, exactly
``prod(shape) * itemsize`` of them. A map rather than a msgpack ext type because any msgpack
library in any language reads it without registering an extension (a C++ driver, a browser
viewer, ``mcap cat``), it costs ~30 bytes per array, and its header fields are checked one by
one with a clear message. The ``"__nd__"`` key is reserved.

Declare an array field with :class:`ArraySpec` in ``Annotated``; the model stays declarative::

    class PointCloud(Message):
        SCHEMA: ClassVar[str] = "octodiff.PointCloud"
        VERSION: ClassVar[int] = 1
        points: Annotated[npt.NDArray[np.float32], ArraySpec("<f4", ("N", 3))]
        colors: Annotated[npt.NDArray[np.uint8], ArraySpec("|u1", ("N", 3))] | None = None

Named dimensions (``"N"``) must agree across every array field of a message.

Decoding is defensive
---------------------
:func:`decode` refuses, with one :class:`DecodeError` (a ``ValueError``) naming what was wrong:
payloads larger than ``max_bytes`` (checked before any parsing), malformed or truncated
msgpack, trailing bytes, msgpack ext types, more than :data:`MAX_ITEMS` array/map elements in
total (so memory stays bounded by the payload plus a constant), strings longer than
:data:`MAX_STR_LEN`, nesting deeper than :data:`MAX_DEPTH`, a missing, unknown or unexpected
schema name, a different version, wrong field types (pydantic in strict mode: no ``"1.5"`` for a
float), unknown fields, array headers whose dtype or shape disagree with the bytes or the
field's spec, non-finite scalar floats anywhere in the message, and non-finite values in arrays
declared ``finite=True``.

Adding a message type
---------------------
Subclass :class:`Message`, set ``SCHEMA`` and ``VERSION``; the class registers itself. Rules
for a model that decodes under strict validation: use ``tuple[...]`` (not ``list``) for
sequences, ``Literal`` or ``Annotated[MyEnum, BeforeValidator(MyEnum)]`` for enums (strict
validation takes only Enum instances). A validator must not make a non-finite float out of
finite input: :func:`decode` checks the floats of the raw payload and, when all are finite,
skips the models' own non-finite walk. Bump ``VERSION`` on any change of
meaning or layout; decoders accept only their own version.
"""

from __future__ import annotations

import base64
import math
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar, TypeVar, get_args, overload

import msgpack
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, model_validator
from pydantic_core import core_schema

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_DEPTH",
    "MAX_ITEMS",
    "MAX_NDIM",
    "MAX_STR_LEN",
    "ZENOH_ENCODING",
    "ArraySpec",
    "DecodeError",
    "EncodeError",
    "Message",
    "decode",
    "encode",
    "get_message_type",
    "message_types",
    "peek_schema",
    "summarize_validation_error",
]

#: Zenoh ``Encoding`` string of every octodiff payload (``zenoh.Encoding(ZENOH_ENCODING)``).
ZENOH_ENCODING = "application/msgpack"
#: Default limit of one encoded message (a VGA depth image is ~0.6 MB, a VGA colour image
#: ~0.9 MB, a 300 k point cloud ~3.6 MB).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
#: Deepest nesting of maps/arrays accepted (an array field counts two levels).
MAX_DEPTH = 32
#: Total number of msgpack array and map elements accepted in one message: bulk data belongs
#: in arrays (``bin``), so this bounds the Python objects a hostile payload can make.
MAX_ITEMS = 1 << 18
#: Longest msgpack string accepted (frame ids, names, notes).
MAX_STR_LEN = 1 << 20
#: Most dimensions an array may have.
MAX_NDIM = 8

_ND = "__nd__"
_WIRE = "octodiff.wire"  # validation context flag: the input came off the wire
#: validation context flag: the raw payload holds no non-finite float (decode() scanned it)
_ALL_FINITE = "octodiff.all_finite"
_SCHEMA_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*(\.[A-Za-z][A-Za-z0-9_]*)*$")
_RESERVED_FIELDS = frozenset({"schema", "version"})

# the only dtypes that travel: canonical little-endian strings
_DTYPES: dict[str, np.dtype[Any]] = {
    np.dtype(t).newbyteorder("<").str: np.dtype(t).newbyteorder("<")
    for t in ("?", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8")
}


class DecodeError(ValueError):
    """A payload that is not a valid octodiff message; ``reason`` says why, ``schema`` is the
    schema name if it got that far."""

    def __init__(self, reason: str, schema: str | None = None) -> None:
        self.reason = reason
        self.schema = schema
        super().__init__(f"{schema}: {reason}" if schema else reason)


class EncodeError(ValueError):
    """A message that cannot be encoded (unregistered type, unsupported value, too large)."""


# --------------------------------------------------------------------------------------------
# Arrays
# --------------------------------------------------------------------------------------------


def _wire_dtype(spec: Any) -> np.dtype[Any]:
    dt: np.dtype[Any] = np.dtype(spec).newbyteorder("<")
    if dt.str not in _DTYPES:
        raise TypeError(f"dtype {np.dtype(spec)} cannot travel (allowed: {sorted(_DTYPES)})")
    return dt


Dim = int | str | None


@dataclass(frozen=True)
class ArraySpec:
    """Constraints of a numpy array field, used as ``Annotated[npt.NDArray[...], ArraySpec()]``.

    ``dtype``: one dtype or a tuple of allowed ones (anything ``np.dtype`` takes; stored
    little-endian). ``shape``: ``None`` for any shape (up to :data:`MAX_NDIM` dims), else one
    entry per dimension: an int (fixed), a name (must agree across the message's arrays) or
    ``None`` (free). ``finite``: refuse NaN/Inf (float dtypes). ``max_bytes``: cap of this
    array's data.

    From Python, an ``ndarray`` of an allowed dtype (any byte order) or a nested sequence is
    accepted; from the wire only the encoded map is (never a list of numbers). Validated arrays
    are C-contiguous, little-endian and, when decoded, writable copies."""

    dtype: Any
    shape: tuple[Dim, ...] | None = None
    finite: bool = False
    max_bytes: int | None = None

    def dtypes(self) -> tuple[np.dtype[Any], ...]:
        specs = self.dtype if isinstance(self.dtype, tuple) else (self.dtype,)
        return tuple(_wire_dtype(s) for s in specs)

    def __post_init__(self) -> None:
        self.dtypes()  # fail at class definition on a bad dtype
        if self.shape is not None and len(self.shape) > MAX_NDIM:
            raise TypeError(f"at most {MAX_NDIM} dimensions")

    # ---- pydantic hooks --------------------------------------------------------------------

    def __get_pydantic_core_schema__(
        self, source: Any, handler: Callable[[Any], core_schema.CoreSchema]
    ) -> core_schema.CoreSchema:
        return core_schema.with_info_plain_validator_function(
            self._validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                _encode_array, when_used="always"
            ),
        )

    def __get_pydantic_json_schema__(self, _cs: Any, _handler: Any) -> dict[str, Any]:
        dts = [d.str for d in self.dtypes()]
        shape = None if self.shape is None else [d if isinstance(d, int) else None
                                                 for d in self.shape]
        return {
            "type": "object",
            "description": f"numpy array, dtype {'|'.join(dts)}, shape "
            f"{list(self.shape) if self.shape is not None else 'any'}: raw little-endian bytes",
            "properties": {
                _ND: {"const": True},
                "dtype": {"enum": dts},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 0},
                          **({"minItems": len(shape), "maxItems": len(shape)} if shape else {})},
                "data": {"type": "string", "contentEncoding": "base64"},
            },
            "required": [_ND, "dtype", "shape", "data"],
        }

    # ---- validation ------------------------------------------------------------------------

    def _validate(self, value: Any, info: core_schema.ValidationInfo) -> npt.NDArray[Any]:
        allowed = self.dtypes()
        wire = info.context is not None and bool(info.context.get(_WIRE))
        if isinstance(value, Mapping):
            arr = _decode_array(value, allowed, self.max_bytes, wire)
        elif wire:
            raise ValueError(
                f"expected an encoded array {{'{_ND}': true, 'dtype', 'shape', 'data'}}, "
                f"got {type(value).__name__}"
            )
        elif isinstance(value, np.ndarray):
            dt = value.dtype.newbyteorder("<") if value.dtype.byteorder in "<>=" else value.dtype
            if dt not in allowed:
                raise ValueError(
                    f"dtype {value.dtype} not allowed (expected {_names(allowed)})"
                )
            arr = np.ascontiguousarray(value, dtype=dt)
        elif isinstance(value, list | tuple):
            try:
                arr = np.ascontiguousarray(np.array(value, dtype=allowed[0]))
            except (ValueError, TypeError, OverflowError) as e:
                raise ValueError(f"cannot make a {allowed[0]} array: {e}") from None
        else:
            raise ValueError(f"expected a numpy array, got {type(value).__name__}")
        self._check(arr)
        return arr

    def _check(self, arr: npt.NDArray[Any]) -> None:
        if arr.ndim > MAX_NDIM:
            raise ValueError(f"{arr.ndim} dimensions (at most {MAX_NDIM})")
        if self.shape is not None:
            if arr.ndim != len(self.shape):
                raise ValueError(f"shape {arr.shape}: expected {len(self.shape)} dimensions "
                                 f"{_shape_str(self.shape)}")
            for i, (n, want) in enumerate(zip(arr.shape, self.shape, strict=True)):
                if isinstance(want, int) and n != want:
                    raise ValueError(f"shape {arr.shape}: dimension {i} must be {want} "
                                     f"{_shape_str(self.shape)}")
        if self.max_bytes is not None and arr.nbytes > self.max_bytes:
            raise ValueError(f"{arr.nbytes} bytes of data (at most {self.max_bytes})")
        if self.finite and arr.dtype.kind == "f" and not bool(np.isfinite(arr).all()):
            raise ValueError(f"{int(np.count_nonzero(~np.isfinite(arr)))} non-finite values "
                             "(NaN/Inf not allowed)")


def _names(dts: tuple[np.dtype[Any], ...]) -> str:
    return " or ".join(f"{d} ({d.str})" for d in dts)


def _shape_str(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join("*" if d is None else str(d) for d in shape) + ")"


def _encode_array(a: npt.NDArray[Any]) -> dict[str, Any]:
    dt = _wire_dtype(a.dtype)
    c = np.ascontiguousarray(a, dtype=dt)
    return {_ND: True, "dtype": dt.str, "shape": list(c.shape), "data": c.tobytes()}


def _decode_array(
    value: Mapping[Any, Any], allowed: tuple[np.dtype[Any], ...], max_bytes: int | None,
    wire: bool = False,
) -> npt.NDArray[Any]:
    keys = set(value.keys())
    if keys != {_ND, "dtype", "shape", "data"}:
        raise ValueError(f"array header must have keys {_ND}, dtype, shape, data; got "
                         f"{sorted(map(str, keys))[:8]}")
    if value[_ND] is not True:
        raise ValueError(f"array header {_ND} must be true")
    dts = value["dtype"]
    if not isinstance(dts, str) or dts not in _DTYPES:
        raise ValueError(f"array dtype {str(dts)[:32]!r} is not a little-endian numeric dtype")
    dt = _DTYPES[dts]
    if dt not in allowed:
        raise ValueError(f"array dtype {dt.str} not allowed (expected {_names(allowed)})")
    shape = value["shape"]
    if not isinstance(shape, list | tuple) or len(shape) > MAX_NDIM:
        raise ValueError(f"array shape must be a list of at most {MAX_NDIM} ints")
    if not all(type(n) is int and n >= 0 for n in shape):
        raise ValueError("array shape must hold non-negative ints")
    data = value["data"]
    if isinstance(data, str) and wire:
        raise ValueError("array data must be msgpack bin (base64 text is the JSON form), got str")
    if isinstance(data, str):  # JSON form (model_validate_json): base64
        try:
            data = base64.b64decode(data, validate=True)
        except ValueError:
            raise ValueError("array data is not base64") from None
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError(f"array data must be bytes, got {type(data).__name__}")
    count = math.prod(shape)  # Python ints: a header claiming 2**60 elements cannot overflow
    need = count * dt.itemsize
    if max_bytes is not None and need > max_bytes:
        raise ValueError(f"array header claims {need} bytes (at most {max_bytes})")
    if len(data) != need:
        raise ValueError(f"array data is {len(data)} bytes but dtype {dt.str} and shape "
                         f"{tuple(shape)} need {need}")
    arr = np.frombuffer(data, dtype=dt, count=count).reshape(tuple(shape)).copy()
    return arr


# --------------------------------------------------------------------------------------------
# Messages and the registry
# --------------------------------------------------------------------------------------------

_REGISTRY: dict[str, type[Message]] = {}


def _array_specs(annotation: Any, depth: int = 0) -> Iterator[ArraySpec]:
    """ArraySpecs inside an annotation (through Optional / unions / Annotated)."""
    if depth > 8:
        return
    for m in getattr(annotation, "__metadata__", ()):
        if isinstance(m, ArraySpec):
            yield m
    for a in get_args(annotation):
        yield from _array_specs(a, depth + 1)


def _deep_eq(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    if isinstance(a, BaseModel):
        return type(a) is type(b) and _deep_eq(a.__dict__, b.__dict__)
    if isinstance(a, dict):
        return (isinstance(b, dict) and a.keys() == b.keys()
                and all(_deep_eq(a[k], b[k]) for k in a))
    if isinstance(a, list | tuple):
        return (isinstance(b, list | tuple) and len(a) == len(b)
                and all(_deep_eq(x, y) for x, y in zip(a, b, strict=True)))
    return bool(a == b)


def _nonfinite_path(value: Any, path: str, depth: int = 0) -> str | None:
    """Path of the first non-finite float scalar inside a validated value (arrays skipped)."""
    if depth > MAX_DEPTH:
        return None
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, BaseModel):
        for k, v in value.__dict__.items():
            p = _nonfinite_path(v, f"{path}.{k}", depth + 1)
            if p:
                return p
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            p = _nonfinite_path(v, f"{path}[{i}]", depth + 1)
            if p:
                return p
    elif isinstance(value, dict):
        for k, v in value.items():
            p = _nonfinite_path(v, f"{path}[{k!r}]", depth + 1)
            if p:
                return p
    return None


class Message(BaseModel):
    """Base of every wire message. Subclasses set ``SCHEMA`` (unique name) and ``VERSION``
    and are registered on definition. Messages are frozen; ``==`` compares arrays by dtype,
    shape and bytes. Every scalar float in a message (nested models included) must be finite
    unless its top-level field is listed in ``ALLOW_NONFINITE``."""

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        allow_inf_nan=False,
        arbitrary_types_allowed=True,
        ser_json_bytes="base64",
        val_json_bytes="base64",
    )

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int] = 1
    ALLOW_NONFINITE: ClassVar[frozenset[str]] = frozenset()
    _ARRAY_FIELDS: ClassVar[dict[str, tuple[ArraySpec, ...]]] = {}

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        arrays: dict[str, tuple[ArraySpec, ...]] = {}
        for name, f in cls.model_fields.items():
            specs = [m for m in f.metadata if isinstance(m, ArraySpec)]
            specs += _array_specs(f.annotation)
            if specs:
                arrays[name] = tuple(specs)
        cls._ARRAY_FIELDS = arrays
        if "SCHEMA" not in cls.__dict__:
            return  # an abstract intermediate base
        name, version = cls.SCHEMA, cls.VERSION
        if not isinstance(name, str) or not _SCHEMA_RE.match(name):
            raise TypeError(f"{cls.__name__}.SCHEMA {name!r} must be a dotted identifier")
        if type(version) is not int or version < 1:
            raise TypeError(f"{cls.__name__}.VERSION must be a positive int")
        clash = _RESERVED_FIELDS & cls.model_fields.keys()
        if clash:
            raise TypeError(f"{cls.__name__}: field names {sorted(clash)} are reserved")
        old = _REGISTRY.get(name)
        if old is not None and (old.__module__, old.__qualname__) != (
            cls.__module__,
            cls.__qualname__,
        ):
            raise TypeError(f"schema {name!r} is already registered by {old.__module__}."
                            f"{old.__qualname__}")
        _REGISTRY[name] = cls

    @model_validator(mode="after")
    def _check_message(self, info: ValidationInfo) -> Message:
        dims: dict[str, tuple[int, str]] = {}
        for name, specs in self._ARRAY_FIELDS.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray):
                continue
            for spec in specs:
                if spec.shape is None or len(spec.shape) != arr.ndim:
                    continue
                for d, n in zip(spec.shape, arr.shape, strict=True):
                    if isinstance(d, str):
                        if d in dims and dims[d][0] != n:
                            raise ValueError(
                                f"dimension {d} is {n} in {name!r} but {dims[d][0]} in "
                                f"{dims[d][1]!r}"
                            )
                        dims.setdefault(d, (n, name))
        if info.context is not None and info.context.get(_ALL_FINITE):
            # decode() found no non-finite float anywhere in the payload: skip the walk
            # (nested messages would each repeat it; it was most of a small message's cost)
            return self
        for name, v in self.__dict__.items():
            if name in self.ALLOW_NONFINITE:
                continue
            p = _nonfinite_path(v, name)
            if p:
                raise ValueError(f"{p} is not finite (NaN/Inf not allowed)")
        return self

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return _deep_eq(self.__dict__, other.__dict__)

    @property
    def schema_name(self) -> str:
        return self.SCHEMA

    @property
    def schema_version(self) -> int:
        return self.VERSION


M = TypeVar("M", bound=Message)


def message_types() -> dict[str, type[Message]]:
    """All registered message types by schema name (a copy)."""
    return dict(_REGISTRY)


def get_message_type(schema: str) -> type[Message]:
    """The registered type of ``schema``; ``KeyError`` if unknown."""
    return _REGISTRY[schema]


# --------------------------------------------------------------------------------------------
# Encode / decode
# --------------------------------------------------------------------------------------------


def encode(msg: Message, *, max_bytes: int = DEFAULT_MAX_BYTES) -> bytes:
    """The msgpack bytes of ``msg`` (envelope + fields, arrays as raw bytes)."""
    cls = type(msg)
    if not isinstance(msg, Message) or _REGISTRY.get(getattr(cls, "SCHEMA", "")) is not cls:
        raise EncodeError(f"{cls.__name__} is not a registered message type")
    body: dict[str, Any] = {"schema": cls.SCHEMA, "version": cls.VERSION}
    body.update(msg.model_dump(mode="python"))
    try:
        out: bytes = msgpack.packb(body, use_bin_type=True, default=_pack_default)
    except (TypeError, ValueError, OverflowError) as e:
        raise EncodeError(f"{cls.SCHEMA}: {e}") from None
    if len(out) > max_bytes:
        raise EncodeError(f"{cls.SCHEMA}: {len(out)} bytes encoded, more than the limit "
                          f"{max_bytes}")
    return out


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode a {type(obj).__name__}")


class _Budget:
    """Counts array/map elements as msgpack builds them and aborts past the limit."""

    def __init__(self, limit: int) -> None:
        self.left = limit

    def seq(self, x: Any) -> Any:
        self.left -= len(x)
        if self.left < 0:
            raise _TooMany
        return x

    def obj(self, x: Any) -> Any:
        return self.seq(x)


class _TooMany(Exception):
    pass


_SCALAR_TYPES = frozenset({str, bytes, int, bool, type(None)})


def _check_tree(obj: Any) -> bool:
    """Only msgpack's plain types, nesting at most MAX_DEPTH; True if every float in ``obj``
    is finite. One container level at a time (no recursion, no per-value depth), and
    ``type() is`` tests: this walk visits every value of every message."""
    level = [obj] if type(obj) in (dict, tuple) else []
    if not level:
        if type(obj) is float:
            return math.isfinite(obj)
        if type(obj) not in _SCALAR_TYPES:
            raise DecodeError(f"unsupported msgpack value {type(obj).__name__}")
        return True
    finite = True
    depth = 0
    while level:
        if depth >= MAX_DEPTH:
            raise DecodeError(f"nested deeper than {MAX_DEPTH} levels")
        below: list[Any] = []
        for o in level:
            for v in (o.values() if type(o) is dict else o):
                t = type(v)
                if t is dict or t is tuple:
                    below.append(v)
                elif t is float:
                    if finite and not math.isfinite(v):
                        finite = False
                elif t not in _SCALAR_TYPES:
                    raise DecodeError(f"unsupported msgpack value {t.__name__}")
        level = below
        depth += 1
    return finite


def _as_bytes(data: Any) -> bytes | bytearray | memoryview:
    if isinstance(data, bytes | bytearray | memoryview):
        return data
    to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        b = to_bytes()
        if isinstance(b, bytes):
            return b
    raise TypeError(f"decode() takes bytes, got {type(data).__name__}")


def _unpack(data: bytes | bytearray | memoryview, max_bytes: int) -> Any:
    return _unpack_checked(data, max_bytes)[0]


def _unpack_checked(data: bytes | bytearray | memoryview, max_bytes: int) -> tuple[Any, bool]:
    """The unpacked tree, and whether every float in it is finite."""
    if len(data) > max_bytes:
        raise DecodeError(f"message is {len(data)} bytes, more than the limit {max_bytes}")
    if len(data) == 0:
        raise DecodeError("empty payload")
    # every array or map element takes at least one byte, so a payload of at most MAX_ITEMS
    # bytes cannot exceed the budget: the counting hooks (a Python call per container) are
    # only needed above that
    hooks: dict[str, Any] = {}
    if len(data) > MAX_ITEMS:
        budget = _Budget(MAX_ITEMS)
        hooks = {"list_hook": budget.seq, "object_hook": budget.obj}
    try:
        obj = msgpack.unpackb(
            data,
            use_list=False,
            raw=False,
            strict_map_key=True,
            **hooks,
            max_str_len=MAX_STR_LEN,
            max_bin_len=max_bytes,
            max_array_len=MAX_ITEMS,
            max_map_len=MAX_ITEMS,
            max_ext_len=0,
        )
    except _TooMany:
        raise DecodeError(f"more than {MAX_ITEMS} array/map elements") from None
    except msgpack.ExtraData as e:
        extra = len(e.extra)
        raise DecodeError(f"{extra} trailing bytes after the message (it ends at byte "
                          f"{len(data) - extra} of {len(data)})") from None
    except msgpack.StackError:
        raise DecodeError("nested too deeply for msgpack") from None
    except UnicodeDecodeError:
        raise DecodeError("a string is not valid UTF-8") from None
    except msgpack.FormatError:
        raise DecodeError("malformed msgpack: a reserved or invalid type byte") from None
    except Exception as e:  # truncation, limits, bad map keys: hostile input
        text = str(e)
        if "incomplete input" in text:
            raise DecodeError(f"malformed msgpack: truncated, the {len(data)}-byte payload "
                              "ends inside a value") from None
        raise DecodeError(f"malformed msgpack: {_printable(text, 200)}") from None
    return obj, _check_tree(obj)


def _header(obj: Any, expected: type[Message] | None) -> type[Message]:
    if not isinstance(obj, dict):
        raise DecodeError(f"a message is a msgpack map, got {type(obj).__name__}")
    name = obj.get("schema")
    if not isinstance(name, str):
        raise DecodeError("no 'schema' name")
    cls = _REGISTRY.get(name)
    if cls is None:
        raise DecodeError(f"unknown schema {name[:80]!r}")
    if expected is not None and not issubclass(cls, expected):
        want = getattr(expected, "SCHEMA", expected.__name__)
        raise DecodeError(f"wrong schema: expected {want}, got {name}")
    version = obj.get("version")
    if type(version) is not int:
        raise DecodeError("no integer 'version'", name)
    if version != cls.VERSION:
        raise DecodeError(f"version {version} not supported (this build reads version "
                          f"{cls.VERSION})", name)
    return cls


def _printable(text: str, limit: int) -> str:
    """``text`` for a log line: non-printable characters escaped, at most ``limit`` chars."""
    if not text.isprintable():
        text = text.encode("unicode_escape").decode("ascii")
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def summarize_validation_error(e: ValidationError, limit: int = 3, root: str = "(message)") -> str:
    """The first ``limit`` errors of a validation as one line, ``field.path: message; ...``
    (``root`` names an error on the whole object)."""
    parts = []
    errs = e.errors(include_url=False, include_input=False)
    for err in errs[:limit]:
        # a location part may be a hostile key (an unknown field named by the sender)
        loc = ".".join(_printable(str(x), 64) for x in err.get("loc", ())) or root
        parts.append(f"{loc}: {_printable(str(err.get('msg', 'invalid')), 300)}")
    more = f" (+{len(errs) - limit} more)" if len(errs) > limit else ""
    return "; ".join(parts) + more


@overload
def decode(
    data: bytes | bytearray | memoryview, expected: None = None, *, max_bytes: int = ...
) -> Message: ...


@overload
def decode(
    data: bytes | bytearray | memoryview, expected: type[M], *, max_bytes: int = ...
) -> M: ...


def decode(
    data: bytes | bytearray | memoryview,
    expected: type[Message] | None = None,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Message:
    """The message in ``data``. ``expected``: the type (or a base type) it must be.
    Anything wrong raises :class:`DecodeError`; a non-bytes argument raises ``TypeError``."""
    buf = _as_bytes(data)
    obj, finite = _unpack_checked(buf, max_bytes)
    cls = _header(obj, expected)
    fields = {k: v for k, v in obj.items() if k not in _RESERVED_FIELDS}
    # validators make no non-finite float of finite input, so with none in the payload the
    # models' non-finite walk has nothing to find (with one, it runs and names the field)
    ctx = {_WIRE: True, _ALL_FINITE: True} if finite else {_WIRE: True}
    try:
        msg = cls.model_validate(fields, strict=True, context=ctx)
    except ValidationError as e:
        raise DecodeError(summarize_validation_error(e), cls.SCHEMA) from None
    except Exception as e:  # a validator that raised something else on hostile input
        raise DecodeError(f"invalid: {type(e).__name__}: {e}", cls.SCHEMA) from None
    return msg


def peek_schema(
    data: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> tuple[str, int]:
    """``(schema, version)`` of an encoded message without decoding its body (the envelope
    puts them first; other orders fall back to a full parse). Raises :class:`DecodeError`."""
    buf = _as_bytes(data)
    if len(buf) > max_bytes:
        raise DecodeError(f"message is {len(buf)} bytes, more than the limit {max_bytes}")
    try:
        up = msgpack.Unpacker(
            raw=False, max_buffer_size=max(len(buf), 1), max_str_len=MAX_STR_LEN,
            max_bin_len=max_bytes, max_array_len=MAX_ITEMS, max_map_len=MAX_ITEMS,
            max_ext_len=0,
        )
        up.feed(buf)
        n = up.read_map_header()
        found: dict[str, Any] = {}
        for _ in range(min(n, 2)):
            k = up.unpack()
            if k in ("schema", "version"):
                found[k] = up.unpack()
            else:
                break
    except Exception:
        raise DecodeError("malformed msgpack envelope") from None
    if isinstance(found.get("schema"), str) and type(found.get("version")) is int:
        return found["schema"], found["version"]
    obj = _unpack(buf, max_bytes)
    if not isinstance(obj, dict) or not isinstance(obj.get("schema"), str):
        raise DecodeError("no 'schema' name")
    if type(obj.get("version")) is not int:
        raise DecodeError("no integer 'version'", obj["schema"])
    return obj["schema"], obj["version"]
