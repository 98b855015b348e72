# Everything on one laptop, no router: every service is a Zenoh peer on loopback and the peers
# find each other by multicast scouting on `lo` (deploy/zenoh/laptop.json5).
#   octodiff up laptop            # one process per service, restarted if one crashes
#   octodiff up laptop --threads  # all services in this one process, one shared session
#
# Keys other than services / router / restart / threads / description are service settings
# (ServiceSettings fields) given to every service; a service's own `settings` win.
description: one machine, peers on loopback, no router
fleet: lab
robot: r1
zenoh_config: ../zenoh/laptop.json5
threads: false
restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
services:
  # Until the pipeline services land only the demo runs. The full laptop list will be:
  #   ingest, mapper, comparator, clusterer   (robot r1's pipeline)
  #   worldmodel                              (planner; settings: {robot: worldmodel})
  #   viz                                     (Rerun viewer bridge)
  - name: echo
    settings:
      params: {prefix: ""}
