"""`octodiff regions list|add|remove FILE`: edit a regions file (mode 2), and with
``--robot`` also a running comparator's regions, without restarting it.

    octodiff regions list regions.yaml [--format table|json]
    octodiff regions add regions.yaml --id slot-4 --state free --box 0,0,0,0.4,0.3,0.3
    octodiff regions remove regions.yaml --id slot-4 --robot r1 --fleet lab
    octodiff regions from-worldmodel regions.yaml --worldmodel wm.json

The file is the source of truth: every command validates the whole edited model first (a bad
box, a repeated or unknown id: exit 2, the file untouched), then writes it whole (a temporary
file renamed over it). With ``--robot`` the new model then goes to that robot's comparator
as its live ``regions`` parameter and the command waits for the comparator to confirm (no
answer or refused: exit 1; the file keeps the edit). Each edit prints one JSON line.

``from-worldmodel`` makes the whole file from a World Model (box, pallet, obstacle and rack
structure nodes occupied, aisles free: :mod:`octodiff.common.worldmodel_regions`).
"""

from __future__ import annotations

import functools
import inspect
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

# the Zenoh options and errors exactly as `octodiff param` has them
from octodiff.cli.service_cmd import _fail, _Mode, _Multicast, _ZConfig

if TYPE_CHECKING:
    from octodiff.common.regions import RegionModel

app = typer.Typer(help="Edit regions files (mode 2) and a running comparator's regions.",
                  no_args_is_help=True)

_File = Annotated[Path, typer.Argument(help="regions file (.yaml, .yml or .json)")]
# --fleet and --connect word their help unlike service_cmd's (kept: the CLI stays as it was)
_Fleet = Annotated[str | None, typer.Option("--fleet", help="fleet (env OCTODIFF_FLEET)")]
_Connect = Annotated[list[str] | None, typer.Option("--connect", help="Zenoh endpoint "
                                                    "(repeatable), e.g. tcp/127.0.0.1:7447")]
_Robot = Annotated[str | None, typer.Option("--robot", help="also update this robot's "
                                            "running comparator")]
_Comparator = Annotated[str, typer.Option("--comparator", help="the comparator's instance "
                                          "name")]
_Timeout = Annotated[float, typer.Option("--timeout", help="seconds to wait for the "
                                         "comparator's confirmation")]


@dataclass(frozen=True)
class Live:
    """Where a running comparator is (``robot`` None: the file only)."""

    robot: str | None
    fleet: str | None = None
    comparator: str = "comparator"
    zenoh_config: Path | None = None
    mode: str | None = None
    connect: tuple[str, ...] = ()
    multicast: bool | None = None
    timeout: float = 5.0


def _load(path: Path, *, missing_ok: bool) -> RegionModel:
    from octodiff.common.regions import (
        REGION_SUFFIXES,
        RegionModel,
        RegionsFileError,
        load_regions,
    )

    if path.suffix.lower() not in REGION_SUFFIXES:
        raise _fail(f"{path}: a regions file ends in {', '.join(REGION_SUFFIXES)}")
    if missing_ok and not path.exists():
        return RegionModel(regions=[])
    try:
        return load_regions(path)
    except RegionsFileError as e:
        raise _fail(str(e)) from None


