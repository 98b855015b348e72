"""A robot's replica on its per-delta path: decode's fast path (no non-finite walk when the
payload holds no non-finite float) gives the same messages as the fully checked path, every
non-finite float anywhere in a delta is still refused, and a malformed delta is counted and
dropped without touching the replica (gaps still go to a ``since`` repair)."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest

from octodiff.common.codec import (
    _WIRE,
    DecodeError,
    _check_tree,
    _unpack,
    decode,
    encode,
)
from octodiff.common.scene_graph import SceneNode
from octodiff.common.worldmodel import Rejection, WorldModel
from octodiff.common.worldmodel_messages import (
    EventKind,
    ObjectEvent,
    WorldModelDelta,
    WorldModelState,
    WorldModelUpdate,
)
from octodiff.services.worldmodel import WorldModelReplica
from octodiff.sim_feeds.world_model import sample_world_model

KINDS = (EventKind.MISSING, EventKind.RETURNED, EventKind.MOVED, EventKind.EMPTIED,
         EventKind.FILLED, EventKind.EXTRA, EventKind.OBSTACLE)


def random_updates(seed: int, n: int) -> tuple[WorldModel, list[WorldModelUpdate]]:
    """An authority fed ``n`` accepted random events (every writing kind), and its updates."""
    rng = np.random.default_rng(seed)
    wm = WorldModel(sample_world_model(), fleet="f")
    ids = wm.graph.ids()
    out: list[WorldModelUpdate] = []
    t = 100.0
    while len(out) < n:
        t += float(rng.uniform(0.1, 2.0))
        kind = KINDS[int(rng.integers(len(KINDS)))]
        removed = [n.id for n in wm.graph if n.state == "removed"]
        pool = removed if kind is EventKind.RETURNED and removed else ids
        oid = None if kind in (EventKind.EXTRA, EventKind.OBSTACLE) else \
            pool[int(rng.integers(len(pool)))]
        e = ObjectEvent(kind=kind, object_id=oid, name="box", parent=ids[int(rng.integers(
            len(ids)))] if oid is None else None,
            center=tuple(float(x) for x in rng.uniform(-5, 5, 3)),
            size=tuple(float(x) for x in rng.uniform(0.05, 0.6, 3)),
            delta=tuple(float(x) for x in rng.uniform(-0.3, 0.3, 3)),
            volume=float(rng.uniform(0, 0.1)), confidence=float(rng.uniform(0.5, 1)),
            sources=(f"r{int(rng.integers(100)):03d}",), observations=3,
            first_seen=t - 1, last_seen=t)
        u = wm.accept(e, stamp=t)
        if not isinstance(u, Rejection):
            out.append(u)
    return wm, out


def deltas(updates: list[WorldModelUpdate], rng: np.random.Generator
           ) -> Iterator[WorldModelDelta]:
    """The updates in deltas of 1-3 updates each, in order."""
    i = 0
    while i < len(updates):
        k = int(rng.integers(1, 4))
        ups = tuple(updates[i:i + k])
        yield WorldModelDelta(fleet="f", from_revision=ups[0].revision - 1,
                              to_revision=ups[-1].revision, updates=ups,
                              stamp=float(rng.uniform(0, 1e6)))
        i += k


def float_paths(obj: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if type(obj) is float:
        yield path
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from float_paths(v, (*path, k))
    elif isinstance(obj, tuple | list):
        for i, v in enumerate(obj):
            yield from float_paths(v, (*path, i))


def set_path(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: set_path(obj[head], rest, value)}
    items = list(obj)
    items[head] = set_path(items[head], rest, value)
    return tuple(items)


def test_fast_decode_gives_what_the_fully_checked_path_gives() -> None:
    _, updates = random_updates(seed=7, n=60)
    kinds = {u.event.kind for u in updates if u.event is not None}
    assert kinds == set(KINDS)  # every writing kind travelled
    for d in deltas(updates, np.random.default_rng(7)):
        data = encode(d)
        raw = _unpack(data, len(data))
        assert _check_tree(raw) is True  # all finite: decode skips the models' walk
        fast = decode(data, WorldModelDelta)
        fields = {k: v for k, v in raw.items() if k not in ("schema", "version")}
        checked = WorldModelDelta.model_validate(fields, strict=True, context={_WIRE: True})
        assert fast == checked == d


def test_a_nonfinite_float_anywhere_in_a_delta_is_refused() -> None:
    _, updates = random_updates(seed=3, n=6)
    d = WorldModelDelta(fleet="f", from_revision=0, to_revision=6, updates=tuple(updates))
    raw = msgpack.unpackb(encode(d), use_list=False, raw=False)
    paths = list(float_paths(raw))
    assert len(paths) > 50 and max(len(p) for p in paths) >= 6  # deep inside the nodes too
    rng = np.random.default_rng(3)
    for i in rng.choice(len(paths), 40, replace=False):
        for bad in (math.nan, math.inf, -math.inf):
            data = msgpack.packb(set_path(raw, paths[i], bad), use_bin_type=True)
            assert _check_tree(msgpack.unpackb(data, use_list=False, raw=False)) is False
            with pytest.raises(DecodeError, match="WorldModelDelta"):
                decode(data, WorldModelDelta)


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


class _Reply:
    def __init__(self, data: bytes) -> None:
        self.ok = _Sample(data)


class _Session:
    """Answers ``worldmodel/state`` queries from ``wm`` (``since=`` or the state)."""

    def __init__(self, wm: WorldModel) -> None:
        self.wm = wm
        self.queries: list[str] = []
        self.lock = threading.Lock()

    def get(self, selector: str, timeout: float = 0.0) -> list[_Reply]:
        with self.lock:
            self.queries.append(selector)
            if "?since=" in selector:
                d = self.wm.since(int(selector.split("?since=")[1]))
                if d is not None:
                    return [_Reply(encode(d))]
            return [_Reply(encode(self.wm.state()))]


def _replica(session: _Session, start: WorldModelState) -> WorldModelReplica:
    model = WorldModel(fleet="f")
    model.load_state(start)
    return WorldModelReplica(session, "f", poll_period=0, model=model)  # type: ignore[arg-type]


def test_malformed_deltas_are_counted_and_dropped_and_gaps_repaired() -> None:
    auth, updates = random_updates(seed=11, n=8)
    base = WorldModel(sample_world_model(), fleet="f")
    session = _Session(auth)
    rep = _replica(session, base.state())
    good = [encode(WorldModelDelta(fleet="f", from_revision=u.revision - 1,
                                   to_revision=u.revision, updates=(u,))) for u in updates]
    rep._on_delta(_Sample(good[0]))  # type: ignore[arg-type]
    assert rep.revision == 1 and rep.errors == 0
    before = rep.model.state()

    raw = msgpack.unpackb(good[1], use_list=False, raw=False)
    node0 = ("updates", 0, "nodes", 0)
    bad_payloads = [
        good[1][:-7],  # truncated
        good[1] + b"\x00",  # trailing byte
        msgpack.packb(set_path(raw, (*node0, "stamp"), math.nan), use_bin_type=True),
        msgpack.packb(set_path(raw, (*node0, "origin", "xyz", 2), math.inf),
                      use_bin_type=True),
        msgpack.packb(set_path(raw, (*node0, "state"), "gone"), use_bin_type=True),
        msgpack.packb(set_path(raw, (*node0, "id"), ""), use_bin_type=True),
        msgpack.packb(set_path(raw, ("updates", 0, "revision"), "2"), use_bin_type=True),
        msgpack.packb({**raw, "schema": "octodiff.WorldModelState"}, use_bin_type=True),
    ]
    for i, data in enumerate(bad_payloads, 1):
        rep._on_delta(_Sample(data))  # type: ignore[arg-type]
        assert rep.errors == i and rep.resyncs == 0
        assert rep.model.revision == 1 and rep.model.state() == before

    # decodes, but does not fit the tree: an unknown parent (a ValueError of the apply)
    orphan = SceneNode(id="nowhere/box", name="box", parent="nowhere", revision=2)
    bad_tree = WorldModelDelta(fleet="f", from_revision=1, to_revision=2, updates=(
        WorldModelUpdate(revision=2, nodes=(orphan,)),))
    n_errors = rep.errors
    rep._on_delta(_Sample(encode(bad_tree)))  # type: ignore[arg-type]
    assert rep.errors == n_errors + 1 and rep.resyncs == 1
    # the repair it starts asks since=1 and brings the real revisions 2..8
    assert rep.wait_revision(8, timeout=10)
    assert session.queries[-1].endswith("?since=1") and rep.full_syncs == 0
    assert rep.model.state() == auth.state()
    assert "nowhere/box" not in rep.model.graph


def test_gap_asks_since_and_nothing_is_applied_out_of_order() -> None:
    auth, updates = random_updates(seed=5, n=5)
    session = _Session(auth)
    rep = _replica(session, WorldModel(sample_world_model(), fleet="f").state())
    late = encode(WorldModelDelta(fleet="f", from_revision=3, to_revision=5,
                                  updates=tuple(updates[3:])))
    with rep._sync_lock:  # hold the repair back to see the gap leave the model alone
        rep._on_delta(_Sample(late))  # type: ignore[arg-type]
        assert rep.resyncs == 1 and rep.model.revision == 0
    assert rep.wait_revision(5, timeout=10)
    assert session.queries[-1].endswith("?since=0")
    assert rep.model.state() == auth.state() and rep.errors == 0


def test_replica_applying_every_random_delta_matches_the_authority() -> None:
    auth, updates = random_updates(seed=21, n=80)
    rep = _replica(_Session(auth), WorldModel(sample_world_model(), fleet="f").state())
    for d in deltas(updates, np.random.default_rng(21)):
        rep._on_delta(_Sample(encode(d)))  # type: ignore[arg-type]
    assert rep.errors == 0 and rep.resyncs == 0 and rep.revision == auth.revision
    assert rep.model.state() == auth.state()
    assert [u.revision for u in rep.model.recent()] == list(range(1, 81))


def test_bench_counts_garbage_collector_pauses() -> None:
    import gc
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    try:
        import worldmodel as wm_bench
    finally:
        sys.path.pop(0)
    g = wm_bench.GcPauses()
    try:
        gc.collect()  # before start(): not counted
        g.start()
        gc.collect()
        gc.collect(0)
        r = g.result()
    finally:
        gc.callbacks.remove(g._cb)
    assert r["runs"][2] == 1 and r["runs"][0] == 1 and sum(r["runs"]) == 2
    assert 0 < r["max_s"] <= r["total_s"] and r["max_cpu_s"] >= 0
    s = wm_bench._gc_sum([r, r])
    assert s["full_runs"] == 2 and s["runs"] == 4
    assert s["total_ms"] == pytest.approx(2e3 * r["total_s"])
