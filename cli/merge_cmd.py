"""`octodiff merge FEED -o scene.ply`: many frames of a feed fused into one cloud in the world
frame, thinned to one point per voxel (the mean of the points that fell in it, and their mean
colour), for placing regions or looking at a whole scene at once."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

err = Console(stderr=True)

F64 = npt.NDArray[np.float64]

#: voxel keys pack into one int64, 21 bits per axis
_KEY_BITS = 21
_KEY_HALF = 1 << (_KEY_BITS - 1)
#: merge the buffered frames into the grid once they hold this many points
_FLUSH_POINTS = 4_000_000


def _fail(msg: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {msg}")
    return typer.Exit(2)


class VoxelMerge:
    """Points accumulated into a voxel grid of edge ``voxel``: per voxel the point count, the
    sum of the points and the sum of the colours of those that have one. Frames are buffered
    and merged in batches (one sort per batch, not per frame)."""

    def __init__(self, voxel: float) -> None:
        if not (voxel > 0 and np.isfinite(voxel)):
            raise ValueError(f"voxel must be a positive number of metres, got {voxel}")
        self.voxel = float(voxel)
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 3))
        self.counts = np.zeros(0, dtype=np.int64)
        self.color_sums = np.zeros((0, 3))
        self.color_counts = np.zeros(0, dtype=np.int64)
        self.points_in = 0
        self._buf: list[tuple[npt.NDArray[np.int64], F64, F64 | None]] = []
        self._buffered = 0

    def _key(self, p: F64) -> npt.NDArray[np.int64]:
        k = np.floor(p / self.voxel).astype(np.int64) + _KEY_HALF
        if (k < 0).any() or (k >= 1 << _KEY_BITS).any():
            lim = _KEY_HALF * self.voxel
            raise ValueError(f"a point lies more than {lim:g} m from the origin: too far for "
                             f"{self.voxel:g} m voxels")
        out: npt.NDArray[np.int64] = (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]
        return out

    def add(self, points: npt.ArrayLike, colors: npt.ArrayLike | None = None) -> None:
        """Add finite world points (N, 3) and optionally their RGB colours (N, 3)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(p).all():
            raise ValueError("points must be finite")
        c = None if colors is None else np.asarray(colors, dtype=np.float64).reshape(-1, 3)
        if c is not None and c.shape != p.shape:
            raise ValueError(f"{p.shape[0]} points but {c.shape[0]} colours")
        self._buf.append((self._key(p), p, c))
        self._buffered += p.shape[0]
        self.points_in += p.shape[0]
        if self._buffered >= _FLUSH_POINTS:
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        keys = np.concatenate([self.keys] + [b[0] for b in self._buf])
        sums = np.concatenate([self.sums] + [b[1] for b in self._buf])
        counts = np.concatenate([self.counts] + [np.ones(b[0].shape[0], np.int64)
                                                 for b in self._buf])
        csums = np.concatenate([self.color_sums] + [b[2] if b[2] is not None
                                                    else np.zeros_like(b[1]) for b in self._buf])
        ccounts = np.concatenate([self.color_counts] + [
            np.full(b[0].shape[0], int(b[2] is not None), np.int64) for b in self._buf])
        self.keys, inv = np.unique(keys, return_inverse=True)
        inv = inv.ravel()
        m = self.keys.shape[0]
        self.sums = np.stack([np.bincount(inv, sums[:, a], m) for a in range(3)], axis=1)
        self.counts = np.bincount(inv, counts, m).astype(np.int64)
        self.color_sums = np.stack([np.bincount(inv, csums[:, a], m) for a in range(3)], axis=1)
        self.color_counts = np.bincount(inv, ccounts, m).astype(np.int64)
        self._buf.clear()
        self._buffered = 0

    def result(self) -> tuple[F64, npt.NDArray[np.uint8] | None]:
        """One point per occupied voxel (the mean of its points), and the mean colours when
        every voxel has some."""
        self._flush()
        pts = self.sums / np.maximum(self.counts, 1)[:, None]
        if self.keys.shape[0] == 0 or (self.color_counts == 0).any():
            return pts, None
        rgb = np.rint(self.color_sums / self.color_counts[:, None])
        return pts, np.clip(rgb, 0, 255).astype(np.uint8)


def write_cloud(path: Path, points: F64, colors: npt.NDArray[np.uint8] | None) -> None:
    """A binary PLY or PCD (by suffix), written next to ``path`` first and then moved over it,
    so a failure never leaves a half-written file."""
    import open3d as o3d  # heavy import, only when writing

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(points)
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False):  # type: ignore[arg-type]
        tmp.unlink(missing_ok=True)
        raise OSError(f"{path}: open3d could not write the cloud")
    tmp.replace(path)


