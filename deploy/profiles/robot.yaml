# One robot: its services are clients of the site router (deploy/zenoh/robot.json5: replace
# the router address there, or override it here with `connect: [tcp/ROUTER:7447]`).
#   octodiff up robot
# Per robot, set `robot:` (or OCTODIFF_ROBOT=..., which overrides the file).
#
# The operator MUST set the comparator's `model_file` (the reference map of this robot's
# workspace, .bt / .ot) -- the path below is a placeholder: the comparator fails to start
# (and is restarted with backoff) until the file exists. OCTODIFF_MODEL_FILE=/path/map.bt
# overrides it without editing this file; `regions_file: ...` instead selects mode 2.
#
# Bandwidth: camera/depth and scan/depth are ~18 MB/s each at 30 fps VGA (docs/performance.md).
# As separate client processes they travel via the router (to it and back). With
# `octodiff up robot --threads` the four services share one client session: scan/depth,
# map/delta and cells then stay in-process (Zenoh sends the router only what something
# behind it subscribes to), but the camera driver, a separate process, still reaches ingest
# through the router: robot-threads.yaml lets it connect to the robot's session directly
# (docs/deployment.md).
description: per-robot pipeline, client of the site router
fleet: site1
robot: r1
zenoh_config: ../zenoh/robot.json5
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  - ingest                                  # camera/depth + tf -> scan/depth
  - name: mapper                            # scan/* -> map/delta, map/full
    settings: {resolution: 0.05, delta_period: 0.1, params: {fast: true},
               snapshot_file: /var/lib/octodiff/map.ot}
  - name: comparator                        # model vs map/delta -> cells
    # add `worldmodel_live: true` for object-level answers (docs/deployment.md, Robots)
    settings: {model_file: /var/lib/octodiff/model.bt, period: 0.05}
  - clusterer                               # cells -> changes (to the worldmodel)
