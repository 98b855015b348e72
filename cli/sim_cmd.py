"""`octodiff sim ...`: synthetic scenes, simulated camera runs recorded to MCAP, recording info."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="Synthetic scenes and camera runs, recorded as MCAP wire traffic.",
                  no_args_is_help=True)
err = Console(stderr=True)


class SceneName(StrEnum):
    LAB_RACK = "lab-rack"
    SUPERMARKET = "supermarket"


class TrajectoryName(StrEnum):
    ARM_SWEEP = "arm-sweep"
    LOOP_DRIVE = "loop-drive"


class Resolution(StrEnum):
    VGA = "vga"
    QVGA = "qvga"


def _fail(msg: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {msg}")
    return typer.Exit(2)


@app.command()
def scene(
    name: Annotated[SceneName, typer.Argument(help="scene generator")],
    output: Annotated[Path, typer.Option("-o", "--output", help="scene file (.yaml or .json)")],
    seed: Annotated[int, typer.Option(help="random seed of the generator")] = 0,
) -> None:
    """Generate a scene (the seed's lab rack, or a kitting supermarket) and save it."""
    from octodiff.sim_feeds.scene import lab_rack, supermarket

    if seed < 0:
        raise _fail(f"--seed must be >= 0, got {seed}")
    s = lab_rack(seed) if name == SceneName.LAB_RACK else supermarket(seed)
    s.save(output)
    typer.echo(json.dumps({"output": str(output), "scene": s.name, "seed": seed,
                           "objects": len(s.objects)}))


@app.command()
def record(
    scene_path: Annotated[Path, typer.Option("--scene", help="scene file from `sim scene`")],
    output: Annotated[Path, typer.Option("-o", "--output", help="recording to write (.mcap)")],
    trajectory: Annotated[TrajectoryName, typer.Option(help="camera path")]
    = TrajectoryName.ARM_SWEEP,
    duration: Annotated[float | None, typer.Option(help="seconds (default: the trajectory's: "
                                                        "90 s sweep, one lap)")] = None,
    fps: Annotated[float, typer.Option(help="frames per second")] = 30.0,
    fleet: Annotated[str, typer.Option(help="fleet name in the keys")] = "sim",
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "robot1",
    resolution: Annotated[Resolution, typer.Option(help="camera resolution")] = Resolution.VGA,
    seed: Annotated[int, typer.Option(help="noise and pose-error seed")] = 0,
    ideal: Annotated[bool, typer.Option(help="no depth noise, no pose errors")] = False,
    color: Annotated[bool, typer.Option(help="record colour images too")] = True,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Render a simulated depth camera along a trajectory and record DepthImage, ColorImage
    and TFMessage wire messages on the robot's keys."""
    from octodiff.common.camera import Intrinsics
    from octodiff.common.keys import KeyNameError, RobotKeys
    from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
    from octodiff.sim_feeds.recording import RecordingWriter, record_frames
    from octodiff.sim_feeds.scene import Scene
    from octodiff.sim_feeds.trajectory import ArmSweep, LoopDrive, Trajectory

    if not fps > 0:
        raise _fail(f"--fps must be positive, got {fps}")
    if duration is not None and not duration > 0:
        raise _fail(f"--duration must be positive, got {duration}")
    try:
        keys = RobotKeys(fleet, robot)
    except KeyNameError as e:
        raise _fail(str(e)) from None
    try:
        sc = Scene.load(scene_path)
    except (OSError, ValueError) as e:
        raise _fail(f"{scene_path}: {e}") from None
    try:
        traj: Trajectory = (ArmSweep.for_rack(sc) if trajectory == TrajectoryName.ARM_SWEEP
                            else LoopDrive.from_scene(sc))
    except (KeyError, ValueError) as e:
        raise _fail(f"trajectory {trajectory.value} does not fit scene {sc.name!r}: {e}") from None
    k = Intrinsics.kinect_vga() if resolution == Resolution.VGA else Intrinsics.kinect_qvga()
    noise = NoiseConfig.ideal() if ideal else NoiseConfig(seed=seed)
    perr = PoseErrorConfig.none() if ideal else PoseErrorConfig(seed=seed)
    n_frames = traj.stamps(fps, duration).size
    frames = render_sequence(sc, traj, intrinsics=k, noise=noise, fps=fps, duration=duration,
                             pose_error=perr)
    meta = {"scene": sc.name, "scene_seed": str(sc.seed), "trajectory": trajectory.value,
            "fps": str(fps), "seed": str(seed), "ideal": str(ideal)}
    with (
        RecordingWriter(output, metadata=meta) as w,
        Progress(TextColumn("rendering"), BarColumn(), MofNCompleteColumn(),
                 TimeElapsedColumn(), console=err, disable=quiet) as bar,
    ):
        task = bar.add_task("frames", total=n_frames)
        n = record_frames(frames, w, fleet, robot, color=color,
                          on_frame=lambda _f: bar.advance(task))
        messages = w.count
    typer.echo(json.dumps({"output": str(output), "frames": n, "messages": messages,
                           "keys": [keys.tf, keys.depth] + ([keys.color] if color else []),
                           "bytes": output.stat().st_size}))


@app.command("record-dataset")
def record_dataset_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="TUM or 3DMatch sequence folders, "
                                                      "PCD/PLY files or folders")],
    output: Annotated[Path, typer.Option("-o", "--output", help="recording to write (.mcap)")],
    fleet: Annotated[str, typer.Option(help="fleet name in the keys")] = "lab",
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "robot1",
    intrinsics: Annotated[str | None, typer.Option(help="override: preset (fr1, fr2, fr3, "
                                                         "ros_default), PCL XML or 3x3 "
                                                         "matrix file")] = None,
    depth_scale: Annotated[float | None, typer.Option(help="depth units per metre")] = None,
    stride: Annotated[int, typer.Option(help="use every n-th frame")] = 1,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Record real data sets on disk as the wire messages a live camera sends (TFMessage +
    DepthImage for RGB-D sequences, PointCloud for cloud files), to replay them like one."""
    from octodiff.common.keys import KeyNameError, RobotKeys
    from octodiff.sim_feeds.datasets import record_dataset
    from octodiff.sim_feeds.recording import RecordingWriter

    try:
        RobotKeys(fleet, robot)
    except KeyNameError as e:
        raise _fail(str(e)) from None
    try:
        with (
            RecordingWriter(output, metadata={"source": ",".join(map(str, inputs))}) as w,
            Progress(TextColumn("recording"), TextColumn("{task.completed} messages"),
                     TimeElapsedColumn(), console=err, disable=quiet) as bar,
        ):
            task = bar.add_task("messages", total=None)
            n = record_dataset(inputs, w, fleet, robot, intrinsics=intrinsics,
                               depth_scale=depth_scale, stride=stride,
                               on_message=lambda _k: bar.advance(task))
    except (OSError, ValueError) as e:
        raise _fail(str(e)) from None
    typer.echo(json.dumps({"output": str(output), "messages": n,
                           "bytes": output.stat().st_size}))


@app.command()
def info(
    path: Annotated[Path, typer.Argument(help="recording (.mcap)")],
    selector: Annotated[str | None, typer.Option(help="only keys matching this Zenoh key "
                                                      "expression")] = None,
    format: Annotated[str, typer.Option("--format", help="table or json")] = "table",
) -> None:
    """Keys, schemas, message counts, sizes, duration and rates of a recording."""
    from octodiff.common.keys import KeyNameError
    from octodiff.sim_feeds.recording import RecordingReader

    if format not in ("table", "json"):
        raise _fail(f"--format must be table or json, got {format!r}")
    try:
        r = RecordingReader(path)
    except Exception as e:  # not an MCAP file, unreadable
        raise _fail(f"{path}: {e}") from None
    with r:
        try:
            stats = r.stats(selector)
        except KeyNameError as e:
            raise _fail(str(e)) from None
        duration = r.duration
        if selector is not None:  # the span of the selected keys' stamps
            firsts = [s.first_ns for s in stats.values() if s.first_ns is not None]
            lasts = [s.last_ns for s in stats.values() if s.last_ns is not None]
            duration = (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0
        d = {
            "path": str(path),
            "messages": sum(s.count for s in stats.values()),
            "duration_s": round(duration, 6),
            "start_ns": r.start_ns,
            "end_ns": r.end_ns,
            "keys": {
                k: {"schema": s.schema, "count": s.count, "bytes": s.bytes,
                    "rate_hz": round(s.rate_hz, 3)}
                for k, s in stats.items()
            },
        }
    if format == "json":
        typer.echo(json.dumps(d))
        return
    t = Table(title=f"{path}  ({d['messages']} messages, {d['duration_s']:.3f} s)")
    for col in ("key", "schema", "count", "rate Hz", "MB"):
        t.add_column(col, justify="right" if col in ("count", "rate Hz", "MB") else "left",
                     no_wrap=col == "key", min_width=len(col))
    for k, s in stats.items():
        t.add_row(k, s.schema, str(s.count), f"{s.rate_hz:.2f}", f"{s.bytes / 1e6:.2f}")
    Console().print(t)
