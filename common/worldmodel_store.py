"""Durable World Model: accepted updates in SQLite (WAL mode), written before they are announced.

Layout (one file, plus SQLite's ``-wal`` / ``-shm`` companions):

* ``base``: the scene graph document (:meth:`SceneGraph.to_doc`) at ``revision`` -- the initial
  model, later a compaction snapshot;
* ``updates``: every accepted :class:`WorldModelUpdate` after the base, by revision, as the
  wire encoding (so recovery validates them exactly as a replica would);
* ``robots``: per robot, the newest report stamp taken (duplicates after a reconnect are
  recognised across restarts).

:meth:`append` commits with ``synchronous=FULL`` before it returns: once the planner
announces (acknowledges) an update, a crash -- even SIGKILL or power loss after the fsync --
cannot lose it. :meth:`load` rebuilds the model from the base and the updates.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from octodiff.common.codec import decode, encode
from octodiff.common.scene_graph import SceneGraph
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import WorldModelUpdate

__all__ = ["WorldModelStore"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS base (id INTEGER PRIMARY KEY CHECK (id = 1),
                                 revision INTEGER NOT NULL, fleet TEXT NOT NULL,
                                 doc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS updates (revision INTEGER PRIMARY KEY, payload BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS robots (robot TEXT PRIMARY KEY, last_stamp REAL NOT NULL);
"""


class WorldModelStore:
    """An SQLite file holding one World Model. Not shared between threads: the service
    calls it from one thread at a time."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None,
                                       check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as e:
            raise ValueError(f"{self.path}: not a World Model store ({e})") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> WorldModelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- writing --------------------------------------------------------------------------

    def initialise(self, wm: WorldModel) -> None:
        """Store ``wm`` as the base, dropping any updates (a new World Model)."""
        doc = json.dumps(wm.graph.to_doc())
        with self._tx():
            self._db.execute("DELETE FROM updates")
            self._db.execute("INSERT OR REPLACE INTO base VALUES (1, ?, ?, ?)",
                             (wm.revision, wm.fleet, doc))

    def append(self, update: WorldModelUpdate) -> None:
        """Write ``update`` durably (returns after the commit's fsync). A revision already
        stored is refused (``ValueError``): the caller's model and the file disagree."""
        try:
            with self._tx():
                self._db.execute("INSERT INTO updates VALUES (?, ?)",
                                 (update.revision, encode(update)))
        except sqlite3.IntegrityError:
            raise ValueError(f"revision {update.revision} is already stored") from None

    def note_robot(self, robot: str, stamp: float) -> None:
        """Keep ``robot``'s newest report stamp. Committed to the WAL without an fsync of
        its own (the planner calls this for every report: 200 fsyncs/s at 100 robots were
        most of its time): it survives a killed process, and the next :meth:`append`'s
        fsync makes it power-safe too. Lost to a power cut before that, a report taken
        again may count once more towards a confirmation; what it already changed is
        rejected by the merge rule as a duplicate."""
        self._db.execute("PRAGMA synchronous=NORMAL")
        try:
            with self._tx():
                self._db.execute(
                    "INSERT INTO robots VALUES (?, ?) ON CONFLICT(robot) DO UPDATE SET "
                    "last_stamp = max(last_stamp, excluded.last_stamp)", (robot, stamp))
        finally:
            self._db.execute("PRAGMA synchronous=FULL")

    def compact(self, keep: int) -> int:
        """Fold all but the newest ``keep`` updates into the base (the store stays as big as
        the model plus ``keep`` updates; ``since`` queries after a restart reach back
        ``keep`` revisions). Returns the new base revision."""
        base = self._db.execute("SELECT revision, fleet, doc FROM base").fetchone()
        if base is None:
            raise ValueError(f"{self.path}: no World Model stored yet")
        cut = self.revision() - max(keep, 0)
        if cut <= int(base[0]):
            return int(base[0])
        graph, _ = SceneGraph.from_doc(json.loads(base[2]))
        wm = WorldModel(graph, revision=int(base[0]), fleet=str(base[1]), history=1)
        for _rev, payload in self._db.execute(
                "SELECT revision, payload FROM updates WHERE revision > ? AND revision <= ? "
                "ORDER BY revision", (wm.revision, cut)):
            wm.apply_update(decode(payload, WorldModelUpdate))
        with self._tx():
            self._db.execute("INSERT OR REPLACE INTO base VALUES (1, ?, ?, ?)",
                             (wm.revision, wm.fleet, json.dumps(wm.graph.to_doc())))
            self._db.execute("DELETE FROM updates WHERE revision <= ?", (wm.revision,))
        return wm.revision

    # ---- reading --------------------------------------------------------------------------

    def empty(self) -> bool:
        return bool(self._db.execute("SELECT count(*) FROM base").fetchone()[0] == 0)

    def revision(self) -> int:
        row = self._db.execute(
            "SELECT max(revision) FROM (SELECT revision FROM base UNION ALL "
            "SELECT revision FROM updates)").fetchone()
        return int(row[0]) if row[0] is not None else 0

    def robots(self) -> dict[str, float]:
        return {r: float(s) for r, s in self._db.execute("SELECT robot, last_stamp FROM robots")}

    def load(self, *, history: int = 100_000, move_tolerance: float = 0.02) -> WorldModel:
        """The model: base plus every update, in order (``ValueError`` on a torn or foreign
        file, naming the revision)."""
        row = self._db.execute("SELECT revision, fleet, doc FROM base").fetchone()
        if row is None:
            raise ValueError(f"{self.path}: no World Model stored yet")
        graph, _ = SceneGraph.from_doc(json.loads(row[2]))
        wm = WorldModel(graph, revision=int(row[0]), fleet=str(row[1]), history=history,
                        move_tolerance=move_tolerance)
        for rev, payload in self._db.execute(
                "SELECT revision, payload FROM updates WHERE revision > ? ORDER BY revision",
                (wm.revision,)):
            try:
                wm.apply_update(decode(payload, WorldModelUpdate))
            except ValueError as e:
                raise ValueError(f"{self.path}: update {rev}: {e}") from None
        return wm

    def _tx(self) -> _Tx:
        return _Tx(self._db)


class _Tx:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (or ``ROLLBACK`` on an exception)."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> None:
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None:
            self.db.execute("ROLLBACK")
            return
        try:
            self.db.execute("COMMIT")
        except sqlite3.Error:
            # a failed COMMIT (disk full) "may or may not" roll back: make sure it did
            if self.db.in_transaction:
                self.db.execute("ROLLBACK")
            raise
