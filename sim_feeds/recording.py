"""Recordings of wire traffic in MCAP files, and their replay on a simulated clock.

File layout
-----------
* one MCAP **channel per key expression**: ``topic`` = the Zenoh key (e.g.
  ``octodiff/lab/ur5/camera/depth``), ``message_encoding`` = ``"msgpack"``, channel metadata
  ``{"zenoh_encoding": "application/msgpack", "schema_version": "1"}``;
* one **schema record per message type**: ``name`` = the codec schema name (e.g.
  ``octodiff.DepthImage``), ``encoding`` = ``"jsonschema"``, ``data`` = the pydantic JSON
  schema of the model (empty for a schema this build does not know);
* every **message** is exactly the msgpack bytes that go over the wire; ``publish_time`` is
  the message stamp (ns), ``log_time`` when it was recorded (defaults to the stamp).
  Messages are read back in log-time order (ties in write order).

So a recording can be replayed onto Zenoh byte for byte, opened in Foxglove (msgpack +
JSON schema) and decoded with :func:`octodiff.common.codec.decode`.

Reading untrusted files
-----------------------
:class:`RecordingReader` checks a file's record framing before the MCAP library parses it:
every top-level record must fit in the file, a chunk may not decompress to more than
``max_chunk_bytes`` (its zstd / lz4 frame must declare the size the chunk record says) and
the summary's chunk indexes must point at those chunks. Reads past the end of the file are
refused instead of being allocated. Anything malformed raises :class:`RecordingFormatError`
(a ``ValueError``) naming the file and the byte offset or record at fault.

Replay
------
:func:`replay` calls ``publish(key, data, stamp_ns)`` in order, each message due at
``start + (stamp - first_stamp) / rate`` on the wall clock (``rate`` 2.0: twice as fast, 0: as
fast as possible). Deadlines are computed from the start, never by sleeping the gaps, so slow
publishes or late wake-ups do not add up. Clock and sleep are injectable.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import statistics
import struct
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple, TypeVar, cast, overload

import lz4.frame
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from octodiff.common import keys as K
from octodiff.common.codec import (
    DEFAULT_MAX_BYTES,
    ZENOH_ENCODING,
    DecodeError,
    Message,
    decode,
    encode,
    message_types,
    peek_schema,
)
from octodiff.common.messages import ColorImage, DepthImage, TFMessage

__all__ = [
    "MAX_CHUNK_BYTES",
    "MESSAGE_ENCODING",
    "KeyStats",
    "RecordedMessage",
    "RecordingFormatError",
    "RecordingReader",
    "RecordingWriter",
    "ReplayStats",
    "SimClock",
    "record_frames",
    "replay",
]

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "octodiff"

M = TypeVar("M", bound=Message)


def _stamp_ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


class RecordedMessage(NamedTuple):
    """One recorded message: key, stamp (ns), the wire bytes, log time (ns), schema name."""

    key: str
    stamp_ns: int
    data: bytes
    log_time_ns: int
    schema: str


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


class RecordingWriter:
    """Write wire messages to an MCAP file (use as a context manager, or call :meth:`close`).

    ``write(key, msg_or_bytes, stamp_ns, log_time_ns=None)``: a :class:`Message` is encoded;
    bytes are stored as given after reading their schema name from the envelope
    (``validate=True`` also decodes them fully). A key keeps one schema for the whole file."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        validate: bool = False,
        metadata: dict[str, str] | None = None,
    ) -> None:
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.path = Path(path)
        self._f: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile=PROFILE, library="octodiff")
        if metadata:
            self._w.add_metadata("octodiff", dict(metadata))
        self._schemas: dict[tuple[str, int], int] = {}
        self._channels: dict[str, tuple[int, str, int]] = {}  # key -> (id, schema, version)
        self._seq: dict[int, int] = {}
        self.validate = validate
        self.count = 0
        self._closed = False

    def _schema_id(self, name: str, version: int) -> int:
        sid = self._schemas.get((name, version))
        if sid is None:
            cls = message_types().get(name)
            data = b""
            if cls is not None and cls.VERSION == version:
                data = json.dumps(cls.model_json_schema()).encode()
            sid = self._w.register_schema(name=name, encoding=SCHEMA_ENCODING, data=data)
            self._schemas[(name, version)] = sid
        return sid

    def _channel(self, key: str, schema: str, version: int) -> int:
        ch = self._channels.get(key)
        if ch is not None:
            if (ch[1], ch[2]) != (schema, version):
                raise ValueError(f"key {key!r} already carries {ch[1]} v{ch[2]}, "
                                 f"not {schema} v{version}")
            return ch[0]
        K.validate_selector(key)
        if any(c in key for c in "*$"):
            raise ValueError(f"cannot record on a wildcard key {key!r}")
        cid = self._w.register_channel(
            topic=key,
            message_encoding=MESSAGE_ENCODING,
            schema_id=self._schema_id(schema, version),
            metadata={"zenoh_encoding": ZENOH_ENCODING, "schema_version": str(version)},
        )
        self._channels[key] = (cid, schema, version)
        return cid

    def write(
        self,
        key: str,
        msg: Message | bytes | bytearray | memoryview,
        stamp_ns: int,
        log_time_ns: int | None = None,
    ) -> None:
        if self._closed:
            raise ValueError("recording is closed")
        if isinstance(msg, Message):
            data = encode(msg)
            schema, version = msg.SCHEMA, msg.VERSION
        else:
            data = bytes(msg)
            schema, version = peek_schema(data)
            if self.validate:
                decode(data)
        if stamp_ns < 0 or (log_time_ns is not None and log_time_ns < 0):
            raise ValueError("stamps must be >= 0 ns")
        cid = self._channel(key, schema, version)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(
            channel_id=cid,
            log_time=int(stamp_ns if log_time_ns is None else log_time_ns),
            publish_time=int(stamp_ns),
            data=data,
            sequence=seq,
        )
        self.count += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._w.finish()  # type: ignore[no-untyped-call]
            finally:
                self._f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        et: type[BaseException] | None,
        ev: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