def _push(model: RegionModel, live: Live) -> dict[str, Any]:
    """Put ``model`` as the comparator's ``regions`` parameter; its confirmation."""
    from octodiff.cli.service_cmd import _open, _put_params, _who
    from octodiff.common import keys as K
    from octodiff.services.session import close

    assert live.robot is not None
    session, fleet = _open(live.fleet, live.zenoh_config, live.mode, list(live.connect), None,
                           live.multicast, 0.5)
    try:
        try:
            key = K.key(fleet, live.robot, "params", live.comparator)
        except K.KeyNameError as e:
            raise _fail(str(e)) from None
        # one confirmation is enough: a robot runs one comparator of that name
        rid, states = _put_params(session, key, {"regions": model.model_dump(mode="json")},
                                  f"octodiff regions ({_who()})", live.timeout,
                                  lambda got, r: any(s.last_request_id == r for s in got))
    finally:
        close(session)
    done = [s for s in states if s.last_request_id == rid]
    if not done:
        raise _fail(f"no confirmation from {live.comparator} of robot {live.robot} on {key} "
                    f"within {live.timeout} s (the file is updated)", 1)
    st = done[0]
    if not st.last_ok:
        raise _fail(f"{live.comparator} of robot {live.robot} refused the regions: "
                    f"{st.last_error} (the file is updated)", 1)
    return {"robot": live.robot, "service": st.service, "revision": st.revision}


def _commit(model: RegionModel, path: Path, live: Live, **what: Any) -> None:
    """Write ``model`` to ``path``, push it to the live comparator if asked, print one JSON
    line (``what`` + the file, the region count, the live confirmation)."""
    from octodiff.common.regions import RegionsFileError

    try:
        model.save(path)
    except RegionsFileError as e:
        raise _fail(str(e)) from None
    except OSError as e:
        raise _fail(f"{path}: cannot write: {e.strerror or e}") from None
    out = {**what, "file": str(path), "regions": len(model.regions), "live": None}
    if live.robot is not None:
        out["live"] = _push(model, live)
    typer.echo(json.dumps(out))


def _live(robot: str | None, fleet: str | None, comparator: str, zenoh_config: Path | None,
          mode: str | None, connect: list[str] | None, multicast: bool | None,
          timeout: float) -> Live:
    if robot is None and (fleet is not None or connect):
        raise _fail("--fleet / --connect need --robot (the robot whose comparator to update)")
    return Live(robot, fleet, comparator, zenoh_config, mode, tuple(connect or ()), multicast,
                timeout)


#: The options of an edit that also goes to a running comparator, in ``--help`` order:
#: parameter name, type with its option, default. They make ``_live``'s arguments.
_LIVE_OPTIONS: tuple[tuple[str, Any, Any], ...] = (
    ("robot", _Robot, None), ("fleet", _Fleet, None), ("comparator", _Comparator, "comparator"),
    ("zenoh_config", _ZConfig, None), ("mode", _Mode, None), ("connect", _Connect, None),
    ("multicast", _Multicast, None), ("timeout", _Timeout, 5.0))


def _with_live_options(command: Callable[..., None]) -> Callable[..., None]:
    """``command``, whose last parameter is ``*, live: Live``, as a Typer command that has the
    ``_LIVE_OPTIONS`` in place of ``live`` and checks them (``_live``) before ``command``
    runs. Typer builds a command's options from its signature, so the editing commands
    share one declaration of these options instead of repeating eight parameters each."""
    sig = inspect.signature(command, eval_str=True)  # Typer does not re-read a __signature__
    *own, last = sig.parameters.values()
    if last.name != "live":
        raise TypeError(f"{command.__name__}: the last parameter must be `*, live: Live`")
    extra = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default,
                               annotation=annotation)
             for name, annotation, default in _LIVE_OPTIONS]

    @functools.wraps(command)
    def with_live(**kwargs: Any) -> None:
        live = _live(**{name: kwargs.pop(name) for name, _, _ in _LIVE_OPTIONS})
        command(**kwargs, live=live)

    params = [*own, *extra]
    with_live.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    with_live.__annotations__ = {p.name: p.annotation for p in params} | {"return": None}
    return with_live