def merge(
    feed: Annotated[list[Path], typer.Argument(help="a recording (.mcap), or data sets: TUM / "
                                                    "3DMatch folders, PCD/PLY files or "
                                                    "folders")],
    output: Annotated[Path, typer.Option("-o", "--output", help="cloud to write (.ply or "
                                                                ".pcd)")],
    voxel: Annotated[float, typer.Option(help="voxel edge, m: one point per voxel")] = 0.01,
    stride: Annotated[int, typer.Option(help="use every n-th frame")] = 1,
    max_frames: Annotated[int | None, typer.Option(help="at most this many frames, spread "
                                                        "over the feed")] = None,
    pixel_stride: Annotated[int, typer.Option(help="every n-th pixel of each image, in each "
                                                   "direction")] = 1,
    max_range: Annotated[float | None, typer.Option(help="drop points farther from the "
                                                         "sensor, m")] = None,
    calibration: Annotated[Path | None, typer.Option(help="a calibration file (`octodiff "
                                                          "calibrate solve`) to place the "
                                                          "camera with instead of the "
                                                          "recorded one")] = None,
    robot: Annotated[str | None, typer.Option(help="the robot, when the recording holds "
                                                   "several")] = None,
    intrinsics: Annotated[str | None, typer.Option(help="for depth PNGs: preset (fr1, ...), "
                                                        "PCL XML or 3x3 matrix file")] = None,
    depth_scale: Annotated[float | None, typer.Option(help="depth units per metre")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Fuse the frames of a feed into one cloud in the world frame, one point per voxel;
    prints a JSON summary."""
    from octodiff.common.calibration import CalibrationError, load_calibration
    from octodiff.common.frames import Transform
    from octodiff.sim_feeds.world_clouds import FeedError, open_feed, select_frames

    if output.suffix.lower() not in (".ply", ".pcd"):
        raise _fail(f"output must end in .ply or .pcd, got {output.name!r}")
    if not output.parent.is_dir():
        raise _fail(f"{output.parent}: no such folder for the output")
    if pixel_stride < 1:
        raise _fail(f"--pixel-stride must be >= 1, got {pixel_stride}")
    if max_range is not None and not max_range > 0:
        raise _fail(f"--max-range must be positive, got {max_range}")
    try:
        grid = VoxelMerge(voxel)
    except ValueError as e:
        raise _fail(f"--voxel: {e}") from None
    cal: Transform | None = None
    try:
        if calibration is not None:
            cal = load_calibration(calibration)
        src = open_feed(feed, robot=robot, calibration=cal, intrinsics=intrinsics,
                        depth_scale=depth_scale)
    except (CalibrationError, FeedError) as e:
        raise _fail(str(e)) from None
    t0 = time.perf_counter()
    skipped: list[str] = []
    frames = 0
    with src:
        try:
            chosen = select_frames(src.count, stride, max_frames)
        except FeedError as e:
            raise _fail(str(e)) from None
        with Progress(TextColumn("merging"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, disable=quiet) as bar:
            task = bar.add_task("frames", total=len(chosen))
            try:
                for wc in src.frames(chosen, pixel_stride=pixel_stride, max_range=max_range,
                                     skipped=skipped):
                    grid.add(wc.points, wc.colors)
                    frames += 1
                    bar.update(task, completed=frames + len(skipped))
            except (FeedError, ValueError) as e:
                raise _fail(str(e)) from None
    if frames == 0:
        why = f" ({skipped[0]})" if skipped else ""
        raise _fail(f"no frame could be placed in the world{why}; nothing written")
    pts, rgb = grid.result()
    if pts.shape[0] == 0:
        raise _fail("the placed frames hold no points (all out of range?); nothing written")
    try:
        write_cloud(output, pts, rgb)
    except OSError as e:
        raise _fail(str(e)) from None
    out = {"output": str(output), "frames": frames, "skipped": len(skipped),
           "points_in": grid.points_in, "points": int(pts.shape[0]), "voxel": grid.voxel,
           "colors": rgb is not None,
           "bounds_min": [round(float(v), 4) for v in pts.min(axis=0)],
           "bounds_max": [round(float(v), 4) for v in pts.max(axis=0)],
           "seconds": round(time.perf_counter() - t0, 3)}
    if skipped and not quiet:
        err.print(f"[yellow]skipped {len(skipped)} frames without a pose[/], first: {skipped[0]}")
    typer.echo(json.dumps(out))
