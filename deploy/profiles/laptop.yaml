# Everything on one laptop, no router: every service is a Zenoh peer on loopback and the peers
# find each other by multicast scouting on `lo` (deploy/zenoh/laptop.json5).
#   octodiff up laptop            # one process per service, restarted if one crashes
#   octodiff up laptop --threads  # all services in this one process, one shared session
#
# Keys other than services / router / restart / threads / description are service settings
# (ServiceSettings fields) given to every service; a service's own `settings` win.
#
# The comparator needs the *model* map to compare against: `model_file` below is relative to
# the directory `octodiff up` runs in, and `octodiff demo` (default --out octodiff-demo)
# writes one there. Point it at your own recorded map (.bt / .ot) otherwise, or replace it by
# `regions_file: ...` (mode 2).
description: one machine, peers on loopback, no router
fleet: lab
robot: r1
zenoh_config: ../zenoh/laptop.json5
threads: false
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  # robot r1's pipeline
  - ingest                                  # camera/depth + tf -> scan/depth
  - name: mapper                            # scan/* -> map/delta, map/full
    settings: {resolution: 0.05, delta_period: 0.1, params: {fast: true}}
  - name: comparator                        # model vs map/delta -> cells
    settings: {model_file: octodiff-demo/model.bt, period: 0.05}
  - clusterer                               # cells -> changes
  # the planner: fleet-wide World Model (worldmodel/delta, worldmodel/state)
  - name: worldmodel
    settings: {robot: worldmodel}
  # the Rerun bridge of r1 and the World Model (open the file with `rerun octodiff-lab.rrd`)
  - name: viz
    settings: {save: octodiff-lab.rrd}