@app.command("list")
def list_regions(
    file: _File,
    format: Annotated[str, typer.Option("--format", help="table or json")] = "table",
) -> None:
    """Print the regions of a file."""
    if format not in ("table", "json"):
        raise _fail(f"--format {format!r}: expected table or json")
    model = _load(file, missing_ok=False)
    if format == "json":
        typer.echo(json.dumps(model.model_dump(mode="json", exclude_none=True)))
        return
    from rich.console import Console
    from rich.table import Table

    sr = model.search_region
    t = Table()
    for col in ("id", "expect", "center", "size", "yaw"):
        t.add_column(col, justify="left" if col in ("id", "expect") else "right")
    for r in model.regions:
        t.add_row(str(r.id), r.expect.value, ", ".join(f"{v:.3f}" for v in r.center),
                  ", ".join(f"{v:.3f}" for v in r.size), f"{r.yaw:.3f}")
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(f"{file}: {len(model.regions)} region(s)" + (
        f", search region {sr.as_list()}" if sr is not None else ""), soft_wrap=True,
        highlight=False)
    console.print(t)


@app.command("add")
@_with_live_options
def add(
    file: _File,
    region_id: Annotated[str, typer.Option("--id", help="new region id")],
    state: Annotated[str, typer.Option("--state", help="free or occupied: what the box "
                                       "should be")],
    box: Annotated[str, typer.Option("--box", help="x0,y0,z0,x1,y1,z1 in metres")],
    yaw: Annotated[float, typer.Option("--yaw", help="rotation about +z, radians")] = 0.0,
    *,
    live: Live,
) -> None:
    """Add a region (the file is created if it does not exist)."""
    from octodiff.common.regions import find_region_id, region_from_box

    if state not in ("free", "occupied"):
        raise _fail(f"--state {state!r}: expected free or occupied")
    try:
        region = region_from_box(region_id, box, state, yaw)
    except ValueError as e:
        raise _fail(f"--box {box!r}: {e}") from None
    model = _load(file, missing_ok=True)
    if find_region_id(model, region_id) is not None:
        raise _fail(f"{file}: region id {region_id!r} already exists")
    model.add(region)
    _commit(model, file, live, added=region_id)


@app.command("remove")
@_with_live_options
def remove(
    file: _File,
    region_id: Annotated[str, typer.Option("--id", help="id of the region to remove")],
    *,
    live: Live,
) -> None:
    """Remove a region by id."""
    from octodiff.common.regions import find_region_id

    model = _load(file, missing_ok=False)
    rid = find_region_id(model, region_id)
    if rid is None:
        known = ", ".join(str(i) for i in model.ids()) or "none"
        raise _fail(f"{file}: no region with id {region_id!r} (known: {known})")
    model.remove(rid)
    _commit(model, file, live, removed=region_id)


@app.command("from-worldmodel")
@_with_live_options
def from_worldmodel(
    file: _File,
    worldmodel: Annotated[Path, typer.Option("--worldmodel", "-w", help="World Model JSON "
                                             "(`octodiff worldmodel export` / `sample`)")],
    aisle_band: Annotated[float, typer.Option(help="width of the free band along each aisle, "
                                              "m")] = 0.6,
    search_region: Annotated[str | None, typer.Option(
        "--search-region", help="x0,y0,z0,x1,y1,z1: where changes are looked for")] = None,
    *,
    live: Live,
) -> None:
    """Regions from a World Model: every box, pallet and obstacle (and a rack's structure)
    occupied, the aisles and empty slots free; region ids are the node ids. Replaces FILE."""
    from octodiff.common.regions import parse_box
    from octodiff.common.scene_graph import SceneGraph, SceneGraphError
    from octodiff.common.worldmodel_regions import regions_from_worldmodel

    try:
        graph, rev = SceneGraph.load(worldmodel)
    except (OSError, SceneGraphError) as e:
        raise _fail(str(e)) from None
    sr = None
    if search_region is not None:
        try:
            lo, hi = parse_box(search_region)
        except ValueError as e:
            raise _fail(f"--search-region {search_region!r}: {e}") from None
        sr = [*lo, *hi]
    model = regions_from_worldmodel(graph, aisle_band=aisle_band, search_region=sr)
    _commit(model, file, live, worldmodel=str(worldmodel), worldmodel_revision=rev)
