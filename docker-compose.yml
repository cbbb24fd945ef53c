# mpccsas demo deployment: the paper's case 1 under the group mask (six vehicles, configs/paper_case1_group.toml) over two
# meshed zenoh routers, every node in its own container, all from the one image (Dockerfile).
#
#   site-a:   router-a, base station, dummy vehicle, vehicles R004-1, R005-1, R011-1
#   site-b:   router-b, vehicles R012-1, R018-1, R019-1
#   backbone: router-b connects to router-a (the mesh link); site-b's vehicles reach the base
#             station only through it, as they would from another host or zone
#
#   docker compose up --build     # rounds start once all six vehicles have checked in
#   docker compose logs -f base   # "member ... joined", then a line per round
#   docker compose down -v        # -v also drops the key volume
#
# router-a is published on 127.0.0.1:7447 (MPCCSAS_PORT changes the host side), so host-side
# tools can join the mesh with --connect tcp/127.0.0.1:7447. The vehicles seal their advice to
# `observer` too, whose key is provisioned with the fleet: scripts/compose-check reads it from
# the volume and verifies every round from the host.
# Keys: the one-shot `provision` service runs `mpccsas keys`, which writes one key file per
# node into the `keys` volume; later `up`s keep those keys (a changed node set is refused:
# re-provision with `docker compose run --rm provision keys ... --force`).
#
# Profile `demo`: the closed-loop SUMO highway demo (`mpccsas demo`: its own router, base
# station, dummy, bridge and one process per car, all in one container, with no network),
# writing report.json and the plots to ./out/compose-demo:
#   mkdir -p out/compose-demo
#   MPCCSAS_UID=$(id -u) MPCCSAS_GID=$(id -g) docker compose --profile demo up demo
#
# Building with no registry and no package index: MPCCSAS_BASE (a local image with python3)
# and MPCCSAS_WHEELS (a folder of wheels in the build context), see Dockerfile.
# Checked offline: check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml,
# and by tests/integration/test_deploy.py (every command parses as an mpccsas invocation).
# Run for real by scripts/compose-check, with compose v2 or v1 (so no top-level `name:`, which
# v1 refuses: the project is named after the folder, or -p NAME).

x-image: &image
  image: mpccsas:dev
  build:
    context: .
    dockerfile: Dockerfile
    args:
      BASE: ${MPCCSAS_BASE:-python:3.11-slim}
      WHEELS: ${MPCCSAS_WHEELS:-}
  init: true                 # tini as PID 1: forwards SIGTERM; nodes exit 0 on it
  stop_grace_period: 10s

x-router-health: &router-health
  # No curl in the image: a TCP connect to the zenoh listener is the readiness probe.
  test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
  interval: 2s
  timeout: 3s
  retries: 15
  start_period: 5s

x-node: &node
  <<: *image
  restart: on-failure
  volumes:
    - keys:/keys:ro

x-on-router-a: &on-router-a
  provision:
    condition: service_completed_successfully
  router-a:
    condition: service_healthy

x-on-router-b: &on-router-b
  provision:
    condition: service_completed_successfully
  router-b:
    condition: service_healthy

services:
  provision:
    <<: *image
    command: ["keys", "--out", "/keys", "--config", "configs/paper_case1_group.toml", "--node", "observer:observer"]
    volumes:
      - keys:/keys
    network_mode: none
    restart: "no"

  router-a:
    <<: *image
    command: ["router", "--zenoh-config", "configs/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped
    networks: [backbone, site-a]
    ports:
      - "127.0.0.1:${MPCCSAS_PORT:-7447}:7447"
    healthcheck: *router-health

  router-b:
    <<: *image
    command:
      - router
      - --zenoh-config
      - configs/zenoh/router.json5
      - --listen
      - tcp/0.0.0.0:7447
      - --connect
      - tcp/router-a:7447
    restart: unless-stopped
    networks: [backbone, site-b]
    depends_on:
      router-a:
        condition: service_healthy
    healthcheck: *router-health

  dummy:
    <<: *node
    command:
      - dummy
      - --key
      - /keys/dummy.key
      - --zone
      - zone-0
      - --connect
      - tcp/router-a:7447
      - --connect-timeout-ms
      - "-1"
    networks: [site-a]
    depends_on: *on-router-a

  base:
    <<: *node
    command:
      - base
      - --key
      - /keys/base.key
      - --config
      - configs/paper_case1_group.toml
      - --min-members
      - "6"
      - --connect
      - tcp/router-a:7447
      - --connect-timeout-ms
      - "-1"
    networks: [site-a]
    depends_on:
      <<: *on-router-a
      dummy:
        condition: service_started

  # --- vehicles on site-a (router-a)
  vehicle-r004:
    <<: *node
    command: ["vehicle", "--key", "/keys/R004-1.key", "--model", "R004", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-a:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-a]
    depends_on: *on-router-a

  vehicle-r005:
    <<: *node
    command: ["vehicle", "--key", "/keys/R005-1.key", "--model", "R005", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-a:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-a]
    depends_on: *on-router-a

  vehicle-r011:
    <<: *node
    command: ["vehicle", "--key", "/keys/R011-1.key", "--model", "R011", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-a:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-a]
    depends_on: *on-router-a

  # --- vehicles on site-b (router-b, meshed to router-a)
  vehicle-r012:
    <<: *node
    command: ["vehicle", "--key", "/keys/R012-1.key", "--model", "R012", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-b:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-b]
    depends_on: *on-router-b

  vehicle-r018:
    <<: *node
    command: ["vehicle", "--key", "/keys/R018-1.key", "--model", "R018", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-b:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-b]
    depends_on: *on-router-b

  vehicle-r019:
    <<: *node
    command: ["vehicle", "--key", "/keys/R019-1.key", "--model", "R019", "--zone", "zone-0", "--config", "configs/paper_case1_group.toml",
              "--connect", "tcp/router-b:7447", "--connect-timeout-ms", "-1",
              "--advice-to", "observer"]
    networks: [site-b]
    depends_on: *on-router-b

  # --- profile demo: the closed-loop SUMO demo, everything inside one container
  demo:
    <<: *image
    profiles: [demo]
    command: ["demo", "--out", "/out"]
    # The host user's ids (MPCCSAS_UID/GID), so the files in ./out/compose-demo are theirs.
    user: "${MPCCSAS_UID:-10001}:${MPCCSAS_GID:-10001}"
    environment:
      # Writable whatever the uid (the image user's home is only the image user's).
      MPCCSAS_CACHE: /tmp/mpccsas-cache
      MPLCONFIGDIR: /tmp/matplotlib
      COLUMNS: "120"        # no terminal under `up`: the summary's width
    volumes:
      - ./out/compose-demo:/out
    network_mode: none      # its router, base station and cars talk over the container's loopback
    restart: "no"

volumes:
  keys: {}

networks:
  backbone:
    internal: true
  site-a: {}
  site-b:
    internal: true
