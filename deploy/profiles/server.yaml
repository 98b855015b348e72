# The planner / World Model server: runs the site router (deploy/zenoh/router.json5, listening
# on tcp/0.0.0.0:7447) and its fleet-wide services as clients of it (deploy/zenoh/server.json5).
#   octodiff up server
#   octodiff up server --threads   # router and services in one process, one session
description: site router + fleet-wide services (worldmodel scope)
fleet: site1
robot: worldmodel
zenoh_config: ../zenoh/server.json5
router:
  config: ../zenoh/router.json5
  listen: [tcp/0.0.0.0:7447]
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  # scene graph: merges every robot's changes, publishes worldmodel/delta, answers
  # worldmodel/state. Durable by default (SQLite, WAL; OCTODIFF_STORE overrides the path;
  # the systemd unit's StateDirectory is /var/lib/octodiff). `worldmodel_file` is the
  # initial scene graph of a new store (`octodiff worldmodel sample|from-scene|export`).
  - name: worldmodel
    # queue_size: a planner stall (an fsync of ~0.2 s) must not overflow the robots' changes
    settings: {store: /var/lib/octodiff/worldmodel.sqlite, queue_size: 512}
  # Rerun bridge: one robot's pipeline (set its `robot`) plus the World Model, served on
  # Rerun's gRPC port (view with `rerun --connect rerun+http://SERVER:9876/proxy`).
  - name: viz
    settings: {robot: r1, rerun_serve: true}
