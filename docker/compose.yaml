# From a fresh clone:
#   cd docker && FOCUSPOOL_TOKEN=$(openssl rand -hex 16) docker compose up policy-server
# serves the default bundle inside the image (docker-compose 1.29 reads this file too).
#   FOCUSPOOL_TOKEN        required: the token every robot sends (HTTP bearer / Zenoh attachment)
#   FOCUSPOOL_ADMIN_TOKEN  optional: turns on POST /v1/admin/reload (must differ from the robot token);
#                          unset, the admin API is off and only SIGHUP reloads
#   FOCUSPOOL_UI           optional: true serves the operator page at /ui (its data needs the token);
#                          off here unless enabled
# Your own bundle instead of the default: add the override file, which mounts it read-only:
#   FOCUSPOOL_BUNDLE_DIR=/abs/path/to/bundle docker compose -f compose.yaml -f compose.bundle.yaml up policy-server
# Hot reload after replacing the bundle on the host:
#   docker compose kill -s SIGHUP policy-server
# Building without a container registry or package index (this project's CI):
#   bash ../scripts/container_prereqs.sh, then FOCUSPOOL_BASE_IMAGE=focuspool/base:bookworm
# HTTP robots on other machines go through the proxy (port 8080; nginx.conf: slow-client
# timeouts, a bound on connections); the server's own HTTP port is published on the host's
# loopback only. Zenoh robots connect to port 7447.
# The project name (focuspool) is set in .env beside this file: compose v2's top-level
# `name:` key is refused by docker-compose 1.29.

services:
  policy-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${FOCUSPOOL_BASE_IMAGE:-python:3.11-slim}
        WHEELHOUSE: ${FOCUSPOOL_WHEELHOUSE:-docker/wheelhouse}
    image: focuspool/policy-server:0.1.0
    restart: unless-stopped
    environment:
      FOCUSPOOL_TOKEN: ${FOCUSPOOL_TOKEN:?set FOCUSPOOL_TOKEN to the token clients must send}
      FOCUSPOOL_ADMIN_TOKEN:   # passed through from the shell when set, absent otherwise
      FOCUSPOOL_HTTP_HOST: 0.0.0.0
      FOCUSPOOL_HTTP_PORT: "8000"
      FOCUSPOOL_ZENOH_MODE: peer
      FOCUSPOOL_ZENOH_LISTEN: tcp/0.0.0.0:7447
      FOCUSPOOL_NAMESPACE: ${FOCUSPOOL_NAMESPACE:-default}
      FOCUSPOOL_MAX_PAYLOAD_BYTES: "1048576"
      FOCUSPOOL_MAX_AGE_S: "1.0"
      FOCUSPOOL_BATCH_WINDOW_MS: "2"
      FOCUSPOOL_MAX_BATCH: "8"
      FOCUSPOOL_INTRA_OP_THREADS: ${FOCUSPOOL_INTRA_OP_THREADS:-2}
      FOCUSPOOL_UI: ${FOCUSPOOL_UI:-false}
    ports:
      - "127.0.0.1:${FOCUSPOOL_HTTP_HOST_PORT:-8000}:8000/tcp"   # HTTP, this host only (others: the proxy)
      - "${FOCUSPOOL_ZENOH_HOST_PORT:-7447}:7447/tcp"            # Zenoh (robots connect to tcp/<host>:7447)
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    stop_grace_period: 10s

  proxy:
    image: nginx:1.27-alpine
    restart: unless-stopped
    depends_on:
      - policy-server
    ports:
      - "8080:8080/tcp"   # HTTP for robots on the network
    volumes:
      - type: bind
        source: ./nginx.conf
        target: /etc/nginx/nginx.conf
        read_only: true
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    cap_add:
      - SETUID   # nginx's master drops its workers to an unprivileged user
      - SETGID
