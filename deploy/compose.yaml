# An octodiff site in containers: the Zenoh router, the planner (World Model service)
# and one robot's pipeline (ingest -> mapper -> comparator -> clusterer on one session).
#
#   docker compose -f deploy/compose.yaml up --build
#
# All three run the same image, built from this checkout on python:3.11 with ./install.sh.
# They find each other by name on the compose network (tcp/router:7447); nothing here uses
# multicast. Host folders: ./var/<service> holds what must survive a restart (World Model
# store, the robot's model map and mapper snapshot). The robot's camera driver (or
# `octodiff replay run.mcap --connect tcp/<host>:7447`) publishes camera/depth and tf under
# octodiff/site1/r1/ through the router: here the camera crosses the router; on a real robot
# run its pipeline with the robot-threads profile instead (docs/deployment.md), which lets
# the driver connect to the robot's own session.
#
# Adding a robot: copy the `robot-r1` block to `robot-r2`, change OCTODIFF_ROBOT and the
# volume folder, and give it its own model map. Each robot is a client of the router, so
# the planner sees every robot's `changes` and every robot the World Model updates.
#
# The router can be Eclipse's zenohd image instead, with the same config file:
#   router:
#     image: eclipse/zenoh:1.10.2      # the version of the eclipse-zenoh Python package
#     command: ["-c", "/etc/octodiff/zenoh/router.json5"]
#     volumes: ["./zenoh:/etc/octodiff/zenoh:ro"]
#     ports: ["7447:7447"]

x-octodiff: &octodiff
  image: octodiff:local  # built once from the lines below, shared by every service
  build:
    context: ..
    dockerfile_inline: |
      FROM python:3.11-slim-bookworm
      WORKDIR /opt/octodiff
      COPY pyproject.toml README.md install.sh ./
      COPY common common
      COPY services services
      COPY sim_feeds sim_feeds
      COPY cli cli
      COPY deploy deploy
      RUN ./install.sh && ln -s /opt/octodiff/.venv/bin/octodiff /usr/local/bin/octodiff
      WORKDIR /var/lib/octodiff
  restart: unless-stopped
  stop_grace_period: 30s  # `octodiff up` stops its services in order on SIGTERM
  environment: &env
    OCTODIFF_FLEET: site1
    OCTODIFF_CONNECT: tcp/router:7447  # replaces the endpoints in the profiles' Zenoh configs
    NUMBA_CACHE_DIR: /var/cache/octodiff/numba
    OMP_WAIT_POLICY: PASSIVE  # idle OpenMP threads sleep (bench/fleet.py: 30 fps vs ~20)
    PYTHONUNBUFFERED: "1"

services:
  router:
    <<: *octodiff
    command: ["octodiff", "router", "--config", "/opt/octodiff/deploy/zenoh/router.json5"]
    ports:
      - "7447:7447"  # robots outside compose connect to tcp/<this host>:7447

  planner:
    <<: *octodiff
    depends_on: [router]
    # worldmodel + viz as clients of the router (deploy/profiles/planner.yaml)
    command: ["octodiff", "up", "planner", "--processes"]
    environment:
      <<: *env
      OCTODIFF_STORE: /var/lib/octodiff/worldmodel.sqlite
      # OCTODIFF_WORLDMODEL_FILE: /var/lib/octodiff/worldmodel.json  # a new store starts here
    volumes:
      - ./var/planner:/var/lib/octodiff
    # with `viz` enabled in planner.yaml (rerun_serve), publish its gRPC port too:
    # ports: ["9876:9876"]    # rerun --connect rerun+http://<host>:9876/proxy

  robot-r1:
    <<: *octodiff
    depends_on: [router]
    # the robot's four services on one shared session (in-process between them)
    command: ["octodiff", "up", "robot", "--threads"]
    environment:
      <<: *env
      OCTODIFF_ROBOT: r1
      OCTODIFF_MODEL_FILE: /var/lib/octodiff/model.bt  # put the reference map here
      OCTODIFF_SNAPSHOT_FILE: /var/lib/octodiff/map.ot
    volumes:
      - ./var/robot-r1:/var/lib/octodiff
