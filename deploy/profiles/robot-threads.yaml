# One robot with its four services in this one process on ONE Zenoh session, so the sensor
# streams stay on the robot: ingest -> mapper (scan/depth, ~18 MB/s at 30 fps VGA) is
# delivered in-process, and the camera driver connects to this session directly instead of
# through the site router. Measured (Zenoh 1.10, tests/test_deploy_files.py): with only local
# subscribers nothing of those streams reaches the router; a remote subscriber (the server's
# `viz` on scan/depth) pulls every sample across.
#   octodiff up robot-threads
# The camera driver (or `octodiff replay run.mcap --connect tcp/127.0.0.1:7448`) connects to
# tcp/127.0.0.1:7448, the endpoint this session listens on; it publishes camera/depth and tf
# under octodiff/<fleet>/<robot>/ as usual.
#
# The session is a Zenoh *peer* (a client cannot accept the driver's connection) that
# connects to the site router as in robot.yaml (deploy/zenoh/robot.json5, or
# OCTODIFF_CONNECT). One process only: `--processes` would make every service listen on
# 7448. Set `robot:` / OCTODIFF_ROBOT and the comparator's model_file as for robot.yaml.
description: per-robot pipeline in one process on one peer session; the camera connects locally
fleet: site1
robot: r1
zenoh_config: ../zenoh/robot.json5
zenoh_mode: peer
listen: [tcp/127.0.0.1:7448]
zenoh_overrides:
  # a peer would otherwise connect to every other robot peer the router tells it about
  "scouting/gossip/autoconnect": {router: [], peer: [router]}
threads: true
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  - ingest                                  # camera/depth + tf -> scan/depth
  - name: mapper                            # scan/* -> map/delta, map/full
    settings: {resolution: 0.05, delta_period: 0.05, params: {fast: true},
               snapshot_file: /var/lib/octodiff/map.ot, snapshot_period: 60}
  - name: comparator                        # model vs map/delta -> cells
    settings: {model_file: /var/lib/octodiff/model.bt, period: 0.05}
  - clusterer                               # cells -> changes (to the worldmodel)
