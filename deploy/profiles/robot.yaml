# One robot: its services are clients of the site router (deploy/zenoh/robot.json5: replace
# the router address there, or override it here with `connect: [tcp/ROUTER:7447]`).
#   octodiff up robot
# Per robot, set `robot:` (or OCTODIFF_ROBOT=..., which overrides the file).
description: per-robot pipeline, client of the site router
fleet: site1
robot: r1
zenoh_config: ../zenoh/robot.json5
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  # Will list: ingest (camera/depth + tf -> scans), mapper (occupancy map, map/delta,
  # map/full), comparator (cells), clusterer (changes). Only the demo exists now.
  - echo
