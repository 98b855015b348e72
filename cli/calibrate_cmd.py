"""`octodiff calibrate ...`: the camera's pose on the arm's end effector from touched points
(`solve`), picking points in a frame (`pick`), the "no ghost" check of a calibration on an
arm sweep (`check`), and a mobile robot's camera mount against the site's model map
(`mount`). The maths is in :mod:`octodiff.common.calibration` and
:mod:`octodiff.common.mount_calibration`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="Camera calibration: a wrist camera's hand-eye (solve, pick points, "
                  "check), a mobile robot's mount against the site map (mount).",
                  no_args_is_help=True)
err = Console(stderr=True)

F64 = npt.NDArray[np.float64]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]

#: exit status of `check` when the fused sweep shows a ghost
GHOST_EXIT = 1


def _fail(msg: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {msg}")
    return typer.Exit(2)


# --------------------------------------------------------------------------------------------
# The points file of `solve`
# --------------------------------------------------------------------------------------------


class ArmPose(BaseModel):
    """``world_from_ee`` typed in (off the teach pendant): position, and rotation as
    fixed-axis roll/pitch/yaw in degrees or a quaternion ``[x, y, z, w]``."""

    model_config = ConfigDict(extra="forbid")

    xyz: Vec3
    rpy_deg: Vec3 | None = None
    quat: Vec4 | None = None

    @model_validator(mode="after")
    def _one_rotation(self) -> ArmPose:
        if (self.rpy_deg is None) == (self.quat is None):
            raise ValueError("give the rotation as rpy_deg or as quat, one of them")
        return self

    def matrix(self) -> F64:
        from octodiff.common.frames import transform_from_xyz_quat, transform_from_xyz_rpy

        if self.quat is not None:
            return transform_from_xyz_quat(self.xyz, self.quat)
        return transform_from_xyz_rpy(self.xyz, np.radians(np.asarray(self.rpy_deg)))


class PointSpec(BaseModel):
    """Side one for one point: its world position typed in (``world``), or where the end
    effector was when its tip touched it (``touch_stamp`` in ``--recording``'s tf, or a typed
    ``touch_pose``); the tip offset is the file's ``tip``."""

    model_config = ConfigDict(extra="forbid")

    world: Vec3 | None = None
    touch_stamp: float | None = None
    touch_pose: ArmPose | None = None

    @model_validator(mode="after")
    def _one_source(self) -> PointSpec:
        if sum(v is not None for v in (self.world, self.touch_stamp, self.touch_pose)) != 1:
            raise ValueError("give exactly one of world, touch_stamp, touch_pose")
        return self


class ViewSpec(BaseModel):
    """Side two for one arm pose: the pose (``stamp``: a depth frame of ``--recording`` and
    the tf at its stamp; or a typed ``ee_pose``) and where each point is in the camera: picked
    by ``pixels`` ``[u, v]`` in the frame (with ``ee_pose``, the frame is the file ``depth``: a
    depth PNG with ``intrinsics`` and ``depth_scale``, or an organised PCD) or given as
    ``camera`` points (m, optical frame)."""

    model_config = ConfigDict(extra="forbid")

    stamp: float | None = None
    ee_pose: ArmPose | None = None
    depth: Path | None = None
    intrinsics: str | None = None
    depth_scale: float | None = Field(None, gt=0)
    pixels: dict[str, Vec2] = Field(default_factory=dict)
    camera: dict[str, Vec3] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> ViewSpec:
        if (self.stamp is None) == (self.ee_pose is None):
            raise ValueError("give the arm pose as stamp (of --recording) or as ee_pose")
        if not self.pixels and not self.camera:
            raise ValueError("give the points seen, as pixels or camera points")
        if set(self.pixels) & set(self.camera):
            raise ValueError("a point is given both as a pixel and as a camera point")
        if self.pixels and self.stamp is None and self.depth is None:
            raise ValueError("pixels need a frame: a stamp of --recording, or a depth file")
        if self.depth is not None and self.stamp is not None:
            raise ValueError("a view of --recording takes its depth image from the recording")
        return self


