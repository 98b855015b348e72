"""The World Model core: accepting events (merge rule), revisions, replicas, the SQLite store."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from octodiff.common.codec import decode, encode
from octodiff.common.scene_graph import SceneGraph
from octodiff.common.worldmodel import Rejection, WorldModel
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent, WorldModelDelta
from octodiff.common.worldmodel_store import WorldModelStore
from octodiff.sim_feeds.world_model import sample_world_model

BOX = "rack-1/L1/box-01"


def ev(kind: EventKind, oid: str | None = BOX, t: float = 10.0, src: str = "r1",
       **kw: object) -> ObjectEvent:
    return ObjectEvent.model_validate({"kind": kind, "object_id": oid, "center": (0, 0, 0),
                                       "sources": (src,), "first_seen": t - 1, "last_seen": t,
                                       **kw})


def test_events_become_partial_updates_with_increasing_revisions() -> None:
    wm = WorldModel(sample_world_model(), fleet="f")
    n = len(wm.graph)
    u1 = wm.accept(ev(EventKind.MISSING))
    assert not isinstance(u1, Rejection)
    assert u1.revision == 1 and [x.id for x in u1.nodes] == [BOX]
    assert wm.graph[BOX].state == "removed" and wm.graph[BOX].stamp == 10.0
    assert wm.graph[BOX].source == "r1" and wm.graph[BOX].revision == 1
    before = wm.graph.world_position("pallet-1")
    u2 = wm.accept(ev(EventKind.MOVED, "pallet-1", delta=(0.5, -0.1, 0.0), t=11))
    assert not isinstance(u2, Rejection) and u2.revision == 2
    np.testing.assert_allclose(wm.graph.world_position("pallet-1") - before, [0.5, -0.1, 0])
    # an extra box in a rack: a new node under the rack at the event's world centre
    u3 = wm.accept(ev(EventKind.EXTRA, None, name="box", parent="rack-2",
                      center=(1.0, -1.0, 0.5), size=(0.4, 0.3, 0.2), t=12))
    assert not isinstance(u3, Rejection)
    new = u3.nodes[0]
    assert new.parent == "rack-2" and new.id.startswith("rack-2/box-")
    lo, hi = wm.graph.world_box(new.id)  # type: ignore[misc]
    np.testing.assert_allclose((lo + hi) / 2, [1.0, -1.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(hi - lo, [0.4, 0.3, 0.2], atol=1e-9)
    assert new.id in wm.graph["rack-2"].children
    assert len(wm.graph) == n + 1 and wm.revision == 3
    # a rack gone takes what it carries with it, in one update
    u4 = wm.accept(ev(EventKind.MISSING, "rack-3", t=13))
    assert not isinstance(u4, Rejection)
    assert len(u4.nodes) == len([i for i in wm.graph.subtree("rack-3")])
    assert all(wm.graph[i].state == "removed" for i in wm.graph.subtree("rack-3"))
    # the delta is small against the whole model
    delta = wm.since(0)
    assert delta is not None and [u.revision for u in delta.updates] == [1, 2, 3, 4]
    assert len(encode(wm.since(2))) * 2 < len(encode(wm.state()))  # type: ignore[arg-type]


def test_merge_rule_stale_and_duplicate_reports_do_not_undo_newer_updates() -> None:
    wm = WorldModel(sample_world_model())
    assert not isinstance(wm.accept(ev(EventKind.MISSING, t=20.0)), Rejection)
    # the same event again (second robot, or redelivered): a duplicate, no new revision
    dup = wm.accept(ev(EventKind.MISSING, t=21.0, src="r2"))
    assert isinstance(dup, Rejection) and dup.reason == "duplicate"
    # an older report saying it is back must not undo the newer removal
    old = wm.accept(ev(EventKind.RETURNED, t=15.0, src="r3"))
    assert isinstance(old, Rejection) and old.reason == "stale"
    assert wm.graph[BOX].state == "removed" and wm.revision == 1
    # newer evidence wins
    back = wm.accept(ev(EventKind.RETURNED, t=25.0, src="r3"))
    assert not isinstance(back, Rejection) and wm.graph[BOX].state == "present"
    # a person is never written
    p = wm.accept(ev(EventKind.PERSON, None, t=26.0))
    assert isinstance(p, Rejection) and p.reason == "not_writing"
    u = wm.accept(ev(EventKind.EMPTIED, t=27.0))
    assert not isinstance(u, Rejection) and wm.graph[BOX].properties["fill"] == 0.0
    assert isinstance(wm.accept(ev(EventKind.EMPTIED, t=28.0)), Rejection)
    assert wm.revision == 3


def test_the_same_events_in_the_same_order_give_the_same_model() -> None:
    events = [ev(EventKind.MOVED, "pallet-2", delta=(0.3, 0, 0), t=5, src="r2"),
              ev(EventKind.MISSING, BOX, t=6, src="r1"),
              ev(EventKind.MOVED, "pallet-2", delta=(0.1, 0, 0), t=4, src="r3"),  # stale
              ev(EventKind.EXTRA, None, name="obstacle", center=(0, -2.3, 0.5),
                 size=(0.5, 0.5, 1.0), t=7)]
    a, b = WorldModel(sample_world_model()), WorldModel(sample_world_model())
    for e in events:
        a.accept(e)
        b.accept(e)
    assert a.revision == b.revision == 3
    assert encode(a.state()) == encode(b.state())


def test_replica_applies_deltas_detects_gaps_and_catches_up_with_since() -> None:
    auth = WorldModel(sample_world_model(), fleet="f")
    rep = WorldModel(fleet="f")
    rep.load_state(decode(encode(auth.state()), type(auth.state())))
    deltas = []
    for i, oid in enumerate(["pallet-1", "pallet-2", "pallet-3", "pallet-4"]):
        u = auth.accept(ev(EventKind.MISSING, oid, t=10 + i))
        assert not isinstance(u, Rejection)
        deltas.append(WorldModelDelta(fleet="f", from_revision=u.revision - 1,
                                      to_revision=u.revision, updates=(u,)))
    assert rep.apply_delta(deltas[0])
    assert not rep.apply_delta(deltas[2])  # revision 2 was lost: a gap, nothing applied
    assert rep.revision == 1 and rep.graph["pallet-3"].state == "present"
    missed = auth.since(rep.revision)
    assert missed is not None and [u.revision for u in missed.updates] == [2, 3, 4]
    assert rep.apply_delta(decode(encode(missed), WorldModelDelta))
    assert rep.apply_delta(deltas[3])  # old news: ignored
    assert rep.revision == 4 and encode(rep.state()) == encode(auth.state())
    # history bounded: too old a revision asks for the full state instead
    short = WorldModel(sample_world_model(), history=2)
    for i in range(4):
        short.accept(ev(EventKind.MISSING, f"pallet-{i + 1}", t=10 + i))
    assert short.since(1) is None and short.since(2) is not None and short.since(9) is None


def test_bad_update_changes_nothing() -> None:
    wm = WorldModel(sample_world_model())
    u = wm.accept(ev(EventKind.MISSING))
    assert not isinstance(u, Rejection)
    rep = WorldModel(sample_world_model())
    orphan = u.nodes[0].model_copy(update={"id": "x", "parent": "nowhere"})
    bad = u.model_copy(update={"nodes": (u.nodes[0], orphan)})
    with pytest.raises(ValueError, match="unknown parents"):
        rep.apply_update(bad)
    assert rep.revision == 0 and rep.graph[BOX].state == "present"


def test_store_recovers_every_appended_update(tmp_path: Path) -> None:
    path = tmp_path / "wm.sqlite"
    wm = WorldModel(sample_world_model(), fleet="site")
    with WorldModelStore(path) as st:
        assert st.empty()
        st.initialise(wm)
        for i in range(5):
            u = wm.accept(ev(EventKind.MISSING, f"pallet-{i + 1}", t=10 + i))
            assert not isinstance(u, Rejection)
            st.append(u)
        st.note_robot("r1", 14.0)
        st.note_robot("r1", 12.0)  # never goes back
        with pytest.raises(ValueError, match="already stored"):
            st.append(u)
    with WorldModelStore(path) as st:
        back = st.load()
        assert back.revision == 5 and back.fleet == "site"
        assert encode(back.state()) == encode(wm.state())
        assert st.robots() == {"r1": 14.0}
        assert back.since(2) is not None  # recovered history answers since-queries
        assert st.compact(keep=2) == 3  # revisions 4 and 5 stay as updates
        again = st.load()
        assert again.revision == 5 and encode(again.state()) == encode(wm.state())
        assert again.since(3) is not None and again.since(2) is None
        assert st.compact(keep=10) == 3  # nothing more to fold
    # the journal is WAL
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.close()


def test_store_refuses_a_foreign_file(tmp_path: Path) -> None:
    p = tmp_path / "x.sqlite"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ValueError, match="not a World Model store"):
        WorldModelStore(p)
    with WorldModelStore(tmp_path / "new.sqlite") as st, pytest.raises(ValueError,
                                                                       match="no World Model"):
        st.load()


def test_empty_graph_round_trip() -> None:
    wm = WorldModel(SceneGraph())
    assert wm.state().nodes == () and wm.since(0) is not None


def test_store_with_a_corrupt_row_names_the_revision(tmp_path: Path) -> None:
    path = tmp_path / "wm.sqlite"
    wm = WorldModel(sample_world_model())
    with WorldModelStore(path) as st:
        st.initialise(wm)
        for i in range(3):
            u = wm.accept(ev(EventKind.MISSING, f"pallet-{i + 1}", t=10 + i))
            assert not isinstance(u, Rejection)
            st.append(u)
    con = sqlite3.connect(path)
    con.execute("UPDATE updates SET payload = ? WHERE revision = 2", (b"\x93garbage",))
    con.commit()
    con.close()
    with WorldModelStore(path) as st, pytest.raises(ValueError, match="update 2"):
        st.load()


def test_a_delta_that_does_not_fit_leaves_the_replica_as_it_was() -> None:
    auth = WorldModel(sample_world_model())
    rep = WorldModel()
    rep.load_state(auth.state())
    u = auth.accept(ev(EventKind.MISSING, "pallet-1"))
    assert not isinstance(u, Rejection)
    bad = u.model_copy(update={"nodes": (u.nodes[0].model_copy(update={"parent": "ghost"}),)})
    with pytest.raises(ValueError):
        rep.apply_delta(WorldModelDelta(from_revision=0, to_revision=1, updates=(bad,)))
    assert rep.revision == 0 and rep.graph["pallet-1"].state == "present"