#: Largest decompressed chunk a reader accepts: the writer's chunks are 4 MB, or one message
#: (at most ``DEFAULT_MAX_BYTES``) when that is larger.
MAX_CHUNK_BYTES = 4 * DEFAULT_MAX_BYTES

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHUNK = 0x02, 0x06
_MAX_COMPRESSION_NAME = 64
_LZ4_MAX_RATIO = 255  # an lz4 block can expand at most ~255-fold
# What the MCAP library (and the decompressors under it) raise on malformed input.
_MCAP_ERRORS = (McapError, struct.error, ValueError, KeyError, IndexError, EOFError, OSError,
                RuntimeError, zstandard.ZstdError)


class RecordingFormatError(ValueError):
    """A file that is not a readable MCAP recording: truncated, corrupt, or claiming more
    than it holds. The message names the file and what was wrong."""


class _BoundedFile:
    """The recording for the MCAP library, refusing reads past the end of the file: the
    library sizes its buffers from the lengths records claim, so a corrupt length would
    otherwise allocate that much (a 2 GB claim: 2 GB) before finding the file shorter."""

    def __init__(self, f: IO[bytes], size: int, path: Path) -> None:
        self._f = f
        self._size = size
        self._path = path
        self._pos = f.tell()

    def read(self, n: int | None = -1) -> bytes:
        left = self._size - self._pos
        if n is None or n < 0:
            n = left
        elif n > left:
            raise RecordingFormatError(f"{self._path}: a record at byte {self._pos} claims "
                                       f"{n} bytes, the file has {left} left (truncated or "
                                       "corrupt)")
        data = self._f.read(n)
        self._pos += len(data)
        return data

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        self._pos = self._f.seek(offset, whence)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True


