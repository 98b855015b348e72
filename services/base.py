"""The service framework: every octodiff service is a thin Zenoh adapter over ``common/``.

A service subclasses :class:`Service`, names itself, declares its settings and live
parameters, and in :meth:`Service.setup` says what it listens to; the framework does the
rest, identically for every service:

* **Input** (:meth:`Service.subscribe`): the Zenoh callback (on a Zenoh thread) only checks
  the payload size (over ``max_message_bytes``: refused before any decoding) and appends the
  bytes to that subscription's bounded queue (full: the oldest entry is dropped and counted).
  The service's own thread takes entries round-robin across subscriptions, decodes them with
  :func:`octodiff.common.codec.decode` against the expected type (failure: counted per key,
  logged once per key with the reason, dropped) and calls the handler (an exception: counted,
  logged once per key with its traceback; the service keeps going). Handlers, timers,
  parameter changes and service-thread queries therefore never run concurrently: a service
  needs no locks of its own.
* **Output** (:meth:`Service.publish`): encode, put with ``application/msgpack``, counted.
* **Liveliness**: a token at ``alive/<service>`` while the service runs (declared last at
  start, undeclared first at stop).
* **Status**: a queryable at ``status`` answering a :class:`ServiceStatus` (counters per key,
  parameter counts, custom metrics), from the Zenoh thread so it answers even while a handler
  is busy; optionally also published every ``status_interval`` seconds. Several services share
  a scope's ``status`` key: query it with ``consolidation=ConsolidationMode.NONE`` to get
  every reply (``?service=NAME`` selects one).
* **Live parameters**: a subscriber on ``params/<service>`` taking a :class:`ParamUpdate`
  (msgpack) or a JSON object ``{"name": value}``, validated against ``Params`` and applied
  atomically in the service thread (unknown names or bad values: rejected, counted, the old
  values kept); a queryable on the same key answers the current :class:`ParamState`.
* **Shutdown**: token, subscribers, :meth:`Service.teardown`, queryables, publishers are
  undeclared in that order and the session closed if the service opened it.

Example (``services/echo.py`` is the complete one)::

    class MapperParams(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        max_range: float = Field(4.0, gt=0)

    class MapperSettings(ServiceSettings):
        resolution: float = 0.05

    class MapperService(Service[MapperSettings, MapperParams]):
        name = "mapper"
        Settings = MapperSettings
        Params = MapperParams
        scope_kind = "robot"

        def setup(self) -> None:
            self.map = OccupancyMap(self.settings.resolution)
            self.subscribe(self.robot_keys.cloud, PointCloud, self.on_cloud)
            self.every(0.5, self.flush)

        def on_cloud(self, cloud: PointCloud, key: str) -> None:
            self.map.insert_point_cloud(..., max_range=self.params.max_range)

        def flush(self) -> None:
            self.publish(self.robot_keys.map_delta, MapDelta(...))

and one line in :data:`SERVICES` (``"mapper": "octodiff.services.mapper:MapperService"``) makes
``octodiff run mapper`` find it.
"""

from __future__ import annotations

import contextvars
import importlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any, ClassVar, Generic, Literal, Self, TypeVar, cast

import yaml
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from octodiff.common import keys as K
from octodiff.common.codec import (
    DEFAULT_MAX_BYTES,
    ZENOH_ENCODING,
    DecodeError,
    Message,
    decode,
    encode,
    summarize_validation_error,
)
from octodiff.services.session import CallbackThreads, ZenohMode, close, open_session

__all__ = [
    "SERVICES",
    "KeyCounters",
    "NoParams",
    "ParamState",
    "ParamUpdate",
    "ScopeKind",
    "Service",
    "ServiceSettings",
    "ServiceStatus",
    "ServiceThread",
    "register_service",
    "service_class",
    "service_names",
]

log = logging.getLogger("octodiff.services")

ScopeKind = Literal["robot", "worldmodel", "any"]
#: Largest live-parameter update accepted (a regions list of a few thousand boxes fits).
MAX_PARAM_BYTES = 1 << 20
_POLL_S = 0.05  # longest the service thread sleeps before looking at its stop event


# --------------------------------------------------------------------------------------------
# Wire messages of the framework
# --------------------------------------------------------------------------------------------


