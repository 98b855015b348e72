"""`octodiff eval`: the seed's evaluation protocol on a scenario set (TPR / FPR, ROC curves),
and `octodiff eval situations`: the object-level situations (World Model updates).

``octodiff eval SET --out DIR`` is short for ``octodiff eval protocol SET --out DIR``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

err = Console(stderr=True)
PROTOCOL = "protocol"


class _ProtocolByDefault(TyperGroup):
    """A first word that is no subcommand is the protocol's scenario set, so the
    established ``octodiff eval rack-protocol --out DIR`` keeps working."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = [PROTOCOL, *args]
        return list(super().parse_args(ctx, args))


app = typer.Typer(
    cls=_ProtocolByDefault, no_args_is_help=True,
    help="Evaluations: `octodiff eval SET --out DIR` runs the seed's protocol on a scenario "
         "set (the `protocol` command); `octodiff eval situations` checks the object-level "
         "World Model updates of the supermarket situations.",
)  # fmt: skip


def _fail(msg: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {msg}")
    return typer.Exit(2)


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError:
        raise _fail(f"{what} must be comma-separated numbers, got {text!r}") from None
    if not v:
        raise _fail(f"{what} is empty")
    return v


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v * 100:.1f}"


def results_table(res: dict[str, Any]) -> Table:
    """The TPR / FPR table of a results document, best points marked."""
    t = Table(title=f"{res['scenario_set']['name']}: {res['scenario_set']['pairs']} pairs, "
                    f"detector {res['detector'].split(' ')[0]}")  # fmt: skip
    t.add_column("occ. ratio", justify="right")
    t.add_column("volume m³", justify="right")
    for k in ("exc", "mis"):
        t.add_column(f"{k} TP/FP/TN/FN", justify="right")
        t.add_column(f"{k} TPR %", justify="right")
        t.add_column(f"{k} FPR %", justify="right")
    t.add_column("best (max TPR-FPR)")
    for i, g in enumerate(res["grid"]):
        row = [f"{g['occupation_ratio'] * 100:g} %", f"{g['min_volume']:g}"]
        for k in ("exceeding", "missing"):
            c = g[k]
            row += [f"{c['tp']}/{c['fp']}/{c['tn']}/{c['fn']}", _pct(c["tpr"]), _pct(c["fpr"])]
        marks = [k for k in ("joint", "exceeding", "missing")
                 if res["best"][k]["index"] == i]  # fmt: skip
        row.append("/".join(m[:3] for m in marks))
        t.add_row(*row, style="bold" if marks else None)
    return t


def summary_table(res: dict[str, Any]) -> Table:
    """Our best operating points beside the seed's."""
    t = Table(title="best operating points (max TPR - FPR) vs the seed")
    for c in ("class", "ours: ratio, volume", "TPR %", "FPR %", "seed: ratio, volume",
              "seed TPR %", "seed FPR %"):  # fmt: skip
        t.add_column(c, justify="right" if "%" in c else "left")
    for k in ("exceeding", "missing"):
        b, s = res["best"][k], res["seed"][k]
        t.add_row(
            k, f"{b['occupation_ratio'] * 100:g} %, {b['min_volume']:g} m³",
            _pct(b[f"{k}_tpr"]), _pct(b[f"{k}_fpr"]),
            f"{s['occupation_ratio'] * 100:g} %, {s['min_volume']:g} m³",
            _pct(s["tpr"]), _pct(s["fpr"]),
        )  # fmt: skip
    j = res["best"]["joint"]
    t.add_row(
        "joint", f"{j['occupation_ratio'] * 100:g} %, {j['min_volume']:g} m³",
        f"{_pct(j['exceeding_tpr'])} / {_pct(j['missing_tpr'])}",
        f"{_pct(j['exceeding_fpr'])} / {_pct(j['missing_fpr'])}", "0 %, 0.001 m³",
        "88.1 / 87.8", "33.3 / 33.3",
    )  # fmt: skip
    return t


