"""`octodiff worldmodel`: look at, check and export World Models (scene graph JSON).

    octodiff worldmodel sample -o supermarket.json        # the shipped sample
    octodiff worldmodel from-scene scene.yaml -o wm.json  # a sim scene's World Model
    octodiff worldmodel check wm.json                     # valid? what is in it
    octodiff worldmodel show wm.json --name pallet        # a table of nodes, world poses
    octodiff worldmodel show --fleet site1 --connect tcp/10.0.0.2:7447   # the live model
    octodiff worldmodel export --fleet site1 -o now.json  # the live model, seed JSON
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from octodiff.cli.service_cmd import (
    _close,
    _Connect,
    _Discover,
    _fail,
    _Fleet,
    _Listen,
    _Mode,
    _Multicast,
    _open,
    _Timeout,
    _ZConfig,
)

if TYPE_CHECKING:
    from octodiff.common.scene_graph import SceneGraph

app = typer.Typer(help="World Models: check, show, export (the seed's scene graph JSON).",
                  no_args_is_help=True)

_Out = Annotated[Path, typer.Option("-o", "--out", help="JSON file to write")]


def _load(path: Path) -> tuple[SceneGraph, int]:
    from octodiff.common.scene_graph import SceneGraph, SceneGraphError

    try:
        return SceneGraph.load(path)
    except (OSError, SceneGraphError) as e:
        raise _fail(str(e)) from None


def _live(fleet: str | None, zenoh_config: Path | None, mode: str | None,
          connect: list[str] | None, listen: list[str] | None, multicast: bool | None,
          discover: float, timeout: float) -> tuple[SceneGraph, int]:
    from octodiff.common.codec import DecodeError, decode
    from octodiff.common.keys import WorldModelKeys
    from octodiff.common.scene_graph import SceneGraph
    from octodiff.common.worldmodel_messages import WorldModelState

    session, fleet_name = _open(fleet, zenoh_config, mode, connect, listen, multicast,
                                discover)
    try:
        for r in session.get(WorldModelKeys(fleet_name).state, timeout=timeout):
            if r.ok is None:
                continue
            try:
                st = decode(r.ok.payload.to_bytes(), WorldModelState)
            except DecodeError as e:
                raise _fail(f"the planner's answer is not a World Model state: {e}") from None
            return SceneGraph(st.nodes, frame=st.frame), st.revision
    finally:
        _close(session)
    raise _fail(f"no World Model answered on fleet {fleet_name!r} within {timeout} s "
                "(is the worldmodel service running and reachable?)")


def _summary(graph: SceneGraph, revision: int) -> dict[str, Any]:
    names = Counter(n.name for n in graph)
    removed = sorted(n.id for n in graph if n.state == "removed")
    return {"revision": revision, "nodes": len(graph), "roots": len(graph.roots()),
            "by_name": dict(sorted(names.items())), "removed": removed}


@app.command("check")
def check(path: Annotated[Path, typer.Argument(help="World Model JSON")]) -> None:
    """Validate a World Model file; print what is in it (JSON). Exit 1 with the reason if
    it is not a valid scene graph."""
    g, rev = _load(path)
    typer.echo(json.dumps({"file": str(path), **_summary(g, rev)}))


@app.command("show")
def show(
    path: Annotated[Path | None, typer.Argument(help="World Model JSON (omit: the live "
                                                "model of --fleet)")] = None,
    name: Annotated[list[str] | None, typer.Option("--name", help="only nodes of this type "
                                                   "(repeatable)")] = None,
    format: Annotated[str, typer.Option("--format", help="table or json")] = "table",
    fleet: _Fleet = None, timeout: _Timeout = 3.0, discover: _Discover = 0.5,
    zenoh_config: _ZConfig = None, mode: _Mode = None, connect: _Connect = None,
    listen: _Listen = None, multicast: _Multicast = None,
) -> None:
    """Nodes with their world position, size, state and last change."""
    if format not in ("table", "json"):
        raise _fail(f"--format {format!r}: expected table or json")
    g, rev = _load(path) if path is not None else _live(
        fleet, zenoh_config, mode, connect, listen, multicast, discover, timeout)
    rows = []
    for n in g:
        if name and n.name not in name:
            continue
        box = g.world_box(n.id)
        rows.append({
            "id": n.id, "name": n.name, "state": n.state,
            "position": [round(float(v), 3) for v in g.world_position(n.id)],
            "size": [round(float(v), 3) for v in (box[1] - box[0])] if box else None,
            "revision": n.revision, "source": n.source})
    if format == "json":
        typer.echo(json.dumps({"revision": rev, "nodes": rows}))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"World Model revision {rev}: {len(rows)} of {len(g)} node(s)")
    for col in ("id", "name", "state", "x", "y", "z", "size", "rev", "source"):
        t.add_column(col, no_wrap=True, justify="right" if col in "xyz rev" else "left")
    for r in rows:
        size = " x ".join(f"{v:.2f}" for v in r["size"]) if r["size"] else "-"
        t.add_row(r["id"], r["name"], r["state"], *(f"{v:.3f}" for v in r["position"]), size,
                  str(r["revision"]), r["source"] or "")
    con = Console()
    (con if con.is_terminal else Console(width=160)).print(t)


@app.command("export")
def export(
    out: _Out,
    fleet: _Fleet = None, timeout: _Timeout = 3.0, discover: _Discover = 0.5,
    zenoh_config: _ZConfig = None, mode: _Mode = None, connect: _Connect = None,
    listen: _Listen = None, multicast: _Multicast = None,
) -> None:
    """Write the live World Model of a fleet as seed-shaped JSON (with its revision)."""
    g, rev = _live(fleet, zenoh_config, mode, connect, listen, multicast, discover, timeout)
    g.save(out, revision=rev)
    typer.echo(json.dumps({"file": str(out), **_summary(g, rev)}))


@app.command("sample")
def sample(out: _Out) -> None:
    """Write the shipped sample World Model (the supermarket scene of ``octodiff sim``)."""
    from octodiff.sim_feeds.world_model import sample_world_model

    g = sample_world_model()
    g.save(out)
    typer.echo(json.dumps({"file": str(out), **_summary(g, 0)}))


@app.command("from-scene")
def from_scene(
    scene: Annotated[Path, typer.Argument(help="a sim scene file (YAML / JSON)")],
    out: _Out,
    aisles: Annotated[bool, typer.Option(help="add the loop aisle's nodes")] = True,
) -> None:
    """The World Model of a sim scene (same ids; moving objects left out)."""
    from octodiff.sim_feeds.scene import Scene
    from octodiff.sim_feeds.world_model import world_model_of

    try:
        sc = Scene.load(scene)
    except (OSError, ValueError) as e:
        raise _fail(f"{scene}: {e}") from None
    g = world_model_of(sc, aisles=aisles)
    g.save(out)
    typer.echo(json.dumps({"file": str(out), **_summary(g, 0)}))
