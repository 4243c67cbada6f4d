# docker compose -f docker/compose.yaml up -d
#   FOCUSPOOL_TOKEN      required: the token every client sends (HTTP bearer / Zenoh attachment)
#   FOCUSPOOL_BUNDLE_DIR bundle directory on the host (default ../bundles/default)
# Hot reload after replacing the bundle on the host:
#   docker compose -f docker/compose.yaml kill -s SIGHUP policy-server
name: focuspool

services:
  policy-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: focuspool/policy-server:0.1.0
    restart: unless-stopped
    environment:
      FOCUSPOOL_TOKEN: ${FOCUSPOOL_TOKEN:?set FOCUSPOOL_TOKEN to the token clients must send}
      FOCUSPOOL_BUNDLE: /bundle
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
    ports:
      - "8000:8000/tcp"   # HTTP
      - "7447:7447/tcp"   # Zenoh (robots connect to tcp/<host>:7447)
    volumes:
      - type: bind
        source: ${FOCUSPOOL_BUNDLE_DIR:-../bundles/default}
        target: /bundle
        read_only: true
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    stop_grace_period: 10s