class PointsFile(BaseModel):
    """What `calibrate solve` reads (see the README's example)."""

    model_config = ConfigDict(extra="forbid")

    world_frame: str = "world"
    ee_frame: str = "ee"
    camera_frame: str = "camera"
    tip: Vec3 = (0.0, 0.0, 0.0)
    pick_radius: int = Field(4, ge=1, le=20)
    points: dict[str, PointSpec] = Field(min_length=3)
    views: list[ViewSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _known_ids(self) -> PointsFile:
        for i, v in enumerate(self.views):
            unknown = sorted((set(v.pixels) | set(v.camera)) - set(self.points))
            if unknown:
                raise ValueError(f"view {i} names unknown points {', '.join(unknown)} "
                                 f"(points: {', '.join(sorted(self.points))})")
        return self


def _load_points_file(path: Path) -> PointsFile:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise _fail(f"{path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise _fail(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise _fail(f"{path}: expected a mapping with points and views")
    try:
        spec = PointsFile.model_validate(data)
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc'])) or 'file'}: {x['msg']}"
                         for x in e.errors())
        raise _fail(f"{path}: {errs}") from None
    for v in spec.views:  # files are relative to the points file
        if v.depth is not None and not v.depth.is_absolute():
            v.depth = path.parent / v.depth
    return spec


# --------------------------------------------------------------------------------------------
# Frames to pick in
# --------------------------------------------------------------------------------------------


def _pick_in_file(path: Path, pixels: F64, names: list[str], radius: int,
                  intrinsics: str | None, depth_scale: float | None) -> F64:
    """Camera points at ``pixels`` of a depth PNG or an organised PCD / PLY file."""
    from octodiff.common.calibration import pick_in_cloud, pick_in_depth
    from octodiff.common.cloud_io import read_cloud, read_depth_png, resolve_intrinsics

    if path.suffix.lower() == ".png":
        if intrinsics is None or depth_scale is None:
            raise _fail(f"{path}: a depth PNG needs intrinsics and a depth scale")
        depth = read_depth_png(path)
        k = resolve_intrinsics(intrinsics, depth.shape[1], depth.shape[0])
        return pick_in_depth(depth, k, pixels, depth_scale=depth_scale, radius=radius,
                             names=names)
    scan = read_cloud(path)
    if scan.organized_shape is None:
        raise _fail(f"{path}: not an organised cloud (no image rows), so pixels mean nothing")
    h, w = scan.organized_shape
    return pick_in_cloud(scan.points.reshape(h, w, 3), pixels, radius=radius, names=names)


# --------------------------------------------------------------------------------------------
# solve
# --------------------------------------------------------------------------------------------


@app.command()
def solve(
    points_file: Annotated[Path, typer.Argument(help="YAML: the touched points and the views "
                                                     "that see them")],
    output: Annotated[Path, typer.Option("-o", "--output", help="calibration file to write "
                                                                "(.yaml), for the ingest "
                                                                "service's calibration_file")],
    recording: Annotated[Path | None, typer.Option(help="recording (.mcap) whose tf and depth "
                                                        "frames the stamps refer to")] = None,
    robot: Annotated[str | None, typer.Option(help="the robot, when the recording holds "
                                                   "several")] = None,
    max_residual: Annotated[float, typer.Option(help="refuse (write nothing) when a point "
                                                     "is farther off than this, m")] = 0.01,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Solve the camera's pose on the end effector (least squares over every point seen in
    every view), print the residuals and write the calibration file."""
    from octodiff.common.calibration import (
        CalibrationError,
        save_calibration,
        solve_hand_eye,
    )
    from octodiff.common.cloud_io import CloudFormatError
    from octodiff.common.frames import FrameTreeError
    from octodiff.sim_feeds.world_clouds import FeedError, RecordingFeed

    if output.suffix.lower() not in (".yaml", ".yml"):
        raise _fail(f"output must end in .yaml, got {output.name!r}")
    if not max_residual > 0:
        raise _fail(f"--max-residual must be positive, got {max_residual}")
    spec = _load_points_file(points_file)
    needs_rec = any(p.touch_stamp is not None for p in spec.points.values()) or any(
        v.stamp is not None for v in spec.views)
    if needs_rec and recording is None:
        raise _fail(f"{points_file} refers to stamps: give the --recording they are from")
    feed = None
    try:
        if recording is not None:
            feed = RecordingFeed(recording, robot=robot, world_frame=spec.world_frame)

        def world_from_ee(stamp: float) -> F64:
            assert feed is not None
            m: F64 = feed.tree.lookup(spec.world_frame, spec.ee_frame, stamp)
            return m

        tip = np.array([*spec.tip, 1.0])
        world: dict[str, F64] = {}
        for pid, p in spec.points.items():
            if p.world is not None:
                world[pid] = np.asarray(p.world, dtype=np.float64)
            else:
                m = (world_from_ee(p.touch_stamp) if p.touch_stamp is not None
                     else p.touch_pose.matrix())  # type: ignore[union-attr]
                world[pid] = (m @ tip)[:3]
        rows_w, rows_c, rows_m, labels = [], [], [], []
        for i, v in enumerate(spec.views):
            names = list(v.pixels)
            px = np.array([v.pixels[n] for n in names], dtype=np.float64).reshape(-1, 2)
            cam = np.zeros((0, 3))
            if v.stamp is not None:
                assert feed is not None
                img = feed.depth_near(v.stamp)
                pose = world_from_ee(img.stamp)
                if names:
                    from octodiff.common.calibration import pick_in_depth

                    cam = pick_in_depth(img.depth, img.intrinsics, px,
                                        depth_scale=img.depth_scale, radius=spec.pick_radius,
                                        names=[f"{n} (view {i})" for n in names])
            else:
                assert v.ee_pose is not None
                pose = v.ee_pose.matrix()
                if names:
                    assert v.depth is not None
                    cam = _pick_in_file(v.depth, px, [f"{n} (view {i})" for n in names],
                                        spec.pick_radius, v.intrinsics, v.depth_scale)
            names += list(v.camera)
            cam = np.concatenate([cam, np.array(list(v.camera.values())).reshape(-1, 3)])
            for n, c in zip(names, cam, strict=True):
                rows_w.append(world[n])
                rows_c.append(c)
                rows_m.append(pose)
                labels.append((n, i))
        result = solve_hand_eye(np.array(rows_w), np.array(rows_c), np.array(rows_m))
    except (CalibrationError, FeedError, FrameTreeError, CloudFormatError) as e:
        raise _fail(str(e)) from None
    finally:
        if feed is not None:
            feed.close()
    worst = int(np.argmax(result.residuals))
    per = [{"point": n, "view": i, "residual_mm": round(float(r) * 1000, 3)}
           for (n, i), r in zip(labels, result.residuals, strict=True)]
    if not quiet:
        t = Table(title=f"residuals ({result.observations} observations)")
        for col in ("point", "view", "mm"):
            t.add_column(col, justify="right" if col != "point" else "left")
        for row in per:
            t.add_row(str(row["point"]), str(row["view"]), f"{row['residual_mm']:.2f}")
        err.print(t)
    if result.max > max_residual:
        n, i = labels[worst]
        raise _fail(f"point {n} in view {i} is {result.max * 1000:.1f} mm off the solved "
                    f"transform (limit {max_residual * 1000:.1f} mm): a point picked in the "
                    f"wrong place or given the wrong id; {output} not written")
    try:
        saved = save_calibration(output, result, spec.ee_frame, spec.camera_frame)
    except OSError as e:
        raise _fail(f"{output}: {e.strerror or e}") from None
    unused = sorted(set(spec.points) - {n for n, _ in labels})
    typer.echo(json.dumps({"output": str(output), "parent": spec.ee_frame,
                           "child": spec.camera_frame, "translation": list(saved.translation),
                           "rpy_deg": list(saved.rpy_deg or ()),
                           "rotation": list(saved.rotation or ()),
                           "residual_rms_mm": saved.residual_rms_mm,
                           "residual_max_mm": saved.residual_max_mm,
                           "observations": result.observations, "unused_points": unused,
                           "per_observation": per}))


# --------------------------------------------------------------------------------------------
# pick
# --------------------------------------------------------------------------------------------


def _parse_pixel(text: str) -> Vec2:
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise _fail(f"--pixel must be U,V (column,row), got {text!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise _fail(f"--pixel must be finite, got {text!r}")
    return u, v


@app.command()
def pick(
    source: Annotated[Path, typer.Argument(help="a depth PNG, an organised PCD/PLY, or a "
                                                "recording (.mcap, with --stamp)")],
    pixel: Annotated[list[str], typer.Option("--pixel", help="U,V: column,row (repeatable; "
                                                             "fractions allowed)")],
    stamp: Annotated[float | None, typer.Option(help="the recording's depth frame nearest "
                                                     "this stamp")] = None,
    robot: Annotated[str | None, typer.Option(help="the robot, when the recording holds "
                                                   "several")] = None,
    intrinsics: Annotated[str | None, typer.Option(help="for a depth PNG: preset (fr1, ...), "
                                                        "PCL XML or 3x3 matrix file")] = None,
    depth_scale: Annotated[float | None, typer.Option(help="for a depth PNG: units per "
                                                           "metre")] = None,
    radius: Annotated[int, typer.Option(help="half-size of the window fitted around each "
                                             "pick, px")] = 4,
    rrd: Annotated[Path | None, typer.Option(help="also save the frame and the picks for the "
                                                  "Rerun viewer (hover to read pixels)")]
    = None,
) -> None:
    """Camera-frame points (m) at pixel picks of a frame: the ray through each pixel meets the
    plane fitted to its neighbourhood. Prints one JSON line."""
    from octodiff.common.calibration import CalibrationError, pick_in_depth
    from octodiff.common.cloud_io import CloudFormatError
    from octodiff.sim_feeds.world_clouds import FeedError, RecordingFeed

    px = np.array([_parse_pixel(p) for p in pixel], dtype=np.float64)
    names = [f"{i} ({u:g},{v:g})" for i, (u, v) in enumerate(px)]
    if not 1 <= radius <= 20:
        raise _fail(f"--radius must be 1..20, got {radius}")
    if not source.exists():
        raise _fail(f"{source}: no such file")
    depth_img: tuple[npt.NDArray[np.uint16], Any, float] | None = None
    try:
        if source.suffix.lower() == ".mcap":
            if stamp is None:
                raise _fail("a recording needs --stamp: which frame to pick in")
            with RecordingFeed(source, robot=robot) as feed:
                img = feed.depth_near(stamp)
            depth_img = (img.depth, img.intrinsics, img.depth_scale)
            pts = pick_in_depth(img.depth, img.intrinsics, px, depth_scale=img.depth_scale,
                                radius=radius, names=names)
        else:
            pts = _pick_in_file(source, px, names, radius, intrinsics, depth_scale)
            if source.suffix.lower() == ".png" and intrinsics and depth_scale:
                from octodiff.common.cloud_io import read_depth_png, resolve_intrinsics

                d = read_depth_png(source)
                depth_img = (d, resolve_intrinsics(intrinsics, d.shape[1], d.shape[0]),
                             depth_scale)
    except (CalibrationError, CloudFormatError, FeedError, ValueError) as e:
        raise _fail(str(e)) from None
    if rrd is not None:
        cloud = None
        if depth_img is None and source.suffix.lower() in (".pcd", ".ply"):
            from octodiff.common.cloud_io import read_cloud

            cloud = read_cloud(source).valid_points()
        _save_picks(rrd, source, px, pts, depth_img, cloud)
    typer.echo(json.dumps({"source": str(source),
                           "pixels": [[float(u), float(v)] for u, v in px],
                           "points": [[round(float(c), 5) for c in p] for p in pts]}))


def _save_picks(path: Path, source: Path, px: F64, pts: F64,
                depth: tuple[npt.NDArray[np.uint16], Any, float] | None,
                cloud: npt.NDArray[np.float32] | None) -> None:
    """The frame (a pinhole camera with its depth image, or the cloud) and the picks, for
    the Rerun viewer: hovering the image shows the pixel under the pointer."""
    import rerun as rr

    rec = rr.RecordingStream("octodiff-calibrate")
    rec.save(str(path))
    rec.log("camera", rr.ViewCoordinates.RDF, static=True)
    if depth is not None:
        d, k, scale = depth
        rec.log("camera/image", rr.Pinhole(image_from_camera=k.matrix(),
                                           resolution=[k.width, k.height]))
        rec.log("camera/image/depth", rr.DepthImage(d, meter=scale))
        rec.log("camera/image/picks", rr.Points2D(px, radii=4.0, colors=[255, 60, 0]))
    if cloud is not None:
        rec.log("camera/cloud", rr.Points3D(cloud, radii=0.001))
    rec.log("camera/picked", rr.Points3D(pts, radii=0.005, colors=[255, 60, 0],
                                         labels=[str(source.name)] * len(pts)))
    rec.flush()


# --------------------------------------------------------------------------------------------
# check
# --------------------------------------------------------------------------------------------


def _smear(feed: Any, chosen: list[int], pixel_stride: int, max_range: float, voxel: float,
           label: str, quiet: bool) -> dict[str, Any]:
    from octodiff.common.calibration import surface_smear

    pts, views = [], []
    skipped: list[str] = []
    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=err, disable=quiet) as bar:
        task = bar.add_task("frames", total=len(chosen))
        for wc in feed.frames(chosen, pixel_stride=pixel_stride, max_range=max_range,
                              skipped=skipped):
            pts.append(wc.points)
            views.append(np.full(wc.points.shape[0], wc.index))
            bar.advance(task)
    if len(pts) < 2:
        why = f" ({skipped[0]})" if skipped else ""
        raise _fail(f"{label}: {len(pts)} frames could be placed, need 2{why}")
    s = surface_smear(np.concatenate(pts), np.concatenate(views), voxel=voxel)
    return {"frames": len(pts), "skipped": len(skipped), "smear_mm": round(s.rms * 1000, 3),
            "p90_mm": round(s.p90 * 1000, 3), "noise_mm": round(s.noise * 1000, 3),
            "voxels": s.voxels}


@app.command()
def check(
    feed_path: Annotated[list[Path], typer.Argument(metavar="FEED",
                                                    help="an arm sweep recording (.mcap), or "
                                                         "data sets on disk")],
    calibration: Annotated[Path | None, typer.Option(help="calibration file to place the "
                                                          "camera with (default: as "
                                                          "recorded)")] = None,
    robot: Annotated[str | None, typer.Option(help="the robot, when the recording holds "
                                                   "several")] = None,
    frames: Annotated[int, typer.Option(help="frames used, spread over the sweep")] = 40,
    pixel_stride: Annotated[int, typer.Option(help="every n-th pixel in each direction")] = 2,
    voxel: Annotated[float, typer.Option(help="voxel edge of the measurement, m")] = 0.05,
    max_range: Annotated[float, typer.Option(help="ignore points farther than this, m "
                                                  "(far depth is noisy)")] = 3.0,
    max_smear: Annotated[float, typer.Option(help="above this RMS (m) the sweep has a ghost: "
                                                  f"exit {GHOST_EXIT}")] = 0.0015,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """The seed's "no ghost" test as a number: fuse frames of an arm sweep placed with the
    calibration and measure how far the views of each flat surface lie apart (RMS, along the
    normal). With --calibration, the recording's own camera edge is measured too, for
    comparison. Exit 0: no ghost; 1: a ghost; 2: bad input."""
    from octodiff.common.calibration import CalibrationError, load_calibration
    from octodiff.sim_feeds.world_clouds import FeedError, open_feed, select_frames

    if frames < 2:
        raise _fail(f"--frames must be >= 2, got {frames}")
    if pixel_stride < 1:
        raise _fail(f"--pixel-stride must be >= 1, got {pixel_stride}")
    for name, fval in (("--voxel", voxel), ("--max-range", max_range),
                       ("--max-smear", max_smear)):
        if not (fval > 0 and math.isfinite(fval)):
            raise _fail(f"{name} must be a positive number, got {fval}")
    out: dict[str, Any] = {"feed": [str(p) for p in feed_path]}
    try:
        cal = load_calibration(calibration) if calibration is not None else None
        with open_feed(feed_path, robot=robot, calibration=cal) as feed:
            chosen = select_frames(feed.count, 1, frames)
            label = "calibration" if cal is not None else "as_recorded"
            out[label] = _smear(feed, chosen, pixel_stride, max_range, voxel, label, quiet)
        if cal is not None:  # the camera edge the recording carries, for comparison
            with open_feed(feed_path, robot=robot) as feed:
                tree = getattr(feed, "tree", None)
                if tree is not None and tree.has_frame(cal.child):
                    out["as_recorded"] = _smear(feed, chosen, pixel_stride, max_range, voxel,
                                                "as_recorded", quiet)
    except (CalibrationError, FeedError) as e:
        raise _fail(str(e)) from None
    main = out["calibration" if calibration is not None else "as_recorded"]
    ghost = main["smear_mm"] > max_smear * 1000
    out["verdict"] = "ghost" if ghost else "no ghost"
    out["max_smear_mm"] = round(max_smear * 1000, 3)
    if not quiet:
        err.print(f"smear {main['smear_mm']:.2f} mm RMS (sensor noise {main['noise_mm']:.2f} "
                  f"mm, {main['voxels']} voxels): [bold]{out['verdict']}[/]")
    typer.echo(json.dumps(out))
    if ghost:
        raise typer.Exit(GHOST_EXIT)


# --------------------------------------------------------------------------------------------
# mount
# --------------------------------------------------------------------------------------------


def _camera_edge(tree: Any, frame: str, stamps: list[float], cal: Any
                 ) -> tuple[str, str, F64, F64] | None:
    """The fixed edge a mount correction is written to: ``(parent, child,
    parent_from_child, child_from_sensor)``. The calibration file's edge when one was given
    (its child at or above the sensor's frame), else the nearest edge at or above the
    sensor's frame that does not change over the drive (static, or broadcast with the same
    value at every frame: a camera on a moving joint has none, None)."""
    f: str | None = frame
    while f is not None:
        parent = tree.parent_of(f)
        if parent is None:
            return None
        at = [tree.lookup(parent, f, t) for t in (stamps[0], stamps[len(stamps) // 2],
                                                  stamps[-1])]
        fixed = all(np.allclose(a, at[0], atol=1e-9) for a in at[1:])
        if (cal is not None and (parent, f) == (cal.parent, cal.child)) or (
                cal is None and fixed):
            return (parent, f, at[0], tree.lookup(f, frame, stamps[0]))
        f = parent
    return None


@app.command()
def mount(
    feed_path: Annotated[list[Path], typer.Argument(metavar="FEED",
                                                    help="a recording (.mcap) of the robot "
                                                         "driving through the site")],
    model: Annotated[Path, typer.Option(help="the site's model map (.bt / .ot)")],
    output: Annotated[Path | None, typer.Option(
        "-o", "--output", help="write the corrected camera edge as a calibration file "
        "(.yaml, for --calibration and the ingest service's calibration_file)")] = None,
    calibration: Annotated[Path | None, typer.Option(help="the camera edge to start from "
                                                          "(default: as recorded)")] = None,
    robot: Annotated[str | None, typer.Option(help="the robot, when the recording holds "
                                                   "several")] = None,
    frames: Annotated[int, typer.Option(help="frames used, spread over the drive")] = 75,
    pixel_stride: Annotated[int, typer.Option(help="every n-th pixel in each direction")] = 8,
    max_range: Annotated[float, typer.Option(help="ignore points farther than this, m")] = 3.5,
    translation: Annotated[bool, typer.Option(help="also fit the mount's translation (see "
                                                   "docs: a cell centre's bias)")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """The camera's mount calibrated against the site's model map: the rotation (and, with
    --translation, the offset) that puts the drive's frames, each at its recorded pose, best
    onto the model's surfaces. Prints the correction as JSON; with -o, writes the corrected
    camera edge (the calibration file's edge with --calibration, else the nearest edge above
    the camera that stays fixed over the drive). Use a drive that turns: a straight one
    leaves angles weakly fixed, and nothing checks that yet. Exit 0: a correction; 1:
    refused (too few matches, or implausibly large); 2: bad input."""
    from octodiff.common.calibration import CalibrationError, load_calibration, save_transform
    from octodiff.common.frames import (
        Transform,
        invert_transform,
        matrix_to_rpy,
        transform_points,
    )
    from octodiff.common.mount_calibration import (
        ModelSurface,
        MountFitParams,
        View,
        fit_mount,
    )
    from octodiff.common.occupancy_map import OccupancyMap
    from octodiff.sim_feeds.world_clouds import FeedError, open_feed, select_frames

    if frames < 1:
        raise _fail(f"--frames must be >= 1, got {frames}")
    if not 1 <= pixel_stride <= 64:
        raise _fail(f"--pixel-stride must be 1-64, got {pixel_stride}")
    if not (max_range > 0 and math.isfinite(max_range)):
        raise _fail(f"--max-range must be a positive number, got {max_range}")
    params = MountFitParams(fit_translation=translation)
    try:
        m = OccupancyMap.load(model)
    except (OSError, ValueError) as e:  # OctomapFormatError is a ValueError
        raise _fail(f"{model}: cannot read the model map: {e}") from None
    views: list[View] = []
    skipped: list[str] = []
    stamps: list[float] = []
    sensor_frame = ""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)  # what the drive saw, world
    # the edge to correct: (parent, child, parent_from_child, child_from_sensor)
    edge: tuple[str, str, F64, F64] | None = None
    try:
        cal = load_calibration(calibration) if calibration is not None else None
        with open_feed(feed_path, robot=robot, calibration=cal) as feed:
            tree = getattr(feed, "tree", None)
            if output is not None and tree is None:
                raise _fail("-o needs a recording with a frame tree: data sets on disk carry "
                            "their own poses, there is no camera edge to correct")
            for wc in feed.frames(select_frames(feed.count, 1, frames),
                                  pixel_stride=pixel_stride, max_range=max_range,
                                  skipped=skipped):
                world = wc.points.astype(np.float64)
                if len(world):
                    lo, hi = np.minimum(lo, world.min(axis=0)), np.maximum(hi, world.max(axis=0))
                cam = transform_points(invert_transform(wc.pose), world)
                views.append(View(np.ascontiguousarray(cam), wc.pose))
                stamps.append(wc.stamp)
                sensor_frame = sensor_frame or wc.frame_id
            if tree is not None and sensor_frame and stamps:
                edge = _camera_edge(tree, sensor_frame, stamps, cal)
    except (CalibrationError, FeedError) as e:
        raise _fail(str(e)) from None
    if not views or not np.all(np.isfinite(lo)):
        why = f" ({'; '.join(skipped[:3])})" if skipped else ""
        raise _fail(f"{', '.join(map(str, feed_path))}: no frame could be placed{why}")
    pad = 0.3  # the model around what the drive saw
    try:
        surface = ModelSurface.of(m, lo - pad, hi + pad, params)
    except ValueError as e:
        raise _fail(f"{model}: {e}") from None
    fit = fit_mount(surface, views, params)
    out: dict[str, Any] = {
        "feed": [str(p) for p in feed_path], "model": str(model), "frames": len(views),
        "applied": fit.applied, "reason": fit.reason, "partners": fit.partners,
        "rms_before_mm": round(fit.rms_before * 1000, 2),
        "rms_after_mm": round(fit.rms_after * 1000, 2),
        "correction": {"translation_mm": [round(float(v) * 1000, 2)
                                          for v in fit.correction[:3, 3]],
                       "rpy_deg": [round(float(v), 4) + 0.0 for v in
                                   np.degrees(matrix_to_rpy(fit.correction[:3, :3]))]},
    }
    if not quiet:
        err.print(fit.describe())
    if fit.applied and output is not None:
        if edge is None:
            raise _fail("no edge at or above the camera's frame stays fixed over the "
                        "recording (a camera on a moving joint): nothing to write")
        parent, child, upper, below = edge
        # the correction acts in the sensor's frame: carried up to the edge's child
        t = Transform.from_matrix(parent, child, 0.0,
                                  upper @ below @ fit.correction @ invert_transform(below))
        save_transform(output, t, "camera mount calibrated against a model map (octodiff "
                       "calibrate mount)", residual_rms_mm=round(fit.rms_after * 1000, 3),
                       observations=fit.partners)
        out["output"] = str(output)
    typer.echo(json.dumps(out))
    if not fit.applied:
        raise typer.Exit(1)