class KeyCounters(BaseModel):
    """Counters of one subscribed (``direction="in"``) or published (``"out"``) key."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    key: str
    direction: Literal["in", "out"]
    received: int = 0  # samples that arrived (before any check)
    handled: int = 0  # decoded and handled without an exception
    published: int = 0
    dropped: int = 0  # evicted from a full queue (the oldest goes)
    decode_errors: int = 0  # oversize, malformed, wrong schema / version / fields
    handler_errors: int = 0  # the handler raised
    queued: int = 0  # waiting in the queue now
    last_error: str | None = None
    last_at: float | None = None  # Unix time of the last sample in or out
    handler_ms_mean: float = 0.0
    handler_ms_max: float = 0.0


class ServiceStatus(Message):
    """Health of one running service instance: the reply of its ``status`` queryable (and,
    with ``status_interval`` set, published on ``status``). Totals sum the per-key counters."""

    SCHEMA: ClassVar[str] = "octodiff.ServiceStatus"
    VERSION: ClassVar[int] = 1

    fleet: str
    scope: str  # a robot name or "worldmodel"
    service: str  # the instance name used in its keys
    kind: str  # the registered service name (differs from ``service`` if renamed)
    instance: str  # unique per run (Zenoh session id + pid)
    host: str
    pid: int
    state: Literal["starting", "running", "stopping"]
    started: float  # Unix time
    uptime: float  # seconds
    stamp: float  # Unix time of this status
    received: int
    published: int
    dropped: int
    decode_errors: int
    handler_errors: int
    param_updates: int  # accepted parameter changes
    param_rejected: int
    param_revision: int
    keys: tuple[KeyCounters, ...] = ()
    metrics: dict[str, float] = Field(default_factory=dict)  # service-specific numbers


class ParamUpdate(Message):
    """Put on ``params/<service>``: new values for some live parameters (the others keep
    theirs). All or nothing: one bad value rejects the whole update."""

    SCHEMA: ClassVar[str] = "octodiff.ParamUpdate"
    VERSION: ClassVar[int] = 1

    values: dict[str, Any]
    request_id: str = Field("", max_length=128)  # echoed in ParamState.last_request_id
    source: str = Field("", max_length=256)  # who asked (for the log)


class ParamState(Message):
    """The reply of the ``params/<service>`` queryable: the current values and what became of
    the last update."""

    SCHEMA: ClassVar[str] = "octodiff.ParamState"
    VERSION: ClassVar[int] = 1

    fleet: str
    scope: str
    service: str
    values: dict[str, Any]
    revision: int  # accepted changes since start
    accepted: int
    rejected: int
    last_request_id: str = ""
    last_ok: bool | None = None  # None: no update received yet
    last_error: str | None = None
    json_schema: dict[str, Any] = Field(default_factory=dict)  # of the Params model


class NoParams(BaseModel):
    """Live parameters of a service that has none."""

    model_config = ConfigDict(frozen=True, extra="forbid")


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

_FILE_DATA: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "octodiff_settings_file", default=None)


class _FileSource(PydanticBaseSettingsSource):
    """Values read from the settings file given to :meth:`ServiceSettings.load`."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        data = _FILE_DATA.get() or {}
        return data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_FILE_DATA.get() or {})


