# A fleet: one Zenoh router, N policy-server replicas, nginx over their HTTP ports.
#   cd docker && FOCUSPOOL_TOKEN=$(openssl rand -hex 16) \
#     docker compose -f compose.fleet.yaml up --scale policy-server=3
# (docs/serving.md, "Fleet"). Robots keep one address each way:
#   Zenoh  tcp/<host>:7447  the router; each request goes to the robot's replica (clients.replicas)
#   HTTP   http://<host>:8080  nginx; least-connections over every replica, the next one on failure
# Replicas run with require_history: a request must carry its earlier frames, so that any
# replica gives the same chunk and a replica's death loses no robot's history (the Python
# clients send them by default). Add replicas at any time (`--scale policy-server=4`); robots
# take them up without restarting. nginx reads the replica list when it starts: after a
# scale change, `docker compose -f compose.fleet.yaml restart proxy`.
# TLS across machines: see docs/serving.md ("Fleet over TLS") for the router's and the
# replicas' certificate settings; this file listens in clear on the host.

x-hardening: &hardening
  read_only: true
  tmpfs:
    - /tmp
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

services:
  router:
    <<: *hardening
    build: &build
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${FOCUSPOOL_BASE_IMAGE:-python:3.11-slim}
        WHEELHOUSE: ${FOCUSPOOL_WHEELHOUSE:-docker/wheelhouse}
    image: focuspool/policy-server:0.1.0
    restart: unless-stopped
    # the image's entry point is the server; the router is the other command it ships
    entrypoint: ["focuspool-router"]
    command: ["--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      disable: true   # the image's check asks the server's HTTP port, which a router has not
    ports:
      - "${FOCUSPOOL_ZENOH_HOST_PORT:-7447}:7447/tcp"

  policy-server:
    <<: *hardening
    build: *build
    image: focuspool/policy-server:0.1.0
    restart: unless-stopped
    depends_on:
      - router
    environment:
      FOCUSPOOL_TOKEN: ${FOCUSPOOL_TOKEN:?set FOCUSPOOL_TOKEN to the token clients must send}
      FOCUSPOOL_HTTP_HOST: 0.0.0.0
      FOCUSPOOL_HTTP_PORT: "8000"
      FOCUSPOOL_ZENOH_MODE: peer
      FOCUSPOOL_ZENOH_LISTEN: tcp/0.0.0.0:7447
      FOCUSPOOL_ZENOH_CONNECT: tcp/router:7447
      FOCUSPOOL_NAMESPACE: ${FOCUSPOOL_NAMESPACE:-default}
      FOCUSPOOL_REQUIRE_HISTORY: "true"
      FOCUSPOOL_MAX_PAYLOAD_BYTES: "1048576"
      FOCUSPOOL_MAX_AGE_S: "1.0"
      FOCUSPOOL_BATCH_WINDOW_MS: "2"
      FOCUSPOOL_MAX_BATCH: "8"
      FOCUSPOOL_INTRA_OP_THREADS: ${FOCUSPOOL_INTRA_OP_THREADS:-2}
      FOCUSPOOL_UI: ${FOCUSPOOL_UI:-false}
    # no published ports: robots reach the replicas through the router and the proxy
    stop_grace_period: 10s

  proxy:
    <<: *hardening
    image: nginx:1.27-alpine
    restart: unless-stopped
    depends_on:
      - policy-server
    ports:
      - "8080:8080/tcp"
    volumes:
      - type: bind
        source: ./nginx.conf
        target: /etc/nginx/nginx.conf
        read_only: true
    cap_add:
      - SETUID
      - SETGID