@app.command(PROTOCOL, short_help="The seed's evaluation protocol: TPR/FPR table and ROC curves.")
def eval_command(
    scenario_set: Annotated[str, typer.Argument(
        help="a scenario set folder (with set.yaml) or a built-in set: rack-protocol, "
             "supermarket (generated into OUT/set)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder: results.json, "
                                      "roc_exceeding.png, roc_missing.png, maps/ cache")],
    resolution: Annotated[float, typer.Option(help="map leaf size, m")] = 0.02,
    frames: Annotated[int, typer.Option(help="frames rendered over each sweep")] = 75,
    ratios: Annotated[str, typer.Option(help="occupation ratio thresholds (fractions)")]
    = "0,0.1,0.2",
    volumes: Annotated[str, typer.Option(help="cluster volume thresholds, m^3")]
    = "0.0001,0.0005,0.001,0.002,0.004",
    intrinsics: Annotated[str, typer.Option(help="camera: vga (640x480, the seed's Xtion) "
                                            "or qvga (320x240, faster)")] = "vga",
    window: Annotated[int, typer.Option(help="half-width (cells) of the occupation-ratio "
                                        "neighbourhood; 0: the cell itself")] = 1,
    detector: Annotated[str, typer.Option(help="auto, real or baseline")] = "auto",
    margin: Annotated[float | None, typer.Option(help="growth of truth boxes when matching, "
                                                 "m (default: the set's, 0.05)")] = None,
    calibration: Annotated[str, typer.Option(help="shared: one camera calibration error "
                                             "for all recordings (the seed's one robot, "
                                             "easier); per-scene: a new one per recording "
                                             "(realistic, the default)")]
    = "per-scene",
    seed: Annotated[int, typer.Option(help="seed of built-in sets and of sensor noise")] = 0,
    pairs: Annotated[str | None, typer.Option(help="only these pairs (comma-separated "
                                              "names, e.g. scenario-0->scenario-1)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Run the seed's evaluation protocol: build a map per scene (cached in OUT/maps), detect
    changes on every pair over the threshold grid, count TP/FP/TN/FN per class, write
    OUT/results.json and the ROC graphs, and print the TPR/FPR table."""
    from octodiff.sim_feeds.evaluation import EvalConfig, evaluate, get_detector
    from octodiff.sim_feeds.scenarios import open_set

    console = Console(width=max(Console().width, 120))
    try:
        cfg = EvalConfig(
            resolution=resolution, frames=frames, ratios=_floats(ratios, "--ratios"),
            volumes=_floats(volumes, "--volumes"), ratio_window=window, detector=detector,
            match_margin=margin, calibration=calibration, seed=seed, intrinsics=intrinsics,
        )  # fmt: skip
        label, det = get_detector(cfg.detector)
    except (ValueError, RuntimeError) as e:
        raise _fail(str(e)) from None
    t0 = time.perf_counter()
    try:
        if not quiet:
            err.print(f"scenario set {scenario_set} ...")
        sset = open_set(scenario_set, out, seed=seed)
        wanted = [p.strip() for p in pairs.split(",")] if pairs else None
        if wanted:
            unknown = sorted(set(wanted) - {p.name for p in sset.pairs})
            if unknown:
                raise ValueError(f"unknown pairs: {', '.join(unknown)}")
        with err.status("evaluating", spinner="dots") as st:
            res = evaluate(
                sset, out, cfg, det, label,
                progress=None if quiet else (lambda m: st.update(m)), pairs=wanted,
            )  # fmt: skip
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise _fail(str(e)) from None
    console.print(results_table(res))
    console.print(summary_table(res))
    d = res.get("defaults")
    if d:
        console.print(
            "[bold]default ComparisonParams[/] (octodiff compare): "
            + ", ".join(f"{k} TP/FP/TN/FN {d[k]['tp']}/{d[k]['fp']}/{d[k]['tn']}/{d[k]['fn']} "
                        f"TPR {_pct(d[k]['tpr'])} % FPR {_pct(d[k]['fpr'])} %"
                        for k in ("exceeding", "missing"))  # fmt: skip
        )
    tm = res["timing"]
    console.print(
        f"maps {tm['build_s']:.1f} s, comparisons {tm['compare_s']:.1f} s (mean "
        f"{tm['compare_ms_mean']:.0f} ms per pair and ratio), total "
        f"{time.perf_counter() - t0:.1f} s; wrote {out / 'results.json'}, "
        f"{out / 'roc_exceeding.png'}, {out / 'roc_missing.png'}"
    )


def situations_table(results: list[Any]) -> Table:
    t = Table(title="object-level situations (World Model)", show_lines=True)
    for c in ("situation", "expected", "reported", "verdict"):
        t.add_column(c)
    for r in results:
        t.add_row(r.name, r.expected.text(), "\n".join(r.reported()) or "nothing", r.verdict,
                  style=None if r.ok else "yellow")
    return t


@app.command("situations", short_help="Object-level situations: the World Model updates each "
             "supermarket situation ends as.")
def situations_command(
    markdown: Annotated[bool, typer.Option("--markdown", help="print the table as Markdown "
                                           "(for docs/quality.md)")] = False,
    resolution: Annotated[float, typer.Option(help="map leaf size, m")] = 0.04,
    only: Annotated[list[str] | None, typer.Option(
        "--only", help="only these situations (repeat, or comma-separated)")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="folder: situations.json, set/ and "
                                      "maps/ caches")] = Path("eval-situations"),
    frames: Annotated[int, typer.Option(help="live frames over the drive")] = 75,
    cycle_frames: Annotated[int, typer.Option(help="frames per comparison cycle")] = 3,
    intrinsics: Annotated[str, typer.Option(help="vga or qvga")] = "vga",
    odometry: Annotated[bool, typer.Option(help="raw odometry drift on both recordings "
                                           "(default: the robot is localised)")] = False,
    seed: Annotated[int | None, typer.Option(
        help="seed of the situations and of sensor noise [default: 0]")] = None,
    seeds: Annotated[str | None, typer.Option(
        help="many draws, e.g. 0-31 or 3,5,8-10: each seed's run in OUT/seed-N/, then the "
        "counts per seed and per situation (OUT/summary.json)")] = None,
    jobs: Annotated[int | None, typer.Option(
        help="with --seeds: seeds run at a time, each in its own process (default: one per "
        "core)")] = None,
    summary_only: Annotated[bool, typer.Option(
        "--summary-only", help="with --seeds: only count what OUT/seed-N/ already holds")
    ] = False,
    settle: Annotated[float, typer.Option(help="seconds the robot stands still after its "
                                          "lap, its comparator still cycling")] = 5.0,
    mount_calibration: Annotated[bool, typer.Option(
        help="calibrate the camera mount against the model map before each drive (off: "
        "map with the recording's calibration error)")] = True,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Drive the robot through every supermarket situation as the live pipeline would (live
    map, a comparison cycle every few frames, association, confirmation, World Model merge
    rule), compare the accepted updates with the expected ones and print the table; writes
    OUT/situations.json. With --seeds, every seed is another draw of the supermarket; each
    runs in OUT/seed-N/ and the counts per seed and per situation are printed and written
    to OUT/summary.json."""

    from pydantic import ValidationError

    from octodiff.common.codec import summarize_validation_error
    from octodiff.sim_feeds.scenarios import SITUATIONS
    from octodiff.sim_feeds.situation_seeds import run_and_write
    from octodiff.sim_feeds.situations import SituationConfig, markdown_table

    names = [n.strip() for o in only or [] for n in o.split(",") if n.strip()] or None
    unknown = sorted(set(names or ()) - set(SITUATIONS))
    if unknown:  # before the set is generated: that takes seconds
        raise _fail(f"unknown situations: {', '.join(unknown)}; known: "
                    f"{', '.join(SITUATIONS)}")
    try:
        cfg = SituationConfig(resolution=resolution, frames=frames, cycle_frames=cycle_frames,
                              intrinsics=intrinsics, odometry=odometry, seed=seed or 0,
                              settle_seconds=settle, mount_calibration=mount_calibration)
    except ValidationError as e:
        raise _fail(summarize_validation_error(e)) from None
    if seeds is not None:
        _situation_seeds(seeds, seed, jobs, summary_only, cfg, out, names, markdown, quiet)
        return
    if jobs is not None or summary_only:
        raise _fail("--jobs and --summary-only go with --seeds")
    try:
        with err.status("situations", spinner="dots") as st:
            say = None if quiet else (lambda m: st.update(m))
            results, doc = run_and_write(cfg, out, names, progress=say)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise _fail(str(e)) from None
    total = float(doc["seconds"])
    ok = sum(r.ok for r in results)
    false = sum(len(r.false_updates) for r in results)
    summary = (f"{ok}/{len(results)} correct, {false} false update(s); resolution "
               f"{resolution:g} m, {frames} {intrinsics.upper()} frames per drive, a cycle "
               f"every {cycle_frames} frames, {'raw odometry' if odometry else 'localised'}, "
               f"{settle:g} s standing after the lap, mount "
               f"{'calibrated' if mount_calibration else 'as recorded'}; {total:.0f} s")
    if markdown:
        typer.echo(markdown_table(results))
        typer.echo("")
        typer.echo(summary)
    else:
        Console(width=max(Console().width, 120)).print(situations_table(results))
        typer.echo(summary + f"; wrote {out / 'situations.json'}")


def _situation_seeds(text: str, seed: int | None, jobs: int | None, summary_only: bool, cfg: Any,
                     out: Path, names: list[str] | None, markdown: bool, quiet: bool) -> None:
    """`octodiff eval situations --seeds ...`: every seed's run, then the counts."""
    import json

    from octodiff.sim_feeds.situation_seeds import (
        cpu_jobs,
        load_docs,
        parse_seeds,
        run_seeds,
        summarize,
    )

    if seed is not None:
        raise _fail("give --seed or --seeds, not both")
    try:
        chosen = parse_seeds(text)
    except ValueError as e:
        raise _fail(str(e)) from None
    n_jobs = cpu_jobs() if jobs is None else jobs
    if n_jobs < 1:
        raise _fail(f"--jobs must be >= 1, got {n_jobs}")
    t0 = time.perf_counter()
    try:
        if summary_only:
            docs = load_docs(out, chosen, names)
        else:
            done: list[int] = []

            def say(s: int, doc: dict[str, Any]) -> None:
                done.append(s)
                if not quiet:
                    ok = sum(r["ok"] for r in doc["situations"])
                    err.print(f"seed {s}: {ok}/{len(doc['situations'])} correct "
                              f"({len(done)} of {len(chosen)} seeds, "
                              f"{time.perf_counter() - t0:.0f} s)")

            if not quiet:
                err.print(f"{len(chosen)} seed(s), {min(n_jobs, len(chosen))} at a time, "
                          f"in {out}/seed-N/")
            docs = run_seeds(chosen, cfg, out, names, n_jobs, say)
        summary = summarize(docs)
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
        raise _fail(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary.to_doc(), indent=2), encoding="utf-8")
    line = (f"{summary.correct}/{summary.situations} correct, {summary.false_updates} false "
            f"update(s) over {len(chosen)} seed(s); {time.perf_counter() - t0:.0f} s")
    if markdown:
        typer.echo(summary.markdown())
        typer.echo("")
        typer.echo(line)
        return
    t = Table(title="situations per seed")
    for c in ("seed", "correct", "false updates", "not right"):
        t.add_column(c)
    for r in summary.rows:
        t.add_row(str(r.seed), f"{r.correct}/{r.situations}", str(r.false_updates), r.text(),
                  style=None if r.correct == r.situations else "yellow")
    p = Table(title="per situation")
    for c in ("situation", "correct", "seeds not right"):
        p.add_column(c)
    for k, (c, n, w) in summary.per_situation.items():
        p.add_row(k, f"{c}/{n}", ", ".join(map(str, w)) or "-",
                  style=None if c == n else "yellow")
    con = Console(width=max(Console().width, 120))
    con.print(t)
    con.print(p)
    typer.echo(line + f"; wrote {out / 'summary.json'}")