def read_settings_file(path: str | Path) -> dict[str, Any]:
    """A YAML (or JSON, a subset) mapping of settings. A relative ``zenoh_config`` in it is
    taken relative to the file's folder."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"settings file {str(p)!r}: {e.strerror or e}") from None
    try:
        data = yaml.safe_load(text) if text.strip() else {}
    except yaml.YAMLError as e:
        raise ValueError(f"settings file {str(p)!r} is not YAML/JSON: {e}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"settings file {str(p)!r} must hold a mapping, "
                         f"got {type(data).__name__}")
    zc = data.get("zenoh_config")
    if isinstance(zc, str) and zc and not Path(zc).is_absolute():
        data["zenoh_config"] = str((p.parent / zc).resolve())
    return data


def _endpoints(v: Any) -> Any:
    if isinstance(v, str):  # env var: JSON list or comma separated
        s = v.strip()
        if s.startswith("["):
            return json.loads(s)
        return [e.strip() for e in s.split(",") if e.strip()]
    return v


class ServiceSettings(BaseSettings):
    """Settings every service takes. Sources, highest priority first: keyword arguments (the
    CLI's options), environment variables ``OCTODIFF_<FIELD>`` (``OCTODIFF_FLEET=site1``,
    ``OCTODIFF_CONNECT=tcp/10.0.0.2:7447``, lists as JSON or comma separated, mappings as
    JSON), the settings file given to :meth:`load` (YAML or JSON), the defaults. Unknown
    names in a file or in keyword arguments are errors. A service's own settings subclass this
    (and then take ``OCTODIFF_<ITS_FIELD>`` variables too)."""

    model_config = SettingsConfigDict(env_prefix="OCTODIFF_", extra="forbid",
                                      validate_default=True)

    fleet: str = "default"
    #: The robot this instance serves; ``None`` (or ``"worldmodel"``) for the fleet-wide
    #: worldmodel scope. Services with ``scope_kind = "robot"`` require one.
    robot: str | None = None
    #: The name in this instance's keys (``alive/<name>``, ``params/<name>``); default: the
    #: service's registered name. Lets two instances of one service share a scope.
    name: str | None = None
    #: A Zenoh json5 config file (``deploy/zenoh/robot.json5``); ``None``: Zenoh's defaults
    #: (a peer with multicast scouting: the one-laptop setup).
    zenoh_config: Path | None = None
    zenoh_mode: ZenohMode | None = None
    connect: Annotated[list[str], NoDecode] = Field(default_factory=list)
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list)
    multicast_scouting: bool | None = None
    #: Any other Zenoh config values, ``{"scouting/multicast/interface": "lo"}``.
    zenoh_overrides: dict[str, Any] = Field(default_factory=dict)
    #: Bounded queue of each subscription (full: the oldest is dropped).
    queue_size: int = Field(64, ge=1, le=1_000_000)
    #: Larger payloads are refused before decoding.
    max_message_bytes: int = Field(DEFAULT_MAX_BYTES, ge=64)
    #: Publish a ServiceStatus on ``status`` every this many seconds (0: only on query).
    status_interval: float = Field(0.0, ge=0.0)
    #: Initial live parameter values (validated against the service's ``Params``).
    params: dict[str, Any] = Field(default_factory=dict)

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split_endpoints(cls, v: Any) -> Any:
        return _endpoints(v)

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return str(K.validate_name(v, "fleet"))

    @field_validator("robot", "name")
    @classmethod
    def _names(cls, v: str | None) -> str | None:
        return None if v is None else K.validate_name(v)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _FileSource(settings_cls))

    @classmethod
    def load(cls, config_file: str | Path | None = None, /, **overrides: Any) -> Self:
        """Settings from ``config_file`` (YAML/JSON), the environment and ``overrides``
        (``None`` values are ignored, so CLI options that were not given do not count;
        ``params`` / ``zenoh_overrides`` mappings are merged with the file's)."""
        data = read_settings_file(config_file) if config_file is not None else {}
        given = {k: v for k, v in overrides.items() if v is not None}
        for k in ("params", "zenoh_overrides"):  # mappings merge, the override's keys win
            if isinstance(given.get(k), Mapping) and isinstance(data.get(k), Mapping):
                given[k] = {**data[k], **given[k]}
        token = _FILE_DATA.set(data)
        try:
            return cls(**given)
        finally:
            _FILE_DATA.reset(token)


# --------------------------------------------------------------------------------------------
# Internals: counters, the inbox
# --------------------------------------------------------------------------------------------


@dataclass
class _Stats:
    key: str
    direction: Literal["in", "out"]
    received: int = 0
    handled: int = 0
    published: int = 0
    dropped: int = 0
    decode_errors: int = 0
    handler_errors: int = 0
    last_error: str | None = None
    last_at: float | None = None
    handler_s: float = 0.0
    handler_s_max: float = 0.0


_ITEM = tuple[str, bytes]  # (concrete key, payload)


@dataclass(eq=False)
class _Subscription:
    key: str
    expected: type[Message]
    handler: Callable[[Any, str], None]
    queue: deque[_ITEM]
    maxlen: int
    stats: _Stats
    zsub: Any = None  # zenoh.Subscriber


@dataclass(eq=False)
class _Timer:
    period: float
    fn: Callable[[], None]
    stats: _Stats
    due: float


@dataclass
class _Inbox:
    """Bounded per-subscription queues plus a control queue, one condition, round-robin."""

    cond: threading.Condition = field(default_factory=lambda: threading.Condition(
        threading.Lock()))
    subs: list[_Subscription] = field(default_factory=list)
    control: deque[Callable[[], None]] = field(default_factory=lambda: deque(maxlen=1024))
    rr: int = 0

    def put(self, sub: _Subscription, item: _ITEM) -> None:
        with self.cond:
            if len(sub.queue) >= sub.maxlen:
                sub.stats.dropped += 1  # deque(maxlen) evicts the oldest on append
            sub.queue.append(item)
            self.cond.notify()

    def put_control(self, fn: Callable[[], None]) -> bool:
        with self.cond:
            if len(self.control) >= (self.control.maxlen or 0):
                return False
            self.control.append(fn)
            self.cond.notify()
            return True

    def get(self, timeout: float) -> tuple[_Subscription | None, Any] | None:
        with self.cond:
            for _ in range(2):
                if self.control:
                    return None, self.control.popleft()
                n = len(self.subs)
                for i in range(n):
                    s = self.subs[(self.rr + i) % n]
                    if s.queue:
                        self.rr = (self.rr + i + 1) % n
                        return s, s.queue.popleft()
                if timeout <= 0 or not self.cond.wait(timeout):
                    return None
            return None

    def clear(self) -> None:
        with self.cond:
            for s in self.subs:
                s.queue.clear()
            self.control.clear()


# --------------------------------------------------------------------------------------------
# The service
# --------------------------------------------------------------------------------------------

S = TypeVar("S", bound=ServiceSettings)
P = TypeVar("P", bound=BaseModel)
M = TypeVar("M", bound=Message)


def _summary(e: ValidationError) -> str:
    return summarize_validation_error(e, root="(params)")


class Service(Generic[S, P]):
    """Base of every service; see the module docstring. Subclasses set :attr:`name`,
    :attr:`Settings`, :attr:`Params` (and :attr:`scope_kind`), parametrise the generic for
    typing (``Service[MySettings, MyParams]``) and override :meth:`setup` (and optionally
    :meth:`on_params`, :meth:`teardown`).

    ``session``: share an open Zenoh session (``run_many``); the service then undeclares what
    it declared but leaves the session open. Otherwise :meth:`run` opens one from the
    settings and closes it at the end. A service instance runs once."""

    name: ClassVar[str]
    Settings: ClassVar[type[ServiceSettings]] = ServiceSettings
    Params: ClassVar[type[BaseModel]] = NoParams
    #: ``robot``: needs ``settings.robot``; ``worldmodel``: always the fleet scope;
    #: ``any``: the robot if one is set, else the worldmodel scope.
    scope_kind: ClassVar[ScopeKind] = "any"

    def __init__(self, settings: S | None = None, *, session: zenoh.Session | None = None
                 ) -> None:
        cls = type(self)
        if not isinstance(getattr(cls, "name", None), str):
            raise TypeError(f"{cls.__name__} must set the class attribute `name`")
        if settings is None:
            settings = cast(S, cls.Settings.load())
        if not isinstance(settings, cls.Settings):
            raise TypeError(f"{cls.__name__} takes {cls.Settings.__name__}, got "
                            f"{type(settings).__name__}")
        self.settings: S = settings
        self.instance_name = K.validate_name(settings.name or cls.name, "service name")
        self.scope = self._resolve_scope(settings)
        self.keys: K.RobotKeys | K.WorldModelKeys = (
            K.WorldModelKeys(settings.fleet) if self.scope == K.WORLDMODEL
            else K.RobotKeys(settings.fleet, self.scope))
        self.log = logging.getLogger(f"octodiff.services.{self.instance_name}")
        try:
            self._params: P = cast(P, cls.Params.model_validate(dict(settings.params)))
        except ValidationError as e:
            raise ValueError(f"{self.instance_name}: bad initial params: {_summary(e)}"
                             ) from None
        self._shared_session = session
        self._session: zenoh.Session | None = session
        self._lock = threading.Lock()  # counters and params snapshot
        self._inbox = _Inbox()
        self._subs: list[_Subscription] = []
        self._timers: list[_Timer] = []
        self._publishers: dict[str, Any] = {}
        self._out: dict[str, _Stats] = {}
        self._queryables: list[Any] = []
        self._query_stats: list[_Stats] = []
        self._control_subs: list[Any] = []
        self._token: Any = None
        self._cb_threads = CallbackThreads()
        self._logged: set[str] = set()
        self._metrics: dict[str, float] = {}
        self._state: Literal["starting", "running", "stopping"] = "starting"
        self._started = time.time()
        self._instance_id = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._param_revision = 0
        self._param_accepted = 0
        self._param_rejected = 0
        self._param_last: tuple[str, bool | None, str | None] = ("", None, None)
        self._ran = False
        self._in_setup = False
        self.ready = threading.Event()  # set once everything is declared
        self.stopped = threading.Event()  # set when run() has cleaned up

    # ---- identity ---------------------------------------------------------------------------

    @classmethod
    def _resolve_scope(cls, s: ServiceSettings) -> str:
        robot = s.robot
        if cls.scope_kind == "worldmodel":
            return str(K.WORLDMODEL)
        if cls.scope_kind == "robot":
            if robot is None or robot == K.WORLDMODEL:
                raise ValueError(f"service {cls.name!r} runs per robot: set `robot`")
            return robot
        return K.WORLDMODEL if robot is None else robot

    @property
    def robot_keys(self) -> K.RobotKeys:
        """The keys of this service's robot (``RuntimeError`` in the worldmodel scope)."""
        if isinstance(self.keys, K.RobotKeys):
            return self.keys
        raise RuntimeError(f"{self.instance_name} runs in the worldmodel scope, not a robot's")

    @property
    def worldmodel_keys(self) -> K.WorldModelKeys:
        """The fleet's World Model keys (from any scope: robots talk to the planner too)."""
        return K.WorldModelKeys(self.settings.fleet)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the service is not running")
        return self._session

    @property
    def params(self) -> P:
        """The current live parameters (replaced, never mutated, by an update)."""
        return self._params

    def resolve_key(self, key: str) -> str:
        """``key`` if it starts with ``octodiff/`` (absolute), else the key of that path
        under this service's scope (``"echo/in"`` -> ``octodiff/<fleet>/<scope>/echo/in``)."""
        k = key if key.startswith(K.PREFIX + "/") else \
            f"{K.PREFIX}/{self.settings.fleet}/{self.scope}/{key.strip('/')}"
        return str(K.validate_selector(k))

    # ---- hooks ------------------------------------------------------------------------------

    def setup(self) -> None:
        """Declare subscriptions, publishers, queryables and timers (session is open)."""

    def on_params(self, old: P, new: P) -> None:
        """Called in the service thread after a parameter change; raise to reject it (the
        old values come back)."""

    def teardown(self) -> None:
        """Called at stop after the subscribers are gone; publishing still works."""

    # ---- helpers for subclasses -------------------------------------------------------------

    def subscribe(self, key: str, expected: type[M], handler: Callable[[M, str], None], *,
                  queue_size: int | None = None) -> None:
        """Decode messages of type ``expected`` on ``key`` (a key expression; relative keys
        are under the scope) and call ``handler(message, concrete_key)`` in the service
        thread. ``queue_size`` overrides ``settings.queue_size`` for this subscription (1:
        only the newest sample matters)."""
        self._need_setup("subscribe")
        k = self.resolve_key(key)
        n = queue_size if queue_size is not None else self.settings.queue_size
        if n < 1:
            raise ValueError("queue_size must be at least 1")
        sub = _Subscription(k, expected, cast(Callable[[Any, str], None], handler),
                            deque(maxlen=n), n, _Stats(k, "in"))
        limit = self.settings.max_message_bytes
        inbox, lock = self._inbox, self._lock

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: never block
            try:
                if sample.kind != zenoh.SampleKind.PUT:
                    return
                size = len(sample.payload)
                key = str(sample.key_expr)
                with lock:
                    sub.stats.received += 1
                    sub.stats.last_at = time.time()
                if size > limit:  # refused before decoding
                    reason = f"payload of {size} bytes is over the limit of {limit}"
                    with lock:
                        sub.stats.decode_errors += 1
                        sub.stats.last_error = f"{key}: {reason}"
                    self._log_once(key, "dropped oversize message", reason)
                    return
                inbox.put(sub, (key, sample.payload.to_bytes()))
            except Exception:  # never raise into Zenoh
                self.log.exception("subscriber callback on %s", k)

        with self._inbox.cond:
            self._inbox.subs.append(sub)
        self._subs.append(sub)
        sub.zsub = self._cb_threads.declare(self.session.declare_subscriber, k, on_sample)

    def publish(self, key: str, message: Message) -> None:
        """Encode ``message`` and put it on ``key`` (relative keys are under the scope)."""
        self.publish_bytes(key, encode(message, max_bytes=self.settings.max_message_bytes))

    def publish_bytes(self, key: str, data: bytes) -> None:
        """Put an already encoded message on ``key`` (counted like :meth:`publish`)."""
        k = self.resolve_key(key)
        pub = self._publisher(k)
        with self._lock:  # counted first: whoever receives it sees the count
            st = self._out[k]
            st.published += 1
            st.last_at = time.time()
        try:
            pub.put(data)
        except Exception:
            with self._lock:
                st.published -= 1
            raise

    def declare_publisher(self, key: str) -> None:
        """Declare the publisher of ``key`` now rather than at the first :meth:`publish` (lets
        Zenoh route it before the first sample, and shows the key in the status)."""
        self._publisher(self.resolve_key(key))

    def queryable(self, key: str, handler: Callable[[zenoh.Query], Message | None]) -> None:
        """Answer queries on ``key`` in the service thread: ``handler(query)`` returns the
        reply message (sent on the queryable's key) or ``None`` (no reply); an exception
        replies an error. The queryable's key must be concrete."""
        self._need_setup("queryable")
        k = self.resolve_key(key)
        st = _Stats(k, "in")
        self._query_stats.append(st)

        def serve(query: zenoh.Query) -> None:  # service thread
            t0 = time.perf_counter()
            try:
                msg = handler(query)
                if msg is not None:
                    query.reply(k, encode(msg, max_bytes=self.settings.max_message_bytes),
                                encoding=zenoh.Encoding(ZENOH_ENCODING))
                ok = True
            except Exception as e:
                ok = False
                self._count_handler_error(st, k, e)
                try:
                    query.reply_err(f"{type(e).__name__}: {e}")
                except Exception:
                    pass
            finally:
                cast(Any, query).drop()
            dt = time.perf_counter() - t0
            with self._lock:
                st.handled += ok
                st.handler_s += dt
                st.handler_s_max = max(st.handler_s_max, dt)

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread
            with self._lock:
                st.received += 1
                st.last_at = time.time()
            if not self._inbox.put_control(lambda: serve(query)):
                with self._lock:
                    st.dropped += 1
                query.reply_err("busy")
                cast(Any, query).drop()

        self._queryables.append(
            self._cb_threads.declare(self.session.declare_queryable, k, on_query))

    def every(self, period: float, fn: Callable[[], None]) -> None:
        """Call ``fn()`` in the service thread every ``period`` seconds (first call one period
        after start; a slow call delays, never piles up)."""
        self._need_setup("every")
        if period <= 0:
            raise ValueError("period must be positive")
        name = f"timer:{getattr(fn, '__name__', 'fn')}"
        self._timers.append(_Timer(period, fn, _Stats(name, "in"), time.monotonic() + period))

    def queued(self, key: str) -> int:
        """Messages waiting in the queue of this service's subscription(s) on ``key``: a
        handler can leave work to the next message that would redo it (coalescing)."""
        k = self.resolve_key(key)
        with self._inbox.cond:
            return sum(len(s.queue) for s in self._subs if s.key == k)

    def set_metric(self, name: str, value: float) -> None:
        """A service-specific number reported in the status (``cycle_ms``, ``leaves``)."""
        with self._lock:
            self._metrics[name] = float(value)

    # ---- live parameters --------------------------------------------------------------------

    def apply_params(self, values: Mapping[str, Any], *, request_id: str = "",
                     source: str = "") -> tuple[bool, str | None]:
        """Validate ``values`` (a subset of the parameters) and apply them all or none. Run
        in the service thread (the framework does; tests may call it on a stopped service).
        Returns ``(accepted, error)``."""
        err: str | None = None
        old = self._params
        new: P | None = None
        if not isinstance(values, Mapping):
            err = f"a parameter update is a mapping of name to value, got {type(values).__name__}"
        else:
            fields = type(self).Params.model_fields
            unknown = sorted(str(n) for n in values if n not in fields)
            if unknown:
                err = (f"unknown parameter(s) {', '.join(unknown)} (known: "
                       f"{', '.join(fields) or 'none'})")
            else:
                try:
                    new = cast(P, type(self).Params.model_validate(
                        {**old.model_dump(), **dict(values)}))
                except ValidationError as e:
                    err = _summary(e)
        if new is not None:
            with self._lock:
                self._params = new
            try:
                self.on_params(old, new)
            except Exception as e:
                with self._lock:
                    self._params = old
                err = f"refused by the service: {type(e).__name__}: {e}"
                new = None
        ok = new is not None
        with self._lock:
            if ok:
                self._param_revision += 1
                self._param_accepted += 1
            else:
                self._param_rejected += 1
            self._param_last = (request_id, ok, err)
        who = f" from {source}" if source else ""
        if ok:
            self.log.info("params%s: %s", who, json.dumps(dict(values), default=str)[:400])
        else:
            self.log.warning("params%s rejected (old values kept): %s", who, err)
        return ok, err

    def _on_param_payload(self, data: bytes, encoding: str) -> None:  # service thread
        values: Any
        rid = source = ""
        head = data.lstrip()[:1]
        try:
            if "json" in encoding or head == b"{":
                values = json.loads(data.decode("utf-8"))
            else:
                upd = decode(data, ParamUpdate, max_bytes=MAX_PARAM_BYTES)
                values, rid, source = upd.values, upd.request_id, upd.source
        except (DecodeError, ValueError) as e:
            values = None
            err = f"not a ParamUpdate or a JSON object: {e}"
            with self._lock:
                self._param_rejected += 1
                self._param_last = ("", False, err)
            self.log.warning("params rejected: %s", err)
            return
        self.apply_params(values, request_id=rid, source=source)

    def param_state(self) -> ParamState:
        """The current parameters and the outcome of the last update."""
        with self._lock:
            p = self._params
            rid, ok, err = self._param_last
            rev, acc, rej = self._param_revision, self._param_accepted, self._param_rejected
        try:
            schema = type(self).Params.model_json_schema()
        except Exception:
            schema = {}
        return ParamState(fleet=self.settings.fleet, scope=self.scope,
                          service=self.instance_name, values=p.model_dump(mode="json"),
                          revision=rev, accepted=acc, rejected=rej, last_request_id=rid,
                          last_ok=ok, last_error=err, json_schema=schema)

    # ---- status -----------------------------------------------------------------------------

    def status(self) -> ServiceStatus:
        """A snapshot of the counters (thread-safe)."""
        now = time.time()
        with self._lock, self._inbox.cond:
            rows = [(s.stats, len(s.queue)) for s in self._subs]
            rows += [(t.stats, 0) for t in self._timers]
            rows += [(st, 0) for st in self._query_stats]
            rows += [(st, 0) for st in self._out.values()]
            counters = tuple(
                KeyCounters(key=st.key, direction=st.direction, received=st.received,
                            handled=st.handled, published=st.published, dropped=st.dropped,
                            decode_errors=st.decode_errors, handler_errors=st.handler_errors,
                            queued=q, last_error=st.last_error, last_at=st.last_at,
                            handler_ms_mean=1e3 * st.handler_s / st.handled if st.handled
                            else 0.0, handler_ms_max=1e3 * st.handler_s_max)
                for st, q in rows)
            metrics = dict(self._metrics)
            state = self._state
            pu, pr, rev = self._param_accepted, self._param_rejected, self._param_revision
        return ServiceStatus(
            fleet=self.settings.fleet, scope=self.scope, service=self.instance_name,
            kind=type(self).name, instance=self._instance_id, host=socket.gethostname(),
            pid=os.getpid(), state=state, started=self._started,
            uptime=max(0.0, now - self._started), stamp=now,
            received=sum(c.received for c in counters if c.direction == "in"),
            published=sum(c.published for c in counters),
            dropped=sum(c.dropped for c in counters),
            decode_errors=sum(c.decode_errors for c in counters),
            handler_errors=sum(c.handler_errors for c in counters),
            param_updates=pu, param_rejected=pr, param_revision=rev,
            keys=counters, metrics=metrics)

    # ---- lifecycle --------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Start, serve until ``stop`` is set, shut down cleanly (also on an exception,
        which is re-raised)."""
        if self._ran:
            raise RuntimeError("a Service instance runs once; make a new one")
        self._ran = True
        try:
            self._start()
            self._loop(stop)
        finally:
            self._shutdown()

    def _start(self) -> None:
        self._started = time.time()
        if self._session is None:
            self._session = open_session(self.settings)
        s = self._session
        self._instance_id = f"{s.zid()}-{os.getpid()}"
        pk = self.keys.params(self.instance_name)
        declare = self._cb_threads.declare
        self._control_subs.append(declare(s.declare_subscriber, pk, self._on_param_sample))
        self._queryables.append(declare(s.declare_queryable, pk, self._on_param_query))
        self._queryables.append(declare(s.declare_queryable, self.keys.status,
                                        self._on_status_query))
        self._in_setup = True
        try:
            self.setup()
        finally:
            self._in_setup = False
        if self.settings.status_interval > 0:
            self.every(self.settings.status_interval, self._publish_status)
        self._token = s.liveliness().declare_token(self.keys.alive(self.instance_name))
        with self._lock:
            self._state = "running"
        self.ready.set()
        self.log.info("%s running in %s/%s", self.instance_name, self.settings.fleet,
                      self.scope)

    def _loop(self, stop: threading.Event) -> None:
        inbox = self._inbox
        while not stop.is_set():
            now = time.monotonic()
            wait = _POLL_S
            for t in self._timers:
                if now >= t.due:
                    self._run_timer(t)
                    t.due = max(t.due + t.period, time.monotonic())
                wait = min(wait, t.due - time.monotonic())
            got = inbox.get(max(0.0, wait))
            if got is None:
                continue
            sub, item = got
            if sub is None:
                item()  # control: param update, service-thread query
            else:
                self._dispatch(sub, item)

    def _dispatch(self, sub: _Subscription, item: _ITEM) -> None:
        key, data = item
        st = sub.stats
        try:
            msg = decode(data, sub.expected, max_bytes=self.settings.max_message_bytes)
        except DecodeError as e:
            with self._lock:
                st.decode_errors += 1
                st.last_error = f"{key}: {e}"
            self._log_once(key, "dropped undecodable message", str(e))
            return
        t0 = time.perf_counter()
        try:
            sub.handler(msg, key)
        except Exception as e:
            self._count_handler_error(st, key, e)
            return
        dt = time.perf_counter() - t0
        with self._lock:
            st.handled += 1
            st.handler_s += dt
            st.handler_s_max = max(st.handler_s_max, dt)

    def _run_timer(self, t: _Timer) -> None:
        t0 = time.perf_counter()
        try:
            t.fn()
        except Exception as e:
            self._count_handler_error(t.stats, t.stats.key, e)
            return
        dt = time.perf_counter() - t0
        with self._lock:
            t.stats.handled += 1
            t.stats.handler_s += dt
            t.stats.handler_s_max = max(t.stats.handler_s_max, dt)

    def _count_handler_error(self, st: _Stats, key: str, e: Exception) -> None:
        with self._lock:
            st.handler_errors += 1
            st.last_error = f"{key}: {type(e).__name__}: {e}"[:1000]
        tag = "handler:" + key
        if tag not in self._logged and len(self._logged) < 10_000:
            self._logged.add(tag)
            self.log.error("handler error on %s (logged once per key; counted in the status)",
                           key, exc_info=e)

    def _log_once(self, key: str, what: str, reason: str) -> None:
        if key in self._logged or len(self._logged) >= 10_000:
            return
        self._logged.add(key)
        self.log.warning("%s on %s: %s (logged once per key; counted in the status)",
                         what, key, reason)

    def _shutdown(self) -> None:
        with self._lock:
            self._state = "stopping"
        self.ready.clear()
        s = self._session

        def undeclare(obj: Any, what: str) -> None:
            try:
                obj.undeclare()
            except Exception as e:
                self.log.debug("undeclare %s: %s", what, e)

        try:
            if self._token is not None:
                undeclare(self._token, "liveliness token")
                self._token = None
            for sub in self._subs:
                if sub.zsub is not None:
                    undeclare(sub.zsub, sub.key)
                    sub.zsub = None
            for cs in self._control_subs:
                undeclare(cs, "params subscriber")
            self._control_subs.clear()
            self._inbox.clear()
            if s is not None:
                if self.settings.status_interval > 0:
                    try:
                        self._publish_status()
                    except Exception:
                        pass
                try:
                    self.teardown()
                except Exception:
                    self.log.exception("teardown")
            for q in self._queryables:
                undeclare(q, "queryable")
            self._queryables.clear()
            for k, p in self._publishers.items():
                undeclare(p, k)
            self._publishers.clear()
        finally:
            if s is not None and self._shared_session is None:
                try:
                    close(s)
                except Exception as e:
                    self.log.debug("session close: %s", e)
                self._session = None
            if not self._cb_threads.join(2.0):
                self.log.warning("Zenoh callback threads still running after stop")
            self.stopped.set()
            self.log.info("%s stopped", self.instance_name)

    # ---- framework callbacks (Zenoh threads) ------------------------------------------------

    def _on_param_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if len(sample.payload) > MAX_PARAM_BYTES:
                with self._lock:
                    self._param_rejected += 1
                    self._param_last = ("", False, "parameter update over the size limit")
                return
            data = sample.payload.to_bytes()
            enc = str(sample.encoding)
            if not self._inbox.put_control(lambda: self._on_param_payload(data, enc)):
                with self._lock:
                    self._param_rejected += 1
        except Exception:
            self.log.exception("params callback")

    def _on_param_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.params(self.instance_name), encode(self.param_state()),
                        encoding=zenoh.Encoding(ZENOH_ENCODING))
        except Exception:
            self.log.exception("params query")

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            want = query.parameters.get("service")
            if want is not None and want != self.instance_name:
                return
            query.reply(self.keys.status, encode(self.status()),
                        encoding=zenoh.Encoding(ZENOH_ENCODING))
        except Exception:
            self.log.exception("status query")

    def _publish_status(self) -> None:
        s = self._session
        if s is not None:
            s.put(self.keys.status, encode(self.status()),
                  encoding=zenoh.Encoding(ZENOH_ENCODING))

    def _publisher(self, k: str) -> Any:
        pub = self._publishers.get(k)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(k)
                if pub is None:
                    cc = (zenoh.CongestionControl.DROP if K.drops_under_congestion(k)
                          else zenoh.CongestionControl.BLOCK)
                    pub = self.session.declare_publisher(
                        k, encoding=zenoh.Encoding(ZENOH_ENCODING), congestion_control=cc)
                    self._publishers[k] = pub
                    self._out.setdefault(k, _Stats(k, "out"))
        return pub

    def _need_setup(self, what: str) -> None:
        if not self._in_setup:
            raise RuntimeError(f"{what}() belongs in setup()")


# --------------------------------------------------------------------------------------------
# Running a service in a thread
# --------------------------------------------------------------------------------------------


class ServiceThread:
    """A service running in a thread of this process (tests, :func:`run_many`)::

        with ServiceThread(EchoService(settings)) as t:   # started and ready
            ...
        # stopped and cleaned up here
    """

    def __init__(self, service: Service[Any, Any], stop: threading.Event | None = None
                 ) -> None:
        self.service = service
        self.stop_event = stop if stop is not None else threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, daemon=True,
                                       name=f"svc-{service.instance_name}")

    def _main(self) -> None:
        try:
            self.service.run(self.stop_event)
        except BaseException as e:
            self.error = e
            self.service.log.error("service %s failed: %s: %s", self.service.instance_name,
                                   type(e).__name__, e)

    def start(self, ready_timeout: float = 10.0) -> Self:
        """Start and wait until the service is ready; raise its error if it failed."""
        self.thread.start()
        deadline = time.monotonic() + ready_timeout
        while time.monotonic() < deadline:
            if self.service.ready.wait(0.02):
                return self
            if not self.thread.is_alive():
                break
        if self.error is not None:
            raise self.error
        if not self.thread.is_alive():
            raise RuntimeError(f"service {self.service.instance_name} ended during start")
        raise TimeoutError(f"service {self.service.instance_name} not ready after "
                           f"{ready_timeout} s")

    def stop(self, timeout: float = 5.0) -> bool:
        """Ask the service to stop and wait; True if its thread ended in time."""
        self.stop_event.set()
        if self.thread.is_alive():
            self.thread.join(timeout)
        return not self.thread.is_alive()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------

#: Services by name: ``"module:Class"`` targets imported on first use (only the service that
#: runs is imported). Real services add their line here: ingest, mapper, comparator,
#: clusterer, worldmodel, viz. Other distributions can add theirs with an entry point in the
#: ``octodiff.services`` group.
SERVICES: dict[str, str | type[Service[Any, Any]]] = {
    "echo": "octodiff.services.echo:EchoService",
    "ingest": "octodiff.services.ingest:IngestService",
    "mapper": "octodiff.services.mapper:MapperService",
    "comparator": "octodiff.services.comparator:ComparatorService",
    "clusterer": "octodiff.services.clusterer:ClustererService",
    "worldmodel": "octodiff.services.worldmodel:WorldModelService",
    "viz": "octodiff.services.viz:VizService",
}
#: Names that are not services (``octodiff.services.runner router`` runs the Zenoh router).
RESERVED_NAMES = frozenset({"router"})
_EP_GROUP = "octodiff.services"


def register_service(name: str, target: str | type[Service[Any, Any]]) -> None:
    """Add a service: ``target`` is the class or ``"module:Class"``."""
    K.validate_name(name, "service name")
    if name in RESERVED_NAMES:
        raise ValueError(f"{name!r} is reserved")
    SERVICES[name] = target


def _entry_points() -> dict[str, str]:
    try:
        return {ep.name: ep.value for ep in entry_points(group=_EP_GROUP)}
    except Exception:
        return {}


def service_names() -> list[str]:
    """Every known service name (built in, registered, entry points)."""
    return sorted(set(SERVICES) | set(_entry_points()))


def service_class(name: str) -> type[Service[Any, Any]]:
    """The class of service ``name``; ``KeyError`` naming the known ones if there is none."""
    target = SERVICES.get(name)
    if target is None:
        target = _entry_points().get(name)
    if target is None:
        raise KeyError(f"unknown service {name!r} (known: {', '.join(service_names())})")
    if isinstance(target, str):
        mod, _, attr = target.partition(":")
        cls = getattr(importlib.import_module(mod), attr)
    else:
        cls = target
    if not (isinstance(cls, type) and issubclass(cls, Service)):
        raise TypeError(f"service {name!r} -> {target!r} is not a Service subclass")
    return cls
