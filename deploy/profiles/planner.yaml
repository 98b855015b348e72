# The planner / World Model server when the site router runs on its own (zenohd.service,
# octodiff-router.service, or the compose file's `router`): the fleet-wide services as
# clients of it (deploy/zenoh/server.json5: replace the router address there, or set
# OCTODIFF_CONNECT=tcp/ROUTER:7447). `server.yaml` is the same with the router included.
#   octodiff up planner
description: fleet-wide services (worldmodel scope), client of the site router
fleet: site1
robot: worldmodel
zenoh_config: ../zenoh/server.json5
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  # scene graph: merges every robot's changes, publishes worldmodel/delta, answers
  # worldmodel/state. Durable by default (SQLite, WAL; OCTODIFF_STORE overrides the path;
  # the systemd unit's StateDirectory is /var/lib/octodiff). `worldmodel_file` is the
  # initial scene graph of a new store (`octodiff worldmodel sample|from-scene|export`).
  - name: worldmodel
    # queue_size: a planner stall (an fsync of ~0.2 s) must not overflow the robots' changes
    settings: {store: /var/lib/octodiff/worldmodel.sqlite, queue_size: 512}
  # The Rerun bridge subscribes one robot's scan/depth (~18 MB/s at 30 fps VGA) and
  # map/delta, which then cross the router from that robot: enable it while debugging.
  # - name: viz
  #   settings: {robot: r1, rerun_serve: true}
