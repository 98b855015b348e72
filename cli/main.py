"""`octodiff`: the command line. Each group of subcommands lives in its own module."""

from __future__ import annotations

import typer

from octodiff.cli import (
    calibrate_cmd,
    compare_cmd,
    demo_cmd,
    eval_cmd,
    feed_cmd,
    map_cmd,
    merge_cmd,
    regions_cmd,
    service_cmd,
    sim_cmd,
    view_cmd,
    watch_cmd,
    worldmodel_cmd,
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
app.add_typer(eval_cmd.app, name="eval", short_help="Evaluations: the seed's protocol "
              "(TPR/FPR, ROC curves) and the object-level situations.")
app.add_typer(sim_cmd.app, name="sim")
app.command("record", short_help="Record live Zenoh keys into an MCAP file.")(feed_cmd.record)
app.command("replay", short_help="Replay an MCAP recording onto its Zenoh keys.")(
    feed_cmd.replay)
app.add_typer(calibrate_cmd.app, name="calibrate")
app.command("merge", short_help="Fuse a feed's frames into one downsampled cloud in the world "
            "frame.")(merge_cmd.merge)
service_cmd.register(app)  # run, up, router, status, param
app.add_typer(regions_cmd.app, name="regions")
app.add_typer(worldmodel_cmd.app, name="worldmodel")
app.command("watch", short_help="A live terminal view of robots, services, changes and World "
            "Model updates.")(watch_cmd.watch)
app.command("view", short_help="Open a recording or a live stream in the Rerun viewer with "
            "the project's blueprint.")(view_cmd.view)


@app.command("secure-config", add_help_option=False, context_settings={
    "allow_extra_args": True, "ignore_unknown_options": True},
    short_help="Write the TLS + password + ACL Zenoh configs of a fleet (deploy/secure).")
def secure_config(ctx: typer.Context) -> None:
    """Router, planner and robot configs for a secure fleet; `--help` for the options."""
    from octodiff.services import secure_config as sc

    raise typer.Exit(sc.main(ctx.args))


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v

    typer.echo(v("octodiff"))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
