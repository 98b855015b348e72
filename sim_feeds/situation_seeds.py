"""The situations over many draws: every seed is another supermarket (rack contents, which
box goes, how far a pallet is pushed, sensor noise and calibration errors), so one seed's
table says little about the rules; the same table over tens of seeds does.

:func:`run_seeds` runs :func:`~.situations.run_situations` once per seed, each in its own
worker process (``jobs`` at a time; the numba threads of the machine are shared out among
them), and writes every seed's ``situations.json`` to ``out/seed-N/`` next to its caches
(the generated set and the model maps: a second run of the same seeds only drives).
:func:`summarize` turns the per-seed documents into the per-seed and per-situation counts
of docs/quality.md.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from octodiff.sim_feeds.situations import SituationConfig, SituationResult

__all__ = ["SeedRow", "SeedsSummary", "cpu_jobs", "load_docs", "parse_seeds", "run_and_write",
           "run_seed", "run_seeds", "seed_dir", "situations_doc", "summarize"]

SCHEMA = "octodiff.eval.situations/1"
SUMMARY_SCHEMA = "octodiff.eval.situation-seeds/1"


def parse_seeds(text: str) -> list[int]:
    """``"0-31"``, ``"3,5,8-10"`` -> the seeds in order, each once."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo_s, sep, hi_s = part.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if sep else lo
        except ValueError:
            raise ValueError(f"seeds: {part!r} is neither a seed nor a range like 0-31"
                             ) from None
        if lo < 0 or hi < lo:
            raise ValueError(f"seeds: {part!r} is no range of seeds >= 0 (low-high)")
        out += [s for s in range(lo, hi + 1) if s not in out]
    if not out:
        raise ValueError("seeds: none given")
    return out


def seed_dir(out: Path, seed: int) -> Path:
    return out / f"seed-{seed}"


def situations_doc(cfg: SituationConfig, results: Sequence[SituationResult], seconds: float
                   ) -> dict[str, Any]:
    """The ``situations.json`` document of one run."""
    return {"schema": SCHEMA, "config": cfg.model_dump(mode="json"),
            "seconds": round(seconds, 2), "situations": [r.to_doc() for r in results]}


def run_and_write(cfg: SituationConfig, out: Path, only: Sequence[str] | None = None,
                  progress: Callable[[str], None] | None = None
                  ) -> tuple[list[SituationResult], dict[str, Any]]:
    """Run the situations of seed ``cfg.seed`` with ``out`` as its folder (``set/`` and
    ``maps/`` caches) and write ``out/situations.json``; returns the results and that
    document."""
    from octodiff.sim_feeds.scenarios import open_set
    from octodiff.sim_feeds.situations import run_situations

    t0 = time.perf_counter()
    if progress is not None:
        progress("scenario set supermarket")
    sset = open_set("supermarket", out, seed=cfg.seed)
    results = run_situations(sset, cfg, out / "maps", only, progress=progress)
    doc = situations_doc(cfg, results, time.perf_counter() - t0)
    out.mkdir(parents=True, exist_ok=True)
    (out / "situations.json").write_text(json.dumps(doc, indent=2), encoding="utf-8")
    return results, doc


def run_seed(cfg: SituationConfig, out: Path, only: Sequence[str] | None = None
             ) -> dict[str, Any]:
    """:func:`run_and_write` in a worker: only the document comes back."""
    return run_and_write(cfg, out, only)[1]


