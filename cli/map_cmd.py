"""`octodiff map ...`: build occupancy maps from recorded data, inspect and convert them."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="Build, inspect and convert occupancy maps (.bt / .ot).",
                  no_args_is_help=True)
err = Console(stderr=True)


def _fail(msg: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {msg}")
    return typer.Exit(2)


def _parse_vec3(text: str, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise _fail(f"{what} must be three numbers X,Y,Z, got {text!r}")
    return v


def _check_out(path: Path) -> None:
    if path.suffix not in (".bt", ".ot"):
        raise _fail(f"output must end in .bt or .ot, got {path.name!r}")


@app.command()
def build(
    inputs: Annotated[list[Path], typer.Argument(help="PCD/PLY files or folders, depth PNGs, "
                                                      "TUM or 3DMatch sequence folders")],
    output: Annotated[Path, typer.Option("-o", "--output", help="map to write (.bt or .ot)")],
    resolution: Annotated[float, typer.Option("--resolution", "-r", help="leaf size in m")],
    max_range: Annotated[float, typer.Option(help="longest ray integrated, m (-1: no limit)")]
    = -1.0,
    origin: Annotated[str | None, typer.Option(help="sensor origin X,Y,Z for every cloud "
                                                     "(default: the PCD VIEWPOINT)")] = None,
    intrinsics: Annotated[str | None, typer.Option(help="for depth PNGs: preset (fr1, fr2, "
                                                         "fr3, ros_default), PCL XML or 3x3 "
                                                         "matrix file")] = None,
    depth_scale: Annotated[float | None, typer.Option(help="depth units per metre")] = None,
    fast: Annotated[bool, typer.Option(help="one ray per distinct end cell (OctoMap's "
                                            "discretize)")] = False,
    stride: Annotated[int, typer.Option(help="use every n-th frame")] = 1,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Integrate scans into an occupancy map and write it; prints the map summary."""
    from octodiff.common.cloud_io import open_inputs
    from octodiff.common.map_summary import summarize
    from octodiff.common.occupancy_map import OccupancyMap

    _check_out(output)
    fixed_origin = _parse_vec3(origin, "--origin") if origin else None
    try:
        m = OccupancyMap(resolution)
        stream = open_inputs(inputs, intrinsics=intrinsics, depth_scale=depth_scale,
                             stride=stride)
    except (ValueError, FileNotFoundError) as e:
        raise _fail(str(e)) from None
    rays = dropped = 0
    t0 = time.perf_counter()
    with Progress(TextColumn("integrating"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=err, disable=quiet) as bar:
        task = bar.add_task("scans", total=len(stream))
        try:
            for scan in stream:
                o = fixed_origin if fixed_origin is not None else scan.origin
                st = m.insert_point_cloud(scan.points, o, max_range, discretize=fast)
                rays += st.rays
                dropped += st.dropped_nonfinite + st.dropped_out_of_bounds
                bar.advance(task)
        except ValueError as e:
            raise _fail(str(e)) from None
    elapsed = time.perf_counter() - t0
    m.save(output)
    s = summarize(m.to_leaves(), float(m.sensor_model.lo_threshold), m.memory_bytes())
    out = {"output": str(output), "scans": stream.produced, "rays": rays,
           "dropped_points": dropped, "seconds": round(elapsed, 3), **s.model_dump()}
    if not quiet:
        _print_summary(out)
    typer.echo(json.dumps(out))


def _print_summary(d: dict[str, object]) -> None:
    t = Table(show_header=False, box=None)
    for k, v in d.items():
        t.add_row(k, str(v))
    err.print(t)


@app.command()
def info(
    path: Annotated[Path, typer.Argument(help=".bt or .ot map")],
    format: Annotated[str, typer.Option("--format", help="table or json")] = "table",
) -> None:
    """Resolution, leaf counts, occupied/free volume, bounds and memory of a map file."""
    from octodiff.common.map_summary import summarize
    from octodiff.common.occupancy_map import OccupancyMap
    from octodiff.common.octomap_io import OctomapFormatError, load_octomap

    if format not in ("table", "json"):
        raise _fail(f"--format must be table or json, got {format!r}")
    try:
        f = load_octomap(path)
    except (OctomapFormatError, OSError) as e:
        raise _fail(f"{path}: {e}") from None
    m = OccupancyMap.from_leaves(f.leaves)
    s = summarize(f.leaves, 0.0, m.memory_bytes())
    d = {"path": str(path), "tree_id": f.tree_id, "format": f.file_format, **s.model_dump()}
    if format == "json":
        typer.echo(json.dumps(d))
    else:
        t = Table(title=str(path), show_header=False)
        for k, v in d.items():
            t.add_row(k, str(v))
        Console().print(t)


@app.command()
def convert(
    src: Annotated[Path, typer.Argument(help="input .bt or .ot")],
    dst: Annotated[Path, typer.Argument(help="output .bt or .ot")],
) -> None:
    """Convert between .bt and .ot (or re-write a file as itself). .ot -> .bt keeps only
    occupied/free; .bt -> .ot gets OctoMap's clamping values as log-odds."""
    from octodiff.common.octomap_io import OctomapFormatError, load_octomap, save_octomap

    _check_out(dst)
    try:
        f = load_octomap(src)
    except (OctomapFormatError, OSError) as e:
        raise _fail(f"{src}: {e}") from None
    save_octomap(f.leaves, dst, tree_id=f.tree_id if dst.suffix == ".ot" else "OcTree",
                 colors=f.colors if dst.suffix == ".ot" else None)
    typer.echo(json.dumps({"input": str(src), "output": str(dst), "leaves": len(f.leaves)}))