def _check_chunk(f: IO[bytes], path: Path, pos: int, end: int, max_chunk_bytes: int) -> None:
    """The header of the chunk record whose body starts at ``pos``: what it decompresses to
    must be at most ``max_chunk_bytes`` and agree with its compressed frame."""
    head = f.read(32)
    if len(head) < 32 or pos + 32 > end:
        raise RecordingFormatError(f"{path}: chunk at byte {pos - 9} is too short")
    uncompressed = struct.unpack_from("<Q", head, 16)[0]
    name_len = struct.unpack_from("<I", head, 28)[0]
    if uncompressed > max_chunk_bytes:
        raise RecordingFormatError(f"{path}: chunk at byte {pos - 9} claims {uncompressed} "
                                   f"bytes uncompressed (at most {max_chunk_bytes})")
    if name_len > _MAX_COMPRESSION_NAME or pos + 32 + name_len + 8 > end:
        raise RecordingFormatError(f"{path}: chunk at byte {pos - 9} has a corrupt "
                                   "compression name")
    rest = f.read(name_len + 8)
    compression = rest[:name_len].decode("utf-8", "replace")
    data_len = struct.unpack_from("<Q", rest, name_len)[0]
    data_at = pos + 32 + name_len + 8
    if data_at + data_len > end:
        raise RecordingFormatError(f"{path}: chunk at byte {pos - 9} claims {data_len} bytes "
                                   f"of data, its record holds {end - data_at}")
    frame = f.read(min(data_len, 32))
    try:
        if compression == "zstd":
            # zstandard allocates the frame's declared size whatever limit it is given
            declared = zstandard.frame_content_size(frame)
            if declared >= 0 and declared != uncompressed:
                raise RecordingFormatError(
                    f"{path}: chunk at byte {pos - 9}: its zstd frame declares {declared} "
                    f"bytes, the chunk {uncompressed}")
        elif compression == "lz4":
            declared = int(lz4.frame.get_frame_info(frame)["content_size"])
            if declared and declared != uncompressed:
                raise RecordingFormatError(
                    f"{path}: chunk at byte {pos - 9}: its lz4 frame declares {declared} "
                    f"bytes, the chunk {uncompressed}")
            if not declared and data_len * _LZ4_MAX_RATIO > max_chunk_bytes:
                raise RecordingFormatError(
                    f"{path}: chunk at byte {pos - 9}: an lz4 frame of {data_len} bytes "
                    "without a content size could exceed the chunk limit")
        elif compression != "":
            raise RecordingFormatError(f"{path}: chunk at byte {pos - 9} has unknown "
                                       f"compression {compression[:20]!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError, KeyError) as e:
        if isinstance(e, RecordingFormatError):
            raise
        raise RecordingFormatError(f"{path}: chunk at byte {pos - 9}: corrupt "
                                   f"{compression} frame ({e})") from None


def _check_layout(f: IO[bytes], size: int, path: Path, max_chunk_bytes: int) -> set[int]:
    """Walk the top-level records (headers only, seeking over bodies) and return where the
    chunks start; ``RecordingFormatError`` if a record overruns the file, a chunk is too
    large or inconsistent, or there is no footer followed by the closing magic."""
    f.seek(0)
    if f.read(8) != _MAGIC:
        raise RecordingFormatError(f"{path}: not an MCAP file (bad magic)")
    chunks: set[int] = set()
    pos = 8
    limit = size - len(_MAGIC)
    while True:
        if pos + 9 > limit:
            raise RecordingFormatError(f"{path}: truncated: no footer record before byte "
                                       f"{size} (an unfinished or cut recording)")
        f.seek(pos)
        opcode, length = struct.unpack("<BQ", f.read(9))
        end = pos + 9 + length
        if end > limit:
            raise RecordingFormatError(f"{path}: record 0x{opcode:02x} at byte {pos} claims "
                                       f"{length} bytes, the file has {limit - pos - 9} left "
                                       "(truncated or corrupt)")
        if opcode == _OP_CHUNK:
            _check_chunk(f, path, pos + 9, end, max_chunk_bytes)
            chunks.add(pos)
        elif opcode == _OP_FOOTER:
            f.seek(end)
            if end != limit or f.read(8) != _MAGIC:
                raise RecordingFormatError(f"{path}: the footer at byte {pos} is not followed "
                                           "by the closing magic")
            return chunks
        pos = end



class _CorruptGuard:
    """Turns what the MCAP library raises on a malformed file into RecordingFormatError."""

    def __init__(self, path: Path, doing: str) -> None:
        self.path = path
        self.doing = doing

    def __enter__(self) -> None:
        return None

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        if ev is None or isinstance(ev, RecordingFormatError):
            return
        if isinstance(ev, _MCAP_ERRORS):
            text = " ".join(str(ev).split())[:300]
            raise RecordingFormatError(f"{self.path}: corrupt MCAP recording ({self.doing}): "
                                       f"{type(ev).__name__}: {text}") from None


@dataclass
class KeyStats:
    """Per-key figures of a recording (stamps in ns)."""

    key: str
    schema: str
    count: int = 0
    bytes: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        """Messages per second between the first and the last stamp (0 for < 2 messages)."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None:
            return 0.0
        span = self.last_ns - self.first_ns
        return (self.count - 1) / (span / 1e9) if span > 0 else math.inf


class RecordingReader:
    """Read an MCAP recording written by :class:`RecordingWriter` (or any MCAP whose channels
    carry msgpack). Iterating yields ``(key, stamp_ns, data)`` in log-time order;
    :meth:`messages` gives :class:`RecordedMessage` with filtering by a Zenoh selector."""

    def __init__(self, path: str | os.PathLike[str], *,
                 max_chunk_bytes: int = MAX_CHUNK_BYTES) -> None:
        self.path = Path(path)
        self._f: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            self._open(max_chunk_bytes)
        except BaseException:
            self._f.close()
            raise

    def _open(self, max_chunk_bytes: int) -> None:
        size = os.fstat(self._f.fileno()).st_size
        with self._corrupt("opening"):
            chunks = _check_layout(self._f, size, self.path, max_chunk_bytes)
            self._f.seek(0)
            bounded = cast(IO[bytes], _BoundedFile(self._f, size, self.path))
            self._r = make_reader(bounded)
            self._summary = self._r.get_summary()
        s = self._summary
        if s is not None:
            offsets = [ci.chunk_start_offset for ci in s.chunk_indexes]
            stray = [o for o in offsets if o not in chunks]
            if stray:
                raise RecordingFormatError(f"{self.path}: a chunk index points at byte "
                                           f"{stray[0]}, where no chunk starts")
            if len(set(offsets)) != len(offsets):
                raise RecordingFormatError(f"{self.path}: several chunk indexes point at "
                                           "the same chunk")
        with self._corrupt("reading the summary"):
            self._read_summary()

    def _corrupt(self, doing: str) -> _CorruptGuard:
        return _CorruptGuard(self.path, doing)

    def _read_summary(self) -> None:
        self._keys: dict[str, str] = {}  # key -> schema name
        self._counts: dict[str, int] | None = None
        self._start_ns = self._end_ns = 0
        s = self._summary
        if s is not None:
            for ch in s.channels.values():
                sch = s.schemas.get(ch.schema_id)
                self._keys.setdefault(ch.topic, sch.name if sch is not None else "")
            if s.statistics is not None:
                counts: dict[str, int] = {}
                for cid, n in s.statistics.channel_message_counts.items():
                    t = s.channels[cid].topic
                    counts[t] = counts.get(t, 0) + n
                self._counts = counts
                self._start_ns = s.statistics.message_start_time
                self._end_ns = s.statistics.message_end_time
        if self._counts is None:  # no summary (e.g. an unfinished file): scan once
            self._scan_counts()

    def _scan_counts(self) -> None:
        counts: dict[str, int] = {}
        first = last = None
        for sch, ch, m in self._r.iter_messages(log_time_order=False):
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            self._keys.setdefault(ch.topic, sch.name if sch is not None else "")
            first = m.log_time if first is None else min(first, m.log_time)
            last = m.log_time if last is None else max(last, m.log_time)
        self._counts = counts
        self._start_ns, self._end_ns = first or 0, last or 0

    # ---- summary ---------------------------------------------------------------------------

    def keys(self, selector: str | None = None) -> list[str]:
        """The recorded keys (sorted), those intersecting ``selector`` if given."""
        ks = sorted(k for k, n in self.counts().items() if n > 0)
        if selector is None:
            return ks
        K.validate_selector(selector)
        return [k for k in ks if K.intersects(selector, k)]

    def counts(self) -> dict[str, int]:
        """Messages per key."""
        assert self._counts is not None
        return dict(self._counts)

    def count(self, key: str | None = None) -> int:
        c = self.counts()
        return sum(c.values()) if key is None else c.get(key, 0)

    def schema(self, key: str) -> str:
        """The schema name of a key's messages."""
        return self._keys[key]

    @property
    def start_ns(self) -> int:
        """Log time of the first message."""
        return self._start_ns

    @property
    def end_ns(self) -> int:
        return self._end_ns

    @property
    def duration_ns(self) -> int:
        return max(self._end_ns - self._start_ns, 0)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last message (log time)."""
        return self.duration_ns / 1e9

    def stats(self, selector: str | None = None) -> dict[str, KeyStats]:
        """Per-key count, bytes, first/last stamp and rate (reads the messages)."""
        out: dict[str, KeyStats] = {}
        for m in self.messages(selector):
            st = out.get(m.key)
            if st is None:
                st = out[m.key] = KeyStats(m.key, m.schema)
            st.count += 1
            st.bytes += len(m.data)
            st.first_ns = m.stamp_ns if st.first_ns is None else min(st.first_ns, m.stamp_ns)
            st.last_ns = m.stamp_ns if st.last_ns is None else max(st.last_ns, m.stamp_ns)
        return dict(sorted(out.items()))

    # ---- messages --------------------------------------------------------------------------

    def messages(
        self,
        selector: str | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in log-time order; ``selector`` (a Zenoh key expression) keeps the
        channels whose key intersects it; ``start_ns`` / ``end_ns`` bound the log time
        (end exclusive)."""
        topics: list[str] | None = None
        if selector is not None:
            topics = self.keys(selector)
            if not topics:
                return
        with self._corrupt("reading messages"):
            for sch, ch, m in self._iter(topics, start_ns, end_ns):
                yield RecordedMessage(
                    ch.topic, m.publish_time, m.data, m.log_time, sch.name if sch else ""
                )

    def _iter(self, topics: list[str] | None, start_ns: int | None,
              end_ns: int | None) -> Iterator[Any]:
        kw: dict[str, Any] = {}
        new_names = "starting_at" in inspect.signature(self._r.iter_messages).parameters
        if start_ns is not None:
            kw["starting_at" if new_names else "start_time"] = start_ns
        if end_ns is not None:
            kw["ending_before" if new_names else "end_time"] = end_ns
        return iter(self._r.iter_messages(topics=topics, log_time_order=True, **kw))

    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        for m in self.messages():
            yield m.key, m.stamp_ns, m.data

    @overload
    def decoded(
        self, selector: str | None = None, expected: None = None, *, max_bytes: int = ...
    ) -> Iterator[tuple[str, int, Message]]: ...

    @overload
    def decoded(
        self, selector: str | None, expected: type[M], *, max_bytes: int = ...
    ) -> Iterator[tuple[str, int, M]]: ...

    def decoded(
        self,
        selector: str | None = None,
        expected: type[Message] | None = None,
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> Iterator[tuple[str, int, Message]]:
        """``(key, stamp_ns, message)`` in log-time order, decoded (and checked against
        ``expected``); a bad message raises :class:`~octodiff.common.codec.DecodeError`
        naming its key."""
        for m in self.messages(selector):
            try:
                msg = decode(m.data, expected, max_bytes=max_bytes)
            except DecodeError as e:
                raise DecodeError(f"{m.key} @ {m.stamp_ns} ns: {e.reason}", e.schema) from None
            yield m.key, m.stamp_ns, msg

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(
        self,
        et: type[BaseException] | None,
        ev: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------------------------


class SimClock:
    """Simulated time running at ``rate`` x the wall clock from ``(wall0, sim0_ns)``:
    ``now_ns()`` is the simulated time now, ``wall_at(sim_ns)`` when a simulated instant is
    due on the wall clock. ``rate`` 0 means "as fast as possible": everything is due at once
    (and ``now_ns`` reports the last instant handed out by :meth:`advance_to`)."""

    def __init__(self, rate: float, sim0_ns: int, wall0: float,
                 wall: Callable[[], float] = time.monotonic) -> None:
        if not (rate >= 0 and math.isfinite(rate)):
            raise ValueError(f"rate must be finite and >= 0, got {rate}")
        self.rate = rate
        self.sim0_ns = sim0_ns
        self.wall0 = wall0
        self._wall = wall
        self._last_ns = sim0_ns

    def wall_at(self, sim_ns: int) -> float:
        if self.rate == 0:
            return self.wall0
        return self.wall0 + (sim_ns - self.sim0_ns) / 1e9 / self.rate

    def advance_to(self, sim_ns: int) -> None:
        self._last_ns = max(self._last_ns, sim_ns)

    def now_ns(self) -> int:
        if self.rate == 0:
            return self._last_ns
        return self.sim0_ns + int(round((self._wall() - self.wall0) * self.rate * 1e9))


@dataclass
class ReplayStats:
    """What a replay did: messages published, loops completed, the worst lateness (s)."""

    published: int = 0
    loops: int = 0
    max_late: float = 0.0
    per_key: dict[str, int] = field(default_factory=dict)


Publish = Callable[[str, bytes, int], None]


def replay(
    reader: RecordingReader,
    publish: Publish,
    rate: float = 1.0,
    loop: bool = False,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    selector: str | None = None,
    max_loops: int | None = None,
    loop_gap_ns: int | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_clock: Callable[[SimClock], None] | None = None,
    max_sleep: float = 0.25,
) -> ReplayStats:
    """Publish the recording in log-time order, each message when its stamp falls due.

    ``publish(key, data, stamp_ns)`` gets the recorded bytes unchanged; ``stamp_ns`` is the
    message's simulated time: its recorded stamp, plus ``k * period`` on the ``k``-th repeat
    when looping (``period`` = the recording's stamp span plus ``loop_gap_ns``, by default the
    median gap between consecutive messages of a key, i.e. one frame period). The payload
    keeps its original stamp. Messages whose stamp is earlier than an already published one
    go out at once (order is never changed). ``loop``: repeat until ``should_stop()`` or
    ``max_loops`` passes; ``on_clock`` receives the :class:`SimClock` before the first
    message (services can read simulated time from it). Sleeps are at most ``max_sleep`` s so
    ``should_stop`` is polled."""
    if not (rate >= 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be finite and >= 0, got {rate}")
    stats = ReplayStats()
    sim: SimClock | None = None
    offset = 0
    first_stamp: int | None = None
    last_stamp: int | None = None
    prev_by_key: dict[str, int] = {}
    gaps: list[int] = []
    passes = 0
    while True:
        any_msg = False
        for m in reader.messages(selector):
            any_msg = True
            if should_stop is not None and should_stop():
                return stats
            if passes == 0:
                p = prev_by_key.get(m.key)
                if p is not None and m.stamp_ns > p:
                    gaps.append(m.stamp_ns - p)
                prev_by_key[m.key] = m.stamp_ns
                first_stamp = m.stamp_ns if first_stamp is None else first_stamp
                last_stamp = m.stamp_ns if last_stamp is None else max(last_stamp, m.stamp_ns)
            sim_ns = m.stamp_ns + offset
            if sim is None:
                sim = SimClock(rate, sim_ns, clock(), clock)
                if on_clock is not None:
                    on_clock(sim)
            due = sim.wall_at(sim_ns)
            if rate > 0:
                while True:
                    now = clock()
                    if now >= due:
                        break
                    if should_stop is not None and should_stop():
                        return stats
                    sleep(min(due - now, max_sleep))
                stats.max_late = max(stats.max_late, clock() - due)
            sim.advance_to(sim_ns)
            publish(m.key, m.data, sim_ns)
            stats.published += 1
            stats.per_key[m.key] = stats.per_key.get(m.key, 0) + 1
        if not any_msg:
            return stats
        passes += 1
        stats.loops = passes
        if not loop or (max_loops is not None and passes >= max_loops):
            return stats
        assert first_stamp is not None and last_stamp is not None
        gap = loop_gap_ns if loop_gap_ns is not None else (
            int(statistics.median(gaps)) if gaps else 0)
        offset = passes * (last_stamp - first_stamp + gap)


# --------------------------------------------------------------------------------------------
# Simulated camera runs -> recordings
# --------------------------------------------------------------------------------------------


def record_frames(
    frames: Iterable[Any],
    writer: RecordingWriter,
    fleet: str,
    robot: str,
    *,
    color: bool = True,
    tf: bool = True,
    camera_frame: str = "camera",
    depth_scale: float = 1000.0,
    on_frame: Callable[[Any], None] | None = None,
) -> int:
    """Write :class:`~octodiff.sim_feeds.camera.Frame` objects (``render_sequence``) as wire
    messages on the robot's keys: per frame a :class:`TFMessage` of the believed transforms
    (``tf``), then the :class:`DepthImage` (``camera/depth``) and the :class:`ColorImage`
    (``camera/color``), all stamped with the frame's stamp (sim seconds; the recording stamp
    is the same instant in ns). ``on_frame`` is called after each frame (progress bars).
    Returns the number of frames written."""
    rk = K.RobotKeys(fleet, robot)
    n = 0
    for fr in frames:
        ns = _stamp_ns(fr.stamp)
        if tf and fr.transforms:
            writer.write(rk.tf, TFMessage(transforms=tuple(fr.transforms)), ns)
        writer.write(
            rk.depth,
            DepthImage(stamp=fr.stamp, frame_id=camera_frame, depth=fr.depth,
                       depth_scale=depth_scale, intrinsics=fr.intrinsics),
            ns,
        )
        if color:
            writer.write(
                rk.color,
                ColorImage(stamp=fr.stamp, frame_id=camera_frame, encoding="rgb8",
                           image=fr.colour, intrinsics=fr.intrinsics),
                ns,
            )
        n += 1
        if on_frame is not None:
            on_frame(fr)
    return n
