"""`octodiff compare`: change detection between a model and a target map.

    octodiff compare --model MODEL --target TARGET [--search-region X0,Y0,Z0,X1,Y1,Z1]
                     [--exceeding-ratio R] [--missing-ratio R] [--min-volume V] [--ratio-window W]
                     [--format json|table]

MODEL is a map (``.bt``/``.ot``: mode 1, map vs map) or a regions file (``.yaml``/``.yml``/
``.json``: mode 2, regions vs map); TARGET is a map. ``--format json`` (the default) prints
exactly one JSON object on stdout::

    {"changes": [{"kind": "exceeding" | "missing", "center": [x, y, z], "volume": m3,
                  "bbox_min": [x, y, z], "bbox_max": [x, y, z], "cells": n,
                  "confidence": c, "region": id | null}, ...],
     "elapsed_ms": t}

``elapsed_ms`` is the comparison + clustering time (not file loading). Exit status 0 with or
without changes; 2 with a one-line ``error: ...`` on stderr for bad input (unreadable map,
different resolutions, empty search region, malformed regions file, bad option).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

MAP_SUFFIXES = (".bt", ".ot")


def _fail(msg: str) -> typer.Exit:
    typer.echo("error: " + " ".join(msg.split()), err=True)
    return typer.Exit(2)


def compare(
    model: Annotated[Path, typer.Option("--model", help="model: .bt/.ot map (map vs map) or "
                                        ".yaml/.yml/.json regions file (regions vs map)")],
    target: Annotated[Path, typer.Option("--target", help="target map (.bt/.ot)")],
    search_region: Annotated[str | None, typer.Option(
        "--search-region", help="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX in metres: only look for "
        "changes in this box (regions mode: overrides the file's)")] = None,
    exceeding_ratio: Annotated[float | None, typer.Option(
        "--exceeding-ratio", help="map mode: exceeding if the model's occupation ratio is "
        "below this (default 0.1); regions mode: a free region is exceeding if the target's "
        "ratio is above this (default 0.0)")] = None,
    missing_ratio: Annotated[float | None, typer.Option(
        "--missing-ratio", help="missing if the other side's occupation ratio is below this "
        "(default 0.1)")] = None,
    min_volume: Annotated[float | None, typer.Option(
        "--min-volume", help="drop clusters smaller than this, m^3 (default: 0.001 in map "
        "mode, 0 in regions mode)")] = None,
    ratio_window: Annotated[int | None, typer.Option(
        "--ratio-window", help="map mode: half-width in cells of the neighbourhood the other "
        "map's occupation ratio is taken over (default 1; 0: the seed's per-cell test)")]
    = None,
    format: Annotated[str, typer.Option("--format", help="json or table")] = "json",
) -> None:
    """Detect exceeding (new) and missing (removed) objects between a model and a target."""
    from octodiff.common.change_detection import detect_changes
    from octodiff.common.change_report import ComparisonParams
    from octodiff.common.leaves import LeafSet
    from octodiff.common.octomap_io import OctomapFormatError, load_octomap
    from octodiff.common.regions import RegionModel, RegionsFileError, format_validation_error

    if format not in ("json", "table"):
        raise _fail(f"--format must be json or table, got {format!r}")
    fields: dict[str, object] = {}
    if search_region is not None:
        parts = [p.strip() for p in search_region.split(",")]
        try:
            fields["search_region"] = [float(p) for p in parts]
        except ValueError:
            raise _fail(f"--search-region must be six numbers XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX, "
                        f"got {search_region!r}") from None
    for name, value in (("exceeding_ratio", exceeding_ratio), ("missing_ratio", missing_ratio),
                        ("min_volume", min_volume), ("ratio_window", ratio_window)):
        if value is not None:
            fields[name] = value
    try:
        params = ComparisonParams.model_validate(fields)
    except ValidationError as e:
        msg = format_validation_error(e).replace("search_region", "--search-region")
        for name in ("exceeding_ratio", "missing_ratio", "min_volume"):
            msg = msg.replace(name, "--" + name.replace("_", "-"))
        raise _fail(msg) from None

    def load_map(path: Path, what: str) -> LeafSet:
        if path.suffix.lower() not in MAP_SUFFIXES:
            raise _fail(f"{what} {path}: a map must be a .bt or .ot file")
        try:
            return load_octomap(path).leaves
        except (OctomapFormatError, OSError, ValueError) as e:
            raise _fail(f"{what} {path}: cannot read map: {e}") from None

    model_obj: LeafSet | RegionModel
    if model.suffix.lower() in MAP_SUFFIXES:
        model_obj = load_map(model, "model")
    elif model.suffix.lower() in (".yaml", ".yml", ".json"):
        try:
            model_obj = RegionModel.load(model)
        except RegionsFileError as e:
            raise _fail(f"model {e}") from None
    else:
        raise _fail(f"model {model}: must be a .bt/.ot map or a .yaml/.yml/.json regions file")
    target_obj = load_map(target, "target")
    try:
        result = detect_changes(model_obj, target_obj, params, source=target.stem)
    except ValueError as e:
        raise _fail(str(e)) from None

    if format == "json":
        typer.echo(json.dumps(result.contract()))
        return
    t = Table(title=f"{len(result.changes)} change(s): {model.name} vs {target.name}",
              caption=f"{result.elapsed_ms:.1f} ms")
    for col in ("kind", "region", "center (m)", "volume (L)", "size (m)", "cells", "conf"):
        t.add_column(col, justify="left" if col in ("kind", "region") else "right")
    for c in result.changes:
        size = [hi - lo for lo, hi in zip(c.bbox_min, c.bbox_max, strict=True)]
        t.add_row(
            f"[{'red' if c.kind.value == 'exceeding' else 'yellow'}]{c.kind.value}[/]",
            "-" if c.region is None else str(c.region),
            ", ".join(f"{v:.3f}" for v in c.center),
            f"{c.volume * 1e3:.3f}",
            " x ".join(f"{v:.2f}" for v in size),
            str(c.cells),
            f"{c.confidence:.2f}",
        )
    Console().print(t)
