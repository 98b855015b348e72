"""`octodiff`: the command line. Each group of subcommands lives in its own module."""

from __future__ import annotations

import typer

from octodiff.cli import compare_cmd, demo_cmd, feed_cmd, map_cmd, service_cmd

app = typer.Typer(
    name="octodiff",
    help="Spatial change detection and World Model sync for fleets of mobile robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(map_cmd.app, name="map")
app.add_typer(__import__("octodiff.cli.sim_cmd", fromlist=["app"]).app, name="sim")
app.command("eval")(__import__("octodiff.cli.eval_cmd", fromlist=["x"]).eval_command)
app.command("compare")(compare_cmd.compare)
service_cmd.register(app)  # run, up, router, status, param
app.command("record")(feed_cmd.record)
app.command("replay")(feed_cmd.replay)
app.command("demo")(demo_cmd.demo)


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v

    typer.echo(v("octodiff"))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
