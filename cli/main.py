"""`octodiff`: the command line. Each group of subcommands lives in its own module."""

from __future__ import annotations

import typer

from octodiff.cli import (
    compare_cmd,
    demo_cmd,
    eval_cmd,
    feed_cmd,
    map_cmd,
    service_cmd,
    sim_cmd,
)

app = typer.Typer(
    name="octodiff",
    help="Spatial change detection and World Model sync for fleets of mobile robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("demo", short_help="The embedded demo: a simulated robot, every service, one "
            "laptop, no router.")(demo_cmd.demo)
app.add_typer(map_cmd.app, name="map")
app.command("compare", short_help="Changes between a model (map or regions) and a target "
            "map.")(compare_cmd.compare)
app.command("eval", short_help="The seed's evaluation protocol: TPR/FPR table and ROC "
            "curves.")(eval_cmd.eval_command)
app.add_typer(sim_cmd.app, name="sim")
app.command("record", short_help="Record live Zenoh keys into an MCAP file.")(feed_cmd.record)
app.command("replay", short_help="Replay an MCAP recording onto its Zenoh keys.")(
    feed_cmd.replay)
service_cmd.register(app)  # run, up, router, status, param


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v

    typer.echo(v("octodiff"))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