def _share_threads(jobs: int) -> None:
    """Worker start: its share of the numba threads (2 workers on 2 cores: one each, not
    two each fighting over them)."""
    import numba

    numba.set_num_threads(max(1, numba.config.NUMBA_NUM_THREADS // jobs))


def run_seeds(seeds: Sequence[int], cfg: SituationConfig, out: Path,
              only: Sequence[str] | None = None, jobs: int = 1,
              progress: Callable[[int, dict[str, Any]], None] | None = None
              ) -> dict[int, dict[str, Any]]:
    """Run the situations of every seed (``cfg`` with its ``seed`` replaced), ``jobs``
    processes at a time; ``progress(seed, doc)`` after each. Returns the documents by seed.
    A seed that fails raises once the others are finished (their documents are written)."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if not seeds:
        return {}
    docs: dict[int, dict[str, Any]] = {}
    failed: list[tuple[int, BaseException]] = []
    workers = min(jobs, len(seeds))
    # spawn, not fork: the parent may hold numba's and zenoh's threads
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=_share_threads, initargs=(workers,))
    try:
        futures = {pool.submit(run_seed, cfg.model_copy(update={"seed": s}),
                               seed_dir(out, s), only): s for s in seeds}
        for f in as_completed(futures):
            s = futures[f]
            try:
                docs[s] = f.result()
            except Exception as e:  # noqa: BLE001 -- reported below, after the others
                failed.append((s, e))
                continue
            if progress is not None:
                progress(s, docs[s])
    except BaseException:  # Ctrl-C: no further seeds
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    if failed:
        s, e = min(failed, key=lambda x: x[0])
        raise RuntimeError(f"seed {s} failed: {e}" + (
            f" (and {len(failed) - 1} more seed(s))" if len(failed) > 1 else "")) from e
    return {s: docs[s] for s in seeds}


@dataclass
class SeedRow:
    seed: int
    correct: int
    situations: int
    false_updates: int
    wrong: list[str]  # situation names not right, "(missed)" when its update never came

    def text(self) -> str:
        return ", ".join(self.wrong) or "-"


@dataclass
class SeedsSummary:
    rows: list[SeedRow]
    #: situation -> (correct, runs, seeds where it was not)
    per_situation: dict[str, tuple[int, int, list[int]]] = field(default_factory=dict)

    @property
    def correct(self) -> int:
        return sum(r.correct for r in self.rows)

    @property
    def situations(self) -> int:
        return sum(r.situations for r in self.rows)

    @property
    def false_updates(self) -> int:
        return sum(r.false_updates for r in self.rows)

    def to_doc(self) -> dict[str, Any]:
        return {
            "schema": SUMMARY_SCHEMA, "correct": self.correct, "situations": self.situations,
            "false_updates": self.false_updates,
            "seeds": [{"seed": r.seed, "correct": r.correct, "situations": r.situations,
                       "false_updates": r.false_updates, "wrong": r.wrong} for r in self.rows],
            "per_situation": {k: {"correct": c, "runs": n, "wrong_seeds": w}
                              for k, (c, n, w) in self.per_situation.items()},
        }

    def markdown(self) -> str:
        rows = ["| seed | correct | false updates | not right |", "|---|---|---|---|"]
        rows += [f"| {r.seed} | {r.correct}/{r.situations} | {r.false_updates} | {r.text()} |"
                 for r in self.rows]
        rows += [f"| **all** | **{self.correct}/{self.situations}** | "
                 f"**{self.false_updates}** | |", "",
                 "| situation | correct | seeds not right |", "|---|---|---|"]
        rows += [f"| {k} | {c}/{n} | {', '.join(map(str, w)) or '-'} |"
                 for k, (c, n, w) in self.per_situation.items()]
        return "\n".join(rows)


def summarize(docs: Mapping[int, Mapping[str, Any]]) -> SeedsSummary:
    """Per-seed and per-situation counts of ``situations.json`` documents (by seed)."""
    rows: list[SeedRow] = []
    per: dict[str, tuple[int, int, list[int]]] = {}
    for seed in sorted(docs):
        sits = docs[seed].get("situations")
        if not isinstance(sits, list):
            raise ValueError(f"seed {seed}: not a situations document (no 'situations' list)")
        wrong = []
        for r in sits:
            name, ok = str(r["situation"]), bool(r["ok"])
            c, n, w = per.get(name, (0, 0, []))
            per[name] = (c + ok, n + 1, w if ok else [*w, seed])
            if not ok:
                expected_none = str(r["expected"]).startswith("no update")
                wrong.append(name + ("" if r["found"] or expected_none else " (missed)")
                             + (f" [{len(r['false_updates'])} false]"
                                if r["false_updates"] else ""))
        rows.append(SeedRow(seed, sum(bool(r["ok"]) for r in sits), len(sits),
                            sum(len(r["false_updates"]) for r in sits), wrong))
    return SeedsSummary(rows, per)


def load_docs(out: Path, seeds: Sequence[int], only: Sequence[str] | None = None
              ) -> dict[int, dict[str, Any]]:
    """The ``situations.json`` documents written under ``out`` for ``seeds`` (their
    situations in ``only``, if given)."""
    docs = {}
    for s in seeds:
        p = seed_dir(out, s) / "situations.json"
        if not p.is_file():
            raise FileNotFoundError(f"seed {s} has not been run (no {p})")
        doc = json.loads(p.read_text(encoding="utf-8"))
        if only and isinstance(doc.get("situations"), list):
            doc["situations"] = [r for r in doc["situations"] if r.get("situation") in only]
        docs[s] = doc
    return docs


def cpu_jobs() -> int:
    """A default for ``jobs``: one per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1)
