"""`octodiff demo`: the whole pipeline on one machine, no router, in one process.

1. Two rack scenes from ``sim_feeds`` (:func:`rack_scenarios`): the base ``scenario-0`` and
   ``scenario-1`` with one box taken away and one added.
2. The *model* map: a simulated arm sweep of the base scene, integrated directly into an
   :class:`OccupancyMap` and saved as ``model.bt``; the World Model starts with the base
   scene graph (``worldmodel.json``, made from the base scene).
3. One Zenoh peer session on loopback (multicast scouting off, listening on a free
   ``127.0.0.1`` port so outside tools can connect), shared by the services, each with its
   own instance in its own thread: ``ingest``, ``mapper``, ``comparator``, ``clusterer``,
   ``worldmodel`` and ``viz`` (saving ``demo.rrd``).
4. The *target* sweep of the changed scene is published as ``camera/depth`` + ``tf`` and
   flows ingest -> mapper -> comparator -> clusterer -> worldmodel; changes are shown on the
   terminal (stderr) as they arrive. The arm then swings back over the end of its sweep
   (the planner confirms a change only when it is seen in more than one comparison cycle).
5. When the clusters of the map holding every frame have arrived, the services stop and ONE
   JSON line goes to stdout: ``{"changes": [...], "worldmodel_revision": n, "rrd": path,
   ...}``.

Defaults sized for a 2-core laptop: 40 QVGA frames per sweep, 4 cm cells (~15 s).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import deque
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["demo", "run_demo"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: frames of the sweep's end replayed backwards after it (the arm looking again), paced
#: over DWELL_WALL_S of wall time: several comparison cycles, as confirmation needs
DWELL_FRAMES = 12
DWELL_WALL_S = 3.0
#: during the dwell, every this many frames wait (up to DWELL_CYCLE_WAIT_S) for a
#: comparison that includes them: on a slow first run (nothing compiled or cached yet) the
#: comparator would otherwise see the whole dwell in one or two cycles, too few to confirm
#: the box seen last
DWELL_CYCLE_FRAMES = 3
DWELL_CYCLE_WAIT_S = 10.0


#: one sweep sees each box in only a few comparison cycles (the planner's default asks for
#: three growing observations; here two, over at least a second of sensor time)
WM_PARAMS = {"min_observations": 2, "min_seconds": 1.0}


def run_demo(out: Path, *, frames: int = 40, resolution: float = 0.04, seed: int = 0,
             timeout: float = 45.0, console: Any = None, rrd: Path | None = None
             ) -> dict[str, Any]:
    """Run the demo; returns the result dict (what ``octodiff demo`` prints)."""
    import zenoh

    from octodiff.common.camera import Intrinsics
    from octodiff.common.change_messages import ChangeReports
    from octodiff.common.codec import ZENOH_ENCODING, decode, encode
    from octodiff.common.keys import RobotKeys
    from octodiff.common.messages import DepthImage, TFMessage
    from octodiff.common.occupancy_map import OccupancyMap
    from octodiff.services.base import Service, ServiceThread
    from octodiff.services.clusterer import ClustererService
    from octodiff.services.comparator import ComparatorService, ComparatorSettings
    from octodiff.services.ingest import IngestService, IngestSettings
    from octodiff.services.mapper import MapperService, MapperSettings
    from octodiff.services.session import close, undeclare, zenoh_config
    from octodiff.services.viz import VizService, VizSettings
    from octodiff.services.worldmodel import (
        WorldModelReplica,
        WorldModelService,
        WorldModelSettings,
    )
    from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
    from octodiff.sim_feeds.scenarios import object_box, rack_scenarios, rack_search_region
    from octodiff.sim_feeds.scene import ObjectKind
    from octodiff.sim_feeds.trajectory import ArmSweep
    from octodiff.sim_feeds.world_model import world_model_of

    def say(text: str) -> None:
        if console is not None:
            console.print(text)

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    fleet, robot = "demo", "r1"
    rk = RobotKeys(fleet, robot)
    k = Intrinsics.kinect_qvga()

    # ---- scenes, truth, model map, initial World Model ------------------------------------
    scenes, notes = rack_scenarios(seed, 2, ((1, 1, 0),), views=4)
    base, target = scenes["scenario-0"], scenes["scenario-1"]
    base_boxes = {o.id for o in base.of_kind(ObjectKind.BOX)}
    target_boxes = {o.id for o in target.of_kind(ObjectKind.BOX)}
    truth = {
        "missing": {i: list(object_box(base, i)) for i in sorted(base_boxes - target_boxes)},
        "exceeding": {i: list(object_box(target, i)) for i in sorted(target_boxes - base_boxes)},
    }
    say(f"[bold]scenes[/]: {'; '.join(notes['scenario-1'])}")
    region = rack_search_region(base)

    def sweep(scene: Any, noise_seed: int) -> Any:
        traj = ArmSweep.for_rack(scene)
        return traj, render_sequence(scene, traj, k, NoiseConfig(seed=noise_seed),
                                     fps=frames / traj.duration,
                                     pose_error=PoseErrorConfig.none())

    t0 = time.perf_counter()
    model = OccupancyMap(resolution)
    _, seq = sweep(base, 1 + seed)
    for f in seq:
        model.insert_depth_image(f.depth, f.intrinsics, f.believed_pose, max_range=4.0,
                                 fast=True)
    model_path = out / "model.bt"
    model.save(model_path)
    say(f"[bold]model map[/]: {frames} frames of the base scene -> {model_path} "
        f"({len(model.leaves())} leaves, {time.perf_counter() - t0:.1f} s)")
    wm_path = out / "worldmodel.json"  # the planner's initial World Model: the base scene
    world_model_of(base).save(wm_path)
    store_path = out / "worldmodel.sqlite"
    for suffix in ("", "-wal", "-shm"):  # a fresh model each run
        Path(f"{store_path}{suffix}").unlink(missing_ok=True)
    rrd = rrd if rrd is not None else out / "demo.rrd"
    if rrd.exists():
        rrd.unlink()

    # ---- one Zenoh peer session on loopback; the services ---------------------------------
    ep = f"tcp/127.0.0.1:{_free_port()}"
    session = zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep]))
    common: dict[str, Any] = dict(fleet=fleet, robot=robot, zenoh_mode="peer",
                                  multicast_scouting=False)
    cparams = {"search_region": list(region)}
    services: list[Service[Any, Any]] = [
        WorldModelService(WorldModelSettings(**{**common, "robot": None},
                                             worldmodel_file=str(wm_path),
                                             store=str(store_path),
                                             params=WM_PARAMS), session=session),
        VizService(VizSettings(**common, save=str(rrd)), session=session),
        ClustererService(ClustererService.Settings(**common, params=cparams), session=session),
        MapperService(MapperSettings(**common, resolution=resolution, delta_period=0.25,
                                     queue_size=4 * frames + 16), session=session),
        ComparatorService(ComparatorSettings(**common, model_file=str(model_path), period=0.5,
                                             params=cparams), session=session),
        IngestService(IngestSettings(**common, queue_size=4 * frames + 16), session=session),
    ]
    threads = [ServiceThread(s) for s in services]
    final: dict[str, Any] = {}
    done = threading.Event()
    lock = threading.Lock()
    compared = threading.Condition(lock)  # notified with each comparison (final["scans"])
    shown: set[tuple[str, tuple[float, ...]]] = set()

    def on_changes(sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), ChangeReports)
        except Exception:
            return
        with compared:
            final["msg"] = msg
            final["scans"] = max(final.get("scans", 0), msg.scans)
            compared.notify_all()
        for c in msg.changes:
            tag = (c.kind.value, tuple(round(v, 1) for v in c.center))
            if tag not in shown:
                shown.add(tag)
                colour = "red" if c.kind.value == "exceeding" else "cyan"
                say(f"  [{colour}]{c.kind.value:9s}[/] at ({c.center[0]:+.2f}, "
                    f"{c.center[1]:+.2f}, {c.center[2]:+.2f}) m, {c.volume * 1e3:.1f} L, "
                    f"conf {c.confidence:.2f}  [dim](after {msg.scans} frames)[/]")
        if msg.scans >= frames + DWELL_FRAMES:
            done.set()

    replica = None
    sub = None
    try:
        for t in threads:
            t.start()
        sub = session.declare_subscriber(rk.changes, on_changes)
        replica = WorldModelReplica(session, fleet).start()
        say(f"[bold]services[/] up on {ep}: " + ", ".join(s.instance_name for s in services))

        # ---- the target sweep through the pipeline ----------------------------------------
        traj, seq = sweep(target, 101 + seed)
        enc = zenoh.Encoding(ZENOH_ENCODING)
        session.put(rk.tf, encode(TFMessage(transforms=tuple(traj.static_transforms()),
                                            static=True)), encoding=enc)
        static = {(t.parent, t.child) for t in traj.static_transforms()}
        n, first_stamp, last = 0, None, None
        tail: deque[Any] = deque(maxlen=DWELL_FRAMES)
        for f in seq:
            first_stamp = f.stamp if first_stamp is None else first_stamp
            last = f
            tail.append(f)
            moving = tuple(t for t in f.transforms if (t.parent, t.child) not in static)
            session.put(rk.tf, encode(TFMessage(transforms=moving)), encoding=enc)
            session.put(rk.depth, encode(DepthImage(stamp=f.stamp, frame_id="camera",
                                                    depth=f.depth, intrinsics=f.intrinsics)),
                        encoding=enc)
            n += 1
        assert last is not None and first_stamp is not None
        # the arm then swings back over the end of its sweep, as a robot looks again before
        # it leaves: the World Model confirms only changes seen more than once
        dt = (last.stamp - first_stamp) / max(n - 1, 1)
        for i, f in enumerate(reversed(tail), start=1):
            stamp = last.stamp + i * dt
            moving = tuple(t.model_copy(update={"stamp": stamp}) for t in f.transforms
                           if (t.parent, t.child) not in static)
            session.put(rk.tf, encode(TFMessage(transforms=moving)), encoding=enc)
            session.put(rk.depth, encode(DepthImage(stamp=stamp, frame_id="camera",
                                                    depth=f.depth, intrinsics=f.intrinsics)),
                        encoding=enc)
            n += 1
            time.sleep(DWELL_WALL_S / DWELL_FRAMES)
            if i % DWELL_CYCLE_FRAMES == 0:
                with compared:
                    compared.wait_for(lambda sent=n: final.get("scans", 0) >= sent,
                                      DWELL_CYCLE_WAIT_S)
        say(f"[bold]replayed[/] {n} target frames; waiting for the last comparison")
        if not done.wait(timeout):
            raise TimeoutError(f"no changes covering all {frames + DWELL_FRAMES} frames "
                               f"within {timeout} s")
        with lock:
            msg = final["msg"]
        # the World Model gets that same message: wait until its revision settles
        last, stable_since = -1, time.monotonic()
        while time.monotonic() - stable_since < 0.5 and time.monotonic() - t_start < 120:
            rev = replica.revision
            if rev != last:
                last, stable_since = rev, time.monotonic()
            time.sleep(0.05)
    finally:
        if sub is not None:
            undeclare(sub)
        if replica is not None:
            replica.close()
        for t in reversed(threads):
            t.stop()
        close(session)
    wm = replica.model
    events = [u.event.describe() for u in wm.recent() if u.event is not None]
    say(f"[bold]World Model[/] revision {wm.revision}: " + ("; ".join(events) or "no update"))
    return {
        "changes": [c.contract() for c in msg.changes],
        "worldmodel_revision": wm.revision,
        "worldmodel_updates": events,
        "removed": sorted(n.id for n in wm.graph if n.state == "removed"),
        "added": sorted(n.id for n in wm.graph if n.revision > 0 and n.state == "present"
                        and n.name == "box"),
        "rrd": str(rrd.resolve()),
        "frames": frames,
        "resolution": resolution,
        "truth": truth,
        "elapsed_s": round(time.perf_counter() - t_start, 2),
    }


def demo(
    out: Annotated[Path, typer.Option("--out", help="folder for model.bt, worldmodel.json, "
                                                    "worldmodel.sqlite and "
                                                    "demo.rrd")] = Path("octodiff-demo"),
    frames: Annotated[int, typer.Option(help="frames per sweep (model and target)",
                                        min=4, max=900)] = 40,
    resolution: Annotated[float, typer.Option(help="map cell size, m", min=0.01,
                                              max=0.2)] = 0.04,
    seed: Annotated[int, typer.Option(help="scene / noise seed")] = 0,
    rrd: Annotated[Path | None, typer.Option("--rrd", "--save", help="the Rerun recording "
                                             "(default: OUT/demo.rrd)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress on stderr")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="service logs")] = False,
) -> None:
    """Run the embedded pipeline on a simulated rack (one box taken, one added); print one
    JSON line with the changes, the World Model revision and the .rrd file."""
    from rich.console import Console

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    console = None if quiet else Console(stderr=True)
    try:
        result = run_demo(out, frames=frames, resolution=resolution, seed=seed,
                          console=console, rrd=rrd)
    except TimeoutError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(result))
