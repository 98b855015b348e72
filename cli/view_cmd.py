"""`octodiff view FILE.rrd | --connect URL`: the Rerun viewer with the project's blueprint.

The blueprint (:func:`octodiff.services.viz.blueprint`) is written to an ``.rbl`` file and
handed to the viewer binary that ``rerun-sdk`` ships, next to the recording or the gRPC url of
a live stream (``octodiff run viz --set rerun_serve=true`` serves one at
``rerun+http://HOST:9876/proxy``). ``--dry-run`` writes the blueprint and prints the command
as JSON instead of starting the viewer. Exit status: the viewer's; 2 on bad input.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["rerun_executable", "view", "viewer_command", "write_blueprint"]

URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def rerun_executable() -> str:
    """The viewer binary of the installed rerun-sdk (its ``rerun_cli`` package), else the
    ``rerun`` next to this Python or on PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or \
        shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the Rerun viewer (`rerun`, shipped with rerun-sdk) is not "
                                "installed")
    return found


def write_blueprint(path: Path, application_id: str) -> Path:
    """The project's blueprint as an ``.rbl`` file for recordings of ``application_id``."""
    from octodiff.services.viz import blueprint

    path.parent.mkdir(parents=True, exist_ok=True)
    blueprint().save(application_id, str(path))
    return path


def viewer_command(recording: Path | None, url: str | None, blueprint_file: Path) -> list[str]:
    """The viewer's command line for a recording file or a live gRPC url; ``ValueError``
    naming what is wrong."""
    if (recording is None) == (url is None):
        raise ValueError("give one of FILE.rrd and --connect URL")
    if recording is not None:
        if not recording.is_file():
            raise ValueError(f"{recording}: no such file")
        return [rerun_executable(), str(recording), str(blueprint_file)]
    assert url is not None
    if not url.startswith(URL_SCHEMES):
        raise ValueError(f"--connect {url!r}: a Rerun gRPC url starts with "
                         f"{', '.join(URL_SCHEMES)} (e.g. rerun+http://127.0.0.1:9876/proxy)")
    return [rerun_executable(), "--connect", url, str(blueprint_file)]


def view(
    recording: Annotated[Path | None, typer.Argument(help="an .rrd recording (omit with "
                                                     "--connect)")] = None,
    connect: Annotated[str | None, typer.Option(
        "--connect", help="a live stream's gRPC url, e.g. rerun+http://127.0.0.1:9876/proxy")]
    = None,
    application_id: Annotated[str, typer.Option(
        "--application-id", help="the recordings' application id (the viz service's "
        "`application_id`)")] = "octodiff",
    blueprint_out: Annotated[Path | None, typer.Option(
        "--blueprint-out", help="where the .rbl blueprint goes (default: the temp folder)")]
    = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", "--print", help="write the blueprint, "
                                          "print the command as JSON, start nothing")] = False,
) -> None:
    """Open a recording or a live stream in the Rerun viewer with the project's blueprint."""
    bp = blueprint_out if blueprint_out is not None else \
        Path(tempfile.gettempdir()) / f"octodiff-blueprint-{application_id}.rbl"
    try:
        cmd = viewer_command(recording, connect, bp)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    write_blueprint(bp, application_id)
    if dry_run:
        typer.echo(json.dumps({"command": cmd, "blueprint": str(bp)}))
        return
    raise typer.Exit(subprocess.run(cmd, check=False).returncode)
